"""A capture is checked against its limits from the manifest and image headers, before any image is
decoded (issue 18: a manifest of 100 000 frames reached 22.6 GB resident)."""

from __future__ import annotations

import json
import resource
import struct
import time
import zlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.errors import CaptureError
from edge.vision import capture as capture_mod
from edge.vision.capture import MAX_CAPTURE_BYTES, MAX_FRAMES, read_capture, write_capture
from tests.vision.test_capture import small_capture


def png_header_only(path: Path, width: int, height: int) -> None:
    """A file that starts as a 16-bit grey PNG of ``width``×``height`` and holds no pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk)


def _manifest(d: Path) -> dict:
    return json.loads((d / "capture.json").read_text())


def _rewrite(d: Path, doc: dict) -> None:
    (d / "capture.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        (100_000, r"capture\.json: \d+ bytes; a manifest is at most 1048576 bytes"),  # the probe's case
        (5_000, rf"lists 5000 frames; a capture holds at most {MAX_FRAMES} \(a rig takes at most 9 views\)"),
    ],
)
def test_a_manifest_of_thousands_of_frames_is_refused_at_once_without_decoding(
    tmp_path: Path, frames: int, message: str
) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    doc = _manifest(d)
    doc["frames"] = [{"angle_deg": -90 + i * 180 / frames, "depth": "depth_0.png"} for i in range(frames)]
    _rewrite(d, doc)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(CaptureError, match=message):
        read_capture(d)
    assert time.perf_counter() - t0 < 2.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 200_000  # KiB: nothing decoded


def test_the_frame_cap_is_inclusive(tmp_path: Path) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    doc = _manifest(d)
    doc["frames"] = [
        {"angle_deg": -90 + i * 5.0, "depth": "depth_0.png"} for i in range(MAX_FRAMES)
    ]  # every frame may name the same image
    _rewrite(d, doc)
    assert len(read_capture(d).frames) == MAX_FRAMES
    doc["frames"].append({"angle_deg": 89.5, "depth": "depth_0.png"})
    _rewrite(d, doc)
    with pytest.raises(CaptureError, match=f"lists {MAX_FRAMES + 1} frames"):
        read_capture(d)


def test_an_image_whose_header_declares_a_huge_size_is_refused_before_it_is_decoded(tmp_path: Path) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    png_header_only(d / "depth_1.png", 60_000, 60_000)  # 7.2 GB of pixels declared in 33 bytes
    with pytest.raises(
        CaptureError, match=r"depth_1\.png: image is 60000×60000; a capture's images are at most 4096×4096"
    ):
        read_capture(d)


def test_a_depth_header_of_the_wrong_size_is_named_before_decoding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    png_header_only(d / "depth_2.png", 640, 480)
    decoded: list[str] = []
    monkeypatch.setattr(capture_mod.cv2, "imdecode", lambda *a: decoded.append("x"))
    with pytest.raises(CaptureError, match=r"depth_2\.png: depth is 640×480, intrinsics say 64×48"):
        read_capture(d)
    assert decoded == []  # the headers of every frame are read before any frame is decoded


def test_the_decoded_size_of_the_whole_capture_is_estimated_first(tmp_path: Path) -> None:
    d = tmp_path / "big"
    d.mkdir()
    frames = []
    for i in range(5):
        png_header_only(d / f"depth_{i}.png", 4096, 4096)  # 64 MiB each as float depth
        frames.append({"angle_deg": -60 + 30 * i, "depth": f"depth_{i}.png"})
    doc = {
        "format": "edge-capture/1",
        "intrinsics": {"width": 4096, "height": 4096, "fx": 2000.0, "fy": 2000.0, "cx": 2047.5, "cy": 2047.5},
        "frames": frames,
    }
    _rewrite(d, doc)
    limit = MAX_CAPTURE_BYTES / 2**20
    with pytest.raises(
        CaptureError,
        match=rf"5 frames of 4096×4096 would take 320 MiB decoded; a capture is at most {limit:.0f} MiB",
    ):
        read_capture(d)


def test_an_oversized_manifest_and_an_oversized_image_file_are_refused(tmp_path: Path) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    doc = _manifest(d)
    doc["padding"] = "x" * (1 << 20)
    _rewrite(d, doc)
    with pytest.raises(CaptureError, match=r"capture\.json: \d+ bytes; a manifest is at most 1048576 bytes"):
        read_capture(d)
    d2 = write_capture(tmp_path / "cap2", small_capture())
    with (d2 / "depth_0.png").open("ab") as f:
        f.write(b"\0" * (2 << 20))  # a 64×48 image padded to 2 MiB
    with pytest.raises(CaptureError, match=r"depth_0\.png: \d+ bytes is far more than a 64×48 image needs"):
        read_capture(d2)


def test_edge_measure_names_the_limit_and_goes_on_with_the_next_capture(tmp_path: Path) -> None:
    bad = write_capture(tmp_path / "bad", small_capture())
    doc = _manifest(bad)
    doc["frames"] = [{"angle_deg": -90 + i * 0.001, "depth": "depth_0.png"} for i in range(100_000)]
    _rewrite(bad, doc)
    r = CliRunner().invoke(
        app, ["measure", "--json", str(bad), str(write_capture(tmp_path / "ok", small_capture()))]
    )
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert rows[0]["status"] == "failed"
    assert "a manifest is at most 1048576 bytes" in rows[0]["reason"]["message"]
    assert "Traceback" not in r.output
    assert len(rows) == 2  # the next capture is still measured


def test_edge_measure_decodes_one_frame_at_a_time_and_measures_as_the_loaded_capture(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import weakref

    from edge.config import StationConfig, measure_settings
    from edge.vision.capture import open_capture
    from edge.vision.pipeline import measure_capture, measure_manifest
    from edge.vision.roi import make_roi
    from tests.conftest import FIXTURES

    settings = measure_settings(StationConfig())
    roi = make_roi(settings.vision)
    whole = measure_capture(read_capture(FIXTURES / "capture-320"), settings, roi).as_json()
    alive: list[weakref.ref[object]] = []
    most = 0
    decode = capture_mod._decode_frame

    def counted(*args: object) -> object:
        nonlocal most
        frame = decode(*args)  # type: ignore[arg-type]
        alive.append(weakref.ref(frame.depth_m))
        most = max(most, sum(r() is not None for r in alive))
        return frame

    monkeypatch.setattr(capture_mod, "_decode_frame", counted)
    lazy = measure_manifest(open_capture(FIXTURES / "capture-320"), settings, roi).as_json()
    assert len(alive) == 3 and most <= 2  # the view being measured and the next one, never all
    for doc in (whole, lazy):
        doc.pop("timings_ms")
    assert lazy == whole


def test_an_image_that_will_not_decode_is_still_an_unreadable_capture(tmp_path: Path) -> None:
    d = write_capture(tmp_path / "cap", small_capture())
    data = (d / "depth_1.png").read_bytes()
    (d / "depth_1.png").write_bytes(data[:40] + b"\0" * (len(data) - 40))  # a good header, broken pixels
    r = CliRunner().invoke(app, ["measure", "--json", str(d)])
    assert r.exit_code == 2
    assert "depth_1.png: not a readable PNG" in r.stderr and "Traceback" not in r.output
