"""The station's error hierarchy: every error names the thing and what is wrong with it."""

from __future__ import annotations

from edge.faults import FaultCode


class EdgeError(Exception):
    """Base of every error the station raises on purpose; the CLI prints these without a traceback."""


class ConfigError(EdgeError, ValueError):
    """A configuration file or value is unusable."""


class CaptureError(EdgeError, ValueError):
    """A capture directory, its manifest or one of its images is unusable."""


class PipelineError(EdgeError, RuntimeError):
    """A measurement stage could not run on its input."""


class CalibrationError(EdgeError, ValueError):
    """Calibration input cannot give a trustworthy result (wrong scene, too few views, implausible fit)."""


class MotionError(EdgeError, RuntimeError):
    """Base of motion failures that happen at run time."""


class MotionRefused(MotionError):
    """The motion gate (the interlocks) refused or ended a motion.

    Here rather than in `edge.motion.errors` because the interlocks (`edge.safety`) raise it too.
    """

    def __init__(self, message: str, code: FaultCode, cause: str) -> None:
        super().__init__(message)
        self.code = code
        self.cause = cause


class FieldbusError(EdgeError, ConnectionError):
    """A fieldbus endpoint could not start, talk to its peer, or stop.

    Here rather than in `edge.fieldbus.base` because the GPIO room (`edge.gpio`) raises it too.
    """
