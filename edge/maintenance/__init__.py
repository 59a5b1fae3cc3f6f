"""Maintenance: the local control channel to the running controller, its CLI, and systemd glue."""
