"""The station's error hierarchy: every error names the thing and what is wrong with it."""

from __future__ import annotations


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
