"""Real recordings in: turn a third-party depth recording into an `edge-capture/1` capture.

`edge capture import` reads each source with the reader its file suffix names (`READERS`), gives
every view a pose (given, from the station's rig model, or from the floor it stands on) and writes
the capture `edge measure` and the replay camera read.  Readers are imported only when a file of
their kind is read, so a machine without pyrealsense2 imports clouds and PNGs.
"""

from __future__ import annotations

from edge.vision.recordings.base import READERS, RecordedView, RecordingError, read_view

__all__ = ["READERS", "RecordedView", "RecordingError", "read_view"]
