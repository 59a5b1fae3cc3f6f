"""What the pipeline makes of one capture: a `Measurement`, the bag's `BagResult` with the
pipeline's extras (the full dimensions, stage timings, view corrections, the detector's verdict)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import structlog

from edge.results import BagResult, Evidence, ReasonCode, ResultStatus, measured_result
from edge.vision.dimensions import BagDimensions
from edge.vision.fuse import ViewCorrection

log = structlog.get_logger(component="vision.pipeline")  # its lines are the pipeline's


@dataclass
class Measurement:
    """One capture's outcome, as `edge measure --json` prints it: its `result` and the pipeline's
    extras (the full dimensions, stage timings, view corrections, the detector's verdict, debug)."""

    capture: str
    status: ResultStatus
    dims: BagDimensions | None = None
    reason: ReasonCode = ReasonCode.NONE
    message: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    corrections: list[ViewCorrection] = field(default_factory=list)
    bag_points: int = 0
    # The detector's verdict on the top view (bag, bag_partial, no_bag) and whether the geometry
    # agreed; None without a detector.  The geometry decides (docs/detector.md, "In the pipeline").
    detector_verdict: str | None = None
    detector_agrees: bool | None = None
    debug: dict[str, Any] = field(default_factory=dict, repr=False)

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"capture": self.capture, "status": self.status.slug}
        if self.status is ResultStatus.OK and self.dims is not None:
            d = self.dims
            out.update(
                length_mm=round(d.length_mm, 2),
                width_mm=round(d.width_mm, 2),
                height_mm=round(d.height_mm, 2),
                volume_l=round(d.volume_l, 3),
                yaw_deg=round(d.yaw_deg, 2),
            )
        else:
            out["reason"] = {"code": self.reason.slug, "message": self.message}
        if self.dims is not None and self.dims.quality is not None:
            out.update(self.dims.quality.as_json())
            lacking = [n for n, q in self.dims.quality if q.evidence is not Evidence.SEEN_FACE]
            if lacking:
                out["lacking_evidence"] = lacking
        if self.detector_verdict is not None:
            out["detector"] = {"verdict": self.detector_verdict, "agrees": self.detector_agrees}
        out["timings_ms"] = {k: round(v, 2) for k, v in self.timings_ms.items()}
        if self.corrections:
            out["view_roll_deg"] = {f"{c.angle_deg:g}": round(c.roll_deg, 3) for c in self.corrections}
        return out

    @property
    def result(self) -> BagResult:
        """The bag's result as the journal and the buses carry it."""
        return measured_result(self.status, self.reason, self.message, self.dims, self.capture)


def log_outcome(m: Measurement) -> None:
    """The one line each measurement logs: its dimensions, or why there are none."""
    if m.status is ResultStatus.OK and m.dims is not None:
        log.info(
            "measured",
            length_mm=round(m.dims.length_mm, 1),
            width_mm=round(m.dims.width_mm, 1),
            height_mm=round(m.dims.height_mm, 1),
            total_ms=round(m.timings_ms.get("total", 0.0), 1),
        )
    else:
        log.info("not measured", status=m.status.slug, reason=m.reason.slug, message=m.message)


#: What the geometry's outcome says the detector should have seen in the top view.
_EXPECTED_VERDICT: dict[ReasonCode, str] = {
    ReasonCode.NONE: "bag",
    ReasonCode.NO_BAG: "no_bag",
    ReasonCode.BAG_PARTIAL: "bag_partial",
}


def with_verdict(m: Measurement, verdict: str | None) -> Measurement:
    """Record the detector's verdict beside the geometry's outcome, and log when they disagree.

    Only outcomes the detector can judge are compared (a whole bag, none, a cut one); a rejection for
    another reason (too few points, low confidence) says nothing either way."""
    if verdict is None:
        return m
    m.detector_verdict = verdict
    expected = _EXPECTED_VERDICT.get(
        ReasonCode.NONE
        if m.reason in (ReasonCode.LOW_CONFIDENCE, ReasonCode.SIZE_OUT_OF_LIMITS)
        else m.reason
    )
    if expected is not None:
        m.detector_agrees = verdict == expected
        if not m.detector_agrees:
            log.warning("detector_disagrees", detector=verdict, geometry=expected, status=m.status.slug)
    return m
