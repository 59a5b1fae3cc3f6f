"""End to end on rendered scenes: the measurement, its gates, and that bad content never raises."""

from __future__ import annotations

import numpy as np
import pytest
import structlog

from edge.config import StationConfig, measure_settings
from edge.results import Evidence, ReasonCode
from edge.vision.capture import Capture, CaptureFrame, read_capture
from edge.vision.frames import PixelBox
from edge.vision.pipeline import measure_capture, rail_axis_height_m
from edge.vision.pose import rig_camera_to_world
from edge.vision.recordings.station_frame import rail_angle_deg
from edge.vision.sim import render_views
from tests.conftest import FIXTURES, rendered

CFG = StationConfig()
# The pipeline's accuracy, not its gate: no dimension is rejected for its uncertainty.
UNGATED = StationConfig.model_validate({"vision": {"max_uncertainty_mm": 100.0}})


@pytest.mark.parametrize(
    ("size", "yaw", "seed"),
    [
        ((240.0, 180.0, 100.0), 0.0, 11),  # along the rail axis: the ends are seen only at grazing angles
        ((240.0, 180.0, 100.0), 90.0, 12),  # across
        ((260.0, 190.0, 110.0), 40.0, 13),  # in between
        ((520.0, 360.0, 180.0), 10.0, 14),  # a warehouse bag at a larger rail radius
    ],
)
def test_rendered_bags_measure_within_tolerance(
    size: tuple[float, float, float], yaw: float, seed: int
) -> None:
    _, capture, truth = rendered(*size, yaw, seed=seed)
    m = measure_capture(capture, measure_settings(UNGATED))
    assert m.status == "ok", m.message
    assert m.dims is not None and m.dims.quality is not None
    for name, q in m.dims.quality:
        # Within 3σ of the truth, and the σ is a sensible size (not a blanket 100 mm).
        assert abs(getattr(m.dims, f"{name}_mm") - truth[f"{name}_mm"]) <= 3.0 * q.uncertainty_mm + 0.5, name
        assert 0.3 <= q.uncertainty_mm <= 12.0, (name, q)
    assert m.dims.length_mm == pytest.approx(truth["length_mm"], abs=10.0)
    assert m.dims.width_mm == pytest.approx(truth["width_mm"], abs=8.0)
    assert m.dims.height_mm == pytest.approx(truth["height_mm"], abs=3.0)
    assert m.dims.quality.height.evidence is Evidence.SEEN_FACE
    assert abs(((m.dims.yaw_deg - truth["yaw_deg"]) + 90) % 180 - 90) < 4.0
    assert set(m.timings_ms) >= {
        "validate",
        "roi",
        "deproject",
        "refine",
        "fuse",
        "plane",
        "segment",
        "dimensions",
    }


def test_rail_angle_errors_are_found_per_view() -> None:
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 20.0, seed=21)
    m = measure_capture(capture, measure_settings(CFG))
    assert m.status == "ok"
    found = [c.roll_deg for c in m.corrections]
    # The sim rotates the camera by +e on the rail; levelling rotates the view back by −e.
    np.testing.assert_allclose(found, [-e for e in spec.angle_errors_deg], atol=0.25)


def test_the_committed_fixture_measures_close_to_its_truth() -> None:
    import json

    truth = json.loads((FIXTURES / "capture-320" / "truth.json").read_text())
    m = measure_capture(read_capture(FIXTURES / "capture-320"), measure_settings(CFG))
    assert m.status == "ok" and m.dims is not None
    assert m.dims.length_mm == pytest.approx(truth["length_mm"], abs=8.0)
    assert m.dims.width_mm == pytest.approx(truth["width_mm"], abs=8.0)
    assert m.dims.height_mm == pytest.approx(truth["height_mm"], abs=3.0)


def test_measurement_is_deterministic() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    a, b = measure_capture(capture, measure_settings(CFG)), measure_capture(capture, measure_settings(CFG))
    assert a.dims == b.dims


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_cut_off_bags_are_rejected(seed: int) -> None:
    _, capture, _ = rendered(0, 0, 0, 0, seed=seed, cut=True)
    m = measure_capture(capture, measure_settings(CFG))
    assert m.status == "rejected"
    assert m.reason == ReasonCode.BAG_PARTIAL


def _empty_belt(capture: Capture) -> Capture:
    """The same views with the bag gone: what the belt alone would show (bag pixels replaced by belt)."""
    frames = []
    for fr in capture.frames:
        assert fr.camera_to_world is not None
        r, t = fr.camera_to_world[:3, :3], fr.camera_to_world[:3, 3]
        h, w = fr.depth_m.shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        i = capture.intrinsics
        ray = np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones_like(u, dtype=float)], -1) @ r.T
        z = np.where(ray[..., 2] < -1e-6, -t[2] / np.minimum(ray[..., 2], -1e-6), 0.0)
        frames.append(
            CaptureFrame(
                fr.angle_deg, np.where(z < 3.0, z, 0.0).astype(np.float32), fr.camera_to_world, name=fr.name
            )
        )
    return Capture(capture.intrinsics, frames)


@pytest.mark.parametrize(("roi", "verdict"), [("detector", "no_bag"), ("geometric", None)])
def test_an_empty_belt_is_no_bag(roi: str, verdict: str | None) -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    cfg = StationConfig()
    cfg.vision.roi = roi  # type: ignore[assignment]
    m = measure_capture(_empty_belt(capture), measure_settings(cfg))
    assert (m.status, m.reason) == ("rejected", ReasonCode.NO_BAG)
    assert m.message == "nothing stands on the belt at the station"
    assert m.detector_verdict == verdict
    assert m.detector_agrees is (None if verdict is None else True)


def test_size_limits_reject_instead_of_publishing() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    cfg = StationConfig()
    cfg.vision.limits.max_length_mm = 200.0
    m = measure_capture(capture, measure_settings(cfg))
    assert (m.status, m.reason) == ("rejected", ReasonCode.SIZE_OUT_OF_LIMITS)
    assert m.message.startswith("length ") and m.message.endswith("is outside the configured 100..200 mm")


def test_too_few_points_is_a_rejection() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    cfg = StationConfig()
    cfg.vision.min_bag_points = 1_000_000
    m = measure_capture(capture, measure_settings(cfg))
    assert (m.status, m.reason) == ("rejected", ReasonCode.TOO_FEW_POINTS)


def test_bad_frame_content_becomes_an_error_result_not_an_exception() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    broken = Capture(
        capture.intrinsics,
        [CaptureFrame(f.angle_deg, f.depth_m.copy(), f.camera_to_world, name=f.name) for f in capture.frames],
    )
    broken.frames[1].depth_m[10, 10] = np.nan
    m = measure_capture(broken, measure_settings(CFG))
    assert m.status == "failed" and m.reason == ReasonCode.BAD_CAPTURE
    assert "depth_0.png" in m.message and "NaN" in m.message


def test_frames_without_poses_use_the_rig_model_from_config() -> None:
    spec, capture, truth = rendered(240.0, 180.0, 100.0, 30.0, seed=15)
    bare = Capture(
        capture.intrinsics, [CaptureFrame(f.angle_deg, f.depth_m, None, name=f.name) for f in capture.frames]
    )
    cfg = UNGATED.model_copy(deep=True)
    cfg.rig.radius_m, cfg.rig.axis_height_m = spec.radius_m, spec.axis_height_m
    m = measure_capture(bare, measure_settings(cfg))
    assert m.status == "ok" and m.dims is not None
    assert m.dims.length_mm == pytest.approx(truth["length_mm"], abs=8.0)


def test_rail_axis_height_follows_from_the_poses() -> None:
    poses = [rig_camera_to_world(a, 0.6, 0.087) for a in (-60.0, 0.0, 60.0)]
    assert rail_axis_height_m(poses, 0.0) == pytest.approx(0.087, abs=1e-9)
    assert rail_axis_height_m(poses[1:2], 0.05) == 0.05  # one view: the configured height stands


def test_each_measurement_logs_with_its_capture_id() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    cap = structlog.testing.LogCapture()
    old = structlog.get_config()
    structlog.configure(
        processors=[structlog.contextvars.merge_contextvars, cap],
        wrapper_class=structlog.make_filtering_bound_logger(0),
    )
    try:
        measure_capture(capture, measure_settings(CFG))
    finally:
        structlog.configure(**old)
    assert any(e["event"] == "measured" and e.get("capture_id") == "capture" for e in cap.entries)


class ScriptedDetector:
    """A detector stand-in that returns given boxes per view, picked by the view's rail angle."""

    name = "detector"

    def __init__(
        self, per_view: list[list[PixelBox]], angles_deg: tuple[float, ...] = (-60.0, 0.0, 60.0)
    ) -> None:
        self.per_angle = dict(zip(angles_deg, per_view, strict=True))
        self.calls: list[float] = []

    def boxes(self, depth_m: np.ndarray, intr: object, camera_to_world: np.ndarray) -> list[PixelBox]:
        angle = round(rail_angle_deg(camera_to_world))
        self.calls.append(angle)
        return self.per_angle[angle]


def _true_boxes(spec: object) -> list[list[PixelBox]]:
    views = render_views(spec, np.random.default_rng(0))  # type: ignore[arg-type]
    return [
        [PixelBox(int(b.x0), int(b.y0), int(np.ceil(b.x1)), int(np.ceil(b.y1)), b.label) for b in v.boxes]
        for v in views
    ]


def test_detector_roi_measures_like_the_geometric_one() -> None:
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 30.0, seed=16)
    geometric = measure_capture(capture, measure_settings(CFG))
    detected = measure_capture(capture, measure_settings(CFG), ScriptedDetector(_true_boxes(spec)))
    assert detected.status == "ok" and geometric.dims is not None and detected.dims is not None
    assert detected.dims.length_mm == pytest.approx(geometric.dims.length_mm, abs=1.5)
    assert detected.dims.width_mm == pytest.approx(geometric.dims.width_mm, abs=1.5)
    assert "detect" in detected.timings_ms


def test_detector_boxes_short_of_the_bag_do_not_change_its_size() -> None:
    # A large bag's boxes can fall short of its ends, or come as two partial boxes (soak bags 32, 181,
    # 475). Trimming the bag to them once turned 616 x 312 mm into a 46 mm width; the boxes gate the
    # capture and the bag is measured from the 3-D segmentation alone.
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 30.0, seed=16)
    geometric = measure_capture(capture, measure_settings(CFG))
    short, split = [], []
    for view in _true_boxes(spec):
        b = view[0]
        w, h = b.x1 - b.x0, b.y1 - b.y0
        short.append([PixelBox(b.x0 + w // 5, b.y0 + h // 5, b.x1 - w // 5, b.y1 - h // 5)])
        split.append(
            [
                PixelBox(b.x0, b.y0, b.x0 + 2 * w // 3, b.y1 - h // 3),
                PixelBox(b.x0 + w // 2, b.y0 + h // 3, b.x1, b.y1),
            ]
        )
    for boxes in (short, split):
        detected = measure_capture(capture, measure_settings(CFG), ScriptedDetector(boxes))
        assert detected.status == "ok" and detected.dims is not None and geometric.dims is not None
        assert detected.dims.length_mm == geometric.dims.length_mm
        assert detected.dims.width_mm == geometric.dims.width_mm
        assert detected.dims.height_mm == geometric.dims.height_mm


def test_the_detector_runs_on_the_top_view_only() -> None:
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 30.0, seed=16)
    detector = ScriptedDetector(_true_boxes(spec))
    m = measure_capture(capture, measure_settings(CFG), detector)
    assert detector.calls == [0]  # only the view nearest straight down has a verdict that is used
    assert (m.detector_verdict, m.detector_agrees) == ("bag", True)
    assert m.as_json()["detector"] == {"verdict": "bag", "agrees": True}


def test_the_detector_is_a_second_opinion_never_the_judge() -> None:
    # Where the geometry finds one whole bag at the station, a detector that sees none, or sees it cut,
    # does not reject it: the disagreement is recorded and logged (docs/detector.md, "In the pipeline").
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 30.0, seed=16)
    boxes = _true_boxes(spec)
    geometric = measure_capture(capture, measure_settings(UNGATED))
    partial = [[PixelBox(b.x0, b.y0, b.x1, b.y1, "bag_partial") for b in v] for v in boxes]
    for scripted, verdict in (([boxes[0], [], boxes[2]], "no_bag"), (partial, "bag_partial")):
        with structlog.testing.capture_logs() as logs:
            m = measure_capture(capture, measure_settings(UNGATED), ScriptedDetector(scripted))
        assert m.status == "ok" and m.dims == geometric.dims
        assert (m.detector_verdict, m.detector_agrees) == (verdict, False)
        assert {"event": "detector_disagrees", "detector": verdict, "geometry": "bag"}.items() <= next(
            e for e in logs if e["event"] == "detector_disagrees"
        ).items()


def test_a_cut_bag_is_rejected_by_the_geometry_whatever_the_detector_says() -> None:
    _, capture, _ = rendered(0, 0, 0, 0, seed=31, cut=True)
    whole = [[PixelBox(0, 0, 640, 480, "bag")]] * 3
    m = measure_capture(capture, measure_settings(CFG), ScriptedDetector(whole))
    assert (m.status, m.reason) == ("rejected", ReasonCode.BAG_PARTIAL)
    assert (m.detector_verdict, m.detector_agrees) == ("bag", False)


def test_the_shipped_detector_is_the_default_roi_and_geometric_stays_selectable() -> None:
    from edge.vision.roi import make_roi

    cfg = StationConfig()
    assert make_roi(cfg.vision).name == "detector"
    cfg.vision.roi = "geometric"
    assert make_roi(cfg.vision).name == "geometric"
    cfg.vision.roi = "detector"
    roi = make_roi(cfg.vision)
    _, capture, truth = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    m = measure_capture(capture, measure_settings(cfg), roi)
    assert m.status == "ok" and m.dims is not None
    assert m.dims.length_mm == pytest.approx(truth["length_mm"], abs=8.0)


def test_a_single_view_capture_is_measured_and_says_what_lacked_evidence() -> None:
    # Only the top view: the ends along the rail axis are seen at grazing angles, or not at all.
    _, capture, truth = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    top = Capture(capture.intrinsics, [f for f in capture.frames if f.angle_deg == 0.0])
    m = measure_capture(top, measure_settings(UNGATED))
    assert m.status == "ok" and m.dims is not None and m.dims.quality is not None
    out = m.as_json()
    assert out["evidence"]["height"] == "seen_face"
    assert out["lacking_evidence"] == [n for n, q in m.dims.quality if q.evidence is not Evidence.SEEN_FACE]
    assert "length" in out["lacking_evidence"]
    assert m.dims.length_mm == pytest.approx(
        truth["length_mm"], abs=3.0 * m.dims.quality.length.uncertainty_mm
    )


def test_a_dimension_known_too_loosely_is_rejected_naming_it() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    cfg = StationConfig.model_validate({"vision": {"max_uncertainty_mm": 0.2}})
    m = measure_capture(capture, measure_settings(cfg))
    assert (m.status, m.reason) == ("rejected", ReasonCode.LOW_CONFIDENCE)
    assert m.dims is not None and m.dims.quality is not None
    worst = next(n for n, q in m.dims.quality if q.uncertainty_mm > 0.2)
    assert m.message.startswith(f"{worst} is known only to ±")
    assert m.message.endswith("the configured limit is 0.2 mm")
    out = m.as_json()
    assert out["reason"]["code"] == "low_confidence" and "uncertainty_mm" in out and "length_mm" not in out


def test_scale_factors_scale_the_uncertainty_too() -> None:
    from edge.vision.config import ScaleSection
    from edge.vision.fused import apply_scale

    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    m = measure_capture(capture, measure_settings(UNGATED))
    assert m.dims is not None and m.dims.quality is not None
    scaled = apply_scale(m.dims, ScaleSection(length=1.1, width=1.0, height=0.9))
    assert scaled.quality is not None
    assert scaled.quality.length.uncertainty_mm == pytest.approx(1.1 * m.dims.quality.length.uncertainty_mm)
    assert scaled.quality.height.uncertainty_mm == pytest.approx(0.9 * m.dims.quality.height.uncertainty_mm)
    assert scaled.quality.width == m.dims.quality.width
