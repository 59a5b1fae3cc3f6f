"""Choosing the region-of-interest stage from config."""

from __future__ import annotations

from edge.vision.config import VisionSection
from edge.vision.frames import GeometricRoi, RoiStage


def make_roi(vc: VisionSection) -> RoiStage:
    """The configured ROI stage: the shipped (or configured) detector, or the geometric station volume."""
    if vc.roi == "detector":
        from edge.vision.detector.infer import detector_from_config

        return detector_from_config(vc.detector)
    return GeometricRoi(vc.station_half_length_m, vc.station_half_width_m, vc.limits.max_height_mm / 1000.0)
