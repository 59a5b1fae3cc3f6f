"""Without pyrealsense2 a RealSense recording is refused with how to install it (no SDK needed here)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from edge.vision.recordings import RecordingError, read_view


def test_without_pyrealsense2_the_error_says_how_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import pyrealsense2` now fails as if absent
    path = tmp_path / "bag.db3"
    path.write_bytes(b"SQLite format 3\x00")
    message = (
        f"{path}: reading a RealSense recording needs pyrealsense2: pip install 'edge-bagdim[realsense]'"
    )
    with pytest.raises(RecordingError, match=f"^{re.escape(message)}$"):
        read_view(path)
