"""What a measurement ends as, in words and in the numbers the PLC and SCADA read.

Shared by the vision pipeline (which decides), the journal (which records) and the fieldbus (which
publishes), so a reason code means the same thing everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Self


class ResultStatus(IntEnum):
    """Final status of one bag's measurement (register value in parentheses is the enum value)."""

    NONE = 0  # no result yet
    OK = 1
    REJECTED = 2  # measured but not trustworthy: a quality gate refused it
    FAILED = 3  # could not be measured at all (capture, motion or software fault)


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
