"""What a measurement ends as, in words and in the numbers the PLC and SCADA read.

Shared by the vision pipeline (which decides), the journal (which records) and the fieldbus (which
publishes), so a reason code means the same thing everywhere.
"""

from __future__ import annotations

from enum import IntEnum


class ResultStatus(IntEnum):
    """Final status of one bag's measurement (register value in parentheses is the enum value)."""

    NONE = 0  # no result yet
    OK = 1
    REJECTED = 2  # measured but not trustworthy: a quality gate refused it
    FAILED = 3  # could not be measured at all (capture, motion or software fault)


class ReasonCode(IntEnum):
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

    @property
    def slug(self) -> str:
        """The lower-case code used in JSON output (e.g. ``bag_partial``)."""
        return self.name.lower()

    @classmethod
    def from_slug(cls, slug: str) -> ReasonCode:
        try:
            return cls[slug.upper()]
        except KeyError:
            raise ValueError(f"unknown reason code {slug!r}") from None
