"""The `[vision]` and `[rig]` config sections, and `MeasureSettings`: all the measurement pipeline reads."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import Field, field_validator

from edge.config_base import Section, unit

# Which graph of the detector model to run (`edge.vision.detector.infer.resolve_graph`).
DetectorGraph = Literal["auto", "plain", "nchwc"]


class LimitsSection(Section):
    """Plausible bag sizes; a measurement outside them is rejected, not published."""

    min_length_mm: float = Field(100.0, gt=0, le=2000, json_schema_extra=unit("mm"))
    max_length_mm: float = Field(900.0, gt=0, le=3000, json_schema_extra=unit("mm"))
    min_width_mm: float = Field(80.0, gt=0, le=2000, json_schema_extra=unit("mm"))
    max_width_mm: float = Field(700.0, gt=0, le=3000, json_schema_extra=unit("mm"))
    min_height_mm: float = Field(30.0, gt=0, le=1000, json_schema_extra=unit("mm"))
    max_height_mm: float = Field(400.0, gt=0, le=2000, json_schema_extra=unit("mm"))


class DetectorSection(Section):
    """The neural ROI stage (`roi = "detector"`): which model and how to run it."""

    model_path: str | None = Field(
        None, min_length=1, description="ONNX model file; unset uses the model shipped in the package"
    )
    score_threshold: float = Field(0.3, gt=0.0, lt=1.0, description="Minimum objectness × class score")
    nms_iou: float = Field(0.45, gt=0.0, le=1.0, description="Boxes of one class overlapping more are merged")
    threads: int = Field(1, ge=1, le=8, description="ONNX Runtime intra-op threads")
    graph: DetectorGraph = Field(
        "auto",
        description=(
            "Which graph of the model to run: nchwc (NAME.nchwc.onnx, for ONNX Runtime's blocked "
            "kernels on x86-64), plain, or auto (nchwc on x86-64 with AVX-512 when the file is there, "
            "where it is the faster; else plain)"
        ),
    )


class ScaleSection(Section):
    """Per-axis factors from `edge calibrate scale` (1 = uncorrected); volume scales with all three."""

    length: float = Field(1.0, ge=0.8, le=1.25, description="Factor applied to the measured length")
    width: float = Field(1.0, ge=0.8, le=1.25, description="Factor applied to the measured width")
    height: float = Field(1.0, ge=0.8, le=1.25, description="Factor applied to the measured height")

    @property
    def is_identity(self) -> bool:
        return self.length == 1.0 and self.width == 1.0 and self.height == 1.0


class VisionSection(Section):
    roi: Literal["detector", "geometric"] = Field(
        "detector", description="Region-of-interest stage: the neural detector or the geometric one"
    )
    min_range_m: float = Field(
        0.15, ge=0.1, le=2.0, json_schema_extra=unit("m"), description="Pass-through near"
    )
    max_range_m: float = Field(
        2.5, gt=0.2, le=10.0, json_schema_extra=unit("m"), description="Pass-through far"
    )
    station_half_length_m: float = Field(
        0.6, gt=0.05, le=3.0, json_schema_extra=unit("m"), description="Half the region of interest along X"
    )
    station_half_width_m: float = Field(
        0.5, gt=0.05, le=3.0, json_schema_extra=unit("m"), description="Half the region of interest across X"
    )
    belt_plane: Literal["ransac", "calibrated"] = "ransac"
    belt_plane_coeffs: list[float] | None = Field(
        None,
        min_length=4,
        max_length=4,
        description="Calibrated plane a,b,c,d (a x + b y + c z + d = 0, metres)",
    )
    belt_search_band_m: float = Field(
        0.05, gt=0.005, le=0.5, json_schema_extra=unit("m"), description="Belt expected within ±band of z=0"
    )
    plane_tolerance_m: float = Field(0.004, gt=0.0005, le=0.05, json_schema_extra=unit("m"))
    refine_views: bool = Field(True, description="Correct each view's rail angle against the belt plane")
    max_refine_deg: float = Field(4.0, gt=0, le=15, json_schema_extra=unit("deg"))
    min_object_height_m: float = Field(
        0.012,
        gt=0.002,
        le=0.2,
        json_schema_extra=unit("m"),
        description="Points higher than this are objects",
    )
    grid_mm: float = Field(
        2.0, ge=0.5, le=20, json_schema_extra=unit("mm"), description="Height-map cell size"
    )
    belt_pixel_step: int = Field(
        2, ge=1, le=4, json_schema_extra=unit("px"), description="Keep every n-th belt pixel (the bag: all)"
    )
    min_bag_points: int = Field(
        3000, ge=50, le=1_000_000, description="Fewer fused bag points is a rejection"
    )
    edge_margin_px: int = Field(4, ge=0, le=100, json_schema_extra=unit("px"))
    bag_shape: Literal["soft", "rigid"] = Field(
        "soft",
        description=(
            "What a side no camera saw is like: soft (a grain bag, bulging past its top) or rigid "
            "(a box or crate: vertical sides, the top is the footprint)"
        ),
    )
    max_uncertainty_mm: float = Field(
        5.0,
        gt=0.1,
        le=100.0,
        json_schema_extra=unit("mm"),
        description=(
            "A dimension known less well than this (1 sigma) rejects the bag as low_confidence instead "
            "of publishing it"
        ),
    )
    shoulder_model: bool = Field(
        True, description="Extrapolate grazing-lost bag ends from the shoulder profile"
    )
    stereo_baseline_m: float = Field(
        0.050,
        gt=0.01,
        le=0.2,
        json_schema_extra=unit("m"),
        description="Depth camera stereo baseline (D435: 50 mm)",
    )
    depth_noise_mm_at_1m: float = Field(
        4.2,
        gt=0.1,
        le=50.0,
        json_schema_extra=unit("mm"),
        description=(
            "Depth noise (1 sigma) at 1 m; it grows with the square of the range. D435i at 640x480: "
            "z^2 x 0.08 px / (fx 384 px x B 50 mm) = 4.2 mm. An imported capture may carry its own"
        ),
    )
    alpha: float = Field(0.03, gt=0.001, le=1.0, json_schema_extra=unit("m"), description="Alpha-shape alpha")
    seed: int = Field(0, ge=0, description="Seed for RANSAC, so a capture always measures the same")
    limits: LimitsSection = Field(default_factory=LimitsSection)
    detector: DetectorSection = Field(default_factory=DetectorSection)
    scale: ScaleSection = Field(default_factory=lambda: ScaleSection.model_validate({}))


class RigSection(Section):
    radius_m: float = Field(0.75, gt=0.2, le=3.0, json_schema_extra=unit("m"), description="Rail radius")
    axis_height_m: float = Field(
        0.0, ge=-0.5, le=2.0, json_schema_extra=unit("m"), description="Rotation axis height above the belt"
    )
    angles_deg: list[float] = Field(
        default_factory=lambda: [-60.0, 0.0, 60.0], min_length=1, max_length=9, description="Capture angles"
    )
    angle_offsets_deg: dict[str, float] = Field(
        default_factory=dict, description="Per-angle calibration offsets, keyed by the nominal angle"
    )

    @field_validator("angles_deg")
    @classmethod
    def _angles_in_range(cls, v: list[float]) -> list[float]:
        for a in v:
            if not (-90.0 <= a <= 90.0) or not math.isfinite(a):
                raise ValueError(f"angle {a} deg is outside -90..90 deg")
        if len(set(v)) != len(v):
            raise ValueError("angles must be distinct")
        return sorted(v)

    def offset_for(self, angle_deg: float) -> float:
        """The calibrated offset for a nominal angle (0 when uncalibrated)."""
        for key, off in self.angle_offsets_deg.items():
            if abs(float(key) - angle_deg) < 1e-6:
                return off
        return 0.0


@dataclass(frozen=True)
class MeasureSettings:
    """The sections the measurement pipeline reads, and no more (`edge.config.measure_settings`)."""

    vision: VisionSection
    rig: RigSection
