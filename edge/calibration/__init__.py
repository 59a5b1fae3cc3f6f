"""Calibration: belt plane, per-axis scale and rig geometry, each a pure solver plus a thin CLI.

Every run writes a timestamped file into ``<state_dir>/calibration/`` (older files are kept) and a PNG
report beside it; `edge.config.apply_calibration` folds the newest of each kind into a `StationConfig`.
"""
