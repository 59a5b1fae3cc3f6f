"""What a measurement ends as, in words and in the numbers the PLC and SCADA read.

Shared by the vision pipeline (which decides), the journal (which records) and the fieldbus (which
publishes), so a status or reason code means the same thing everywhere: one bag's result is one
`BagResult` from the pipeline to the registers.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Any, Protocol, Self


class _Slugged(IntEnum):
    """An enum whose lower-case names are the strings used in JSON (``bag_partial``, ``seen_face``)."""

    @property
    def slug(self) -> str:
        """The lower-case code used in JSON output (e.g. ``bag_partial``)."""
        return self.name.lower()

    @classmethod
    def from_slug(cls, slug: str) -> Self:
        try:
            return cls[slug.upper()]
        except KeyError:
            raise ValueError(f"unknown {cls._kind()} {slug!r}") from None

    @classmethod
    def _kind(cls) -> str:
        """What a member is called in error messages."""
        return "code"


class ResultStatus(StrEnum):
    """Final status of one bag's measurement.  Its value is its one spelling (``ok``, ``rejected``,
    ``failed``) in JSON, the journal and the logs; `code` is the number the registers carry."""

    NONE = "none"  # no result yet (the registers' "nothing shown"); never a bag's final status
    OK = "ok"
    REJECTED = "rejected"  # measured but not trustworthy: a quality gate refused it
    FAILED = "failed"  # could not be measured at all (capture, motion or software fault)

    @property
    def slug(self) -> str:
        """The string used in JSON and the journal (the value), as `ReasonCode.slug` is."""
        return self.value

    @property
    def code(self) -> int:
        """The register / OPC UA value: 0 none, 1 ok, 2 rejected, 3 failed."""
        return _STATUS_CODES[self]

    @classmethod
    def from_slug(cls, slug: str) -> ResultStatus:
        try:
            return cls(slug)
        except ValueError:
            raise ValueError(f"unknown result status {slug!r}") from None


_STATUS_CODES = {ResultStatus.NONE: 0, ResultStatus.OK: 1, ResultStatus.REJECTED: 2, ResultStatus.FAILED: 3}


class ReasonCode(_Slugged):
    """Why a result is not OK.  Names are the strings used in JSON; values go on the wire."""

    NONE = 0
    NO_BAG = 1
    MULTIPLE_OBJECTS = 2
    BAG_PARTIAL = 3
    TOO_FEW_POINTS = 4
    SIZE_OUT_OF_LIMITS = 5
    BAD_CAPTURE = 6
    CAMERA_TIMEOUT = 7
    MOTION_FAULT = 8
    INTERLOCK = 9
    PIPELINE_ERROR = 10
    ABORTED = 11
    LOW_CONFIDENCE = 12  # measured, but a dimension's uncertainty is over vision.max_uncertainty_mm

    @classmethod
    def _kind(cls) -> str:
        return "reason code"

    @property
    def text(self) -> str:
        """A one-line description for people (register map, HMI texts)."""
        return _REASON_TEXT[self]


_REASON_TEXT = {
    ReasonCode.NONE: "no reason: the result is OK (or none is shown)",
    ReasonCode.NO_BAG: "no bag was found in the views",
    ReasonCode.MULTIPLE_OBJECTS: "more than one object was in the measuring zone",
    ReasonCode.BAG_PARTIAL: "the bag was only partly in view",
    ReasonCode.TOO_FEW_POINTS: "too few depth points on the bag to measure it",
    ReasonCode.SIZE_OUT_OF_LIMITS: "the measured size is outside the configured limits",
    ReasonCode.BAD_CAPTURE: "the capture was unusable (frames missing or bad)",
    ReasonCode.CAMERA_TIMEOUT: "the camera did not deliver frames in time",
    ReasonCode.MOTION_FAULT: "the rig could not reach a capture angle",
    ReasonCode.INTERLOCK: "an interlock stopped the cycle",
    ReasonCode.PIPELINE_ERROR: "the measurement software failed",
    ReasonCode.ABORTED: "the station stopped during the bag's cycle",
    ReasonCode.LOW_CONFIDENCE: "a dimension's uncertainty is over vision.max_uncertainty_mm",
}


class Evidence(_Slugged):
    """What one dimension was measured from (the value is its register code), strongest first.

    A dimension is as strong as the weaker of its two ends.
    """

    NONE = 0  # no measurement
    SEEN_FACE = 1  # both ends were seen where the bag is widest: measured
    FREE_SPACE = 2  # an end was not seen; it lies between the last surface seen and the belt seen beyond it
    MODEL = 3  # an end was not seen and nothing close bounds it: the shoulder model's extrapolation

    @classmethod
    def _kind(cls) -> str:
        return "evidence kind"


DIMENSIONS = ("length", "width", "height")


@dataclass(frozen=True)
class DimensionQuality:
    """How one dimension is known: from what, and its 1-σ uncertainty in mm."""

    evidence: Evidence
    uncertainty_mm: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.uncertainty_mm) or self.uncertainty_mm < 0.0:
            raise ValueError(f"uncertainty {self.uncertainty_mm!r} mm is not a non-negative number")


@dataclass(frozen=True)
class Quality:
    """Evidence and uncertainty of L, W and H, carried with a result from the pipeline to every bus."""

    length: DimensionQuality
    width: DimensionQuality
    height: DimensionQuality

    def __iter__(self) -> Iterator[tuple[str, DimensionQuality]]:
        return iter(zip(DIMENSIONS, (self.length, self.width, self.height), strict=True))

    def as_json(self) -> dict[str, dict[str, Any]]:
        """The ``evidence`` and ``uncertainty_mm`` objects of `edge measure --json` and the journal."""
        return {
            "evidence": {name: q.evidence.slug for name, q in self},
            "uncertainty_mm": {name: round(q.uncertainty_mm, 2) for name, q in self},
        }

    @classmethod
    def from_json(cls, evidence: dict[str, str], uncertainty_mm: dict[str, float]) -> Quality:
        parts = [
            DimensionQuality(Evidence.from_slug(evidence[name]), float(uncertainty_mm[name]))
            for name in DIMENSIONS
        ]
        return cls(*parts)


@dataclass(frozen=True)
class BagResult:
    """What one bag ended as: made by the pipeline (or the sequencer, for a bag it could not
    measure), finalised in the journal and published on every bus.

    Dimensions are those of an ok result (None otherwise); the quality is also a rejection's that
    measured the bag (low_confidence, size_out_of_limits), so it says which dimension fell short."""

    status: ResultStatus
    reason: ReasonCode = ReasonCode.NONE
    message: str = ""
    length_mm: float | None = None
    width_mm: float | None = None
    height_mm: float | None = None
    volume_l: float | None = None  # under the bag's height map, when the pipeline measured it
    cycle_time_ms: int | None = 0  # from arrival to the journal; None for a bag recovered after a stop
    capture_id: str | None = None
    quality: Quality | None = None

    def __post_init__(self) -> None:
        if self.status is ResultStatus.NONE:
            raise ValueError(f"a final record is ok, rejected or failed, not {self.status.name}")
        dims = (self.length_mm, self.width_mm, self.height_mm)
        if self.status is ResultStatus.OK and any(d is None for d in dims):
            raise ValueError("an ok result needs length, width and height")
        if self.status is ResultStatus.OK and self.reason is not ReasonCode.NONE:
            raise ValueError(f"an OK result carries no reason code, got {self.reason.slug}")
        if self.status is not ResultStatus.OK and self.reason is ReasonCode.NONE:
            raise ValueError(f"a {self.status.slug} result needs a reason")


class MeasuredSize(Protocol):
    """What a result takes from the pipeline's dimensions (`edge.vision.dimensions.BagDimensions`)."""

    @property
    def length_mm(self) -> float: ...
    @property
    def width_mm(self) -> float: ...
    @property
    def height_mm(self) -> float: ...
    @property
    def volume_l(self) -> float: ...
    @property
    def quality(self) -> Quality | None: ...


def measured_result(
    status: ResultStatus, reason: ReasonCode, message: str, size: MeasuredSize | None, capture_id: str
) -> BagResult:
    """The result of one measurement: the dimensions of an ok one, the quality of any that has it;
    a refusal without a reason is a ``pipeline_error`` (the pipeline always names one)."""
    quality = size.quality if size is not None else None
    if status is ResultStatus.OK and size is not None:
        return BagResult(
            status,
            length_mm=size.length_mm,
            width_mm=size.width_mm,
            height_mm=size.height_mm,
            volume_l=size.volume_l,
            capture_id=capture_id,
            quality=quality,
        )
    if status is ResultStatus.OK:
        status, message = ResultStatus.FAILED, message or "the pipeline reported ok without dimensions"
    why = reason if reason is not ReasonCode.NONE else ReasonCode.PIPELINE_ERROR
    return BagResult(status, why, message, capture_id=capture_id, quality=quality)
