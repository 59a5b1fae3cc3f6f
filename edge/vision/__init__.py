"""Vision: depth capture format, the simulated D435i, and the measurement pipeline."""
