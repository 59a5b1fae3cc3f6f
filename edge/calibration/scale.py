"""Scale calibration: per-axis factors from captures of a reference object measured by hand.

Each factor is the least-squares ratio through the origin, k = Σ t·m / Σ m², of the true size t to
the pipeline's uncorrected measurement m; errors before and after are reported per axis.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.errors import CalibrationError

AXES = ("length", "width", "height")
MIN_FACTOR, MAX_FACTOR = 0.8, 1.25  # the range `vision.scale` accepts


@dataclass(frozen=True)
class ReferenceSize:
    length_mm: float
    width_mm: float
    height_mm: float

    def as_tuple(self) -> tuple[float, float, float]:
        return self.length_mm, self.width_mm, self.height_mm


def parse_reference(text: str) -> ReferenceSize:
    """``"300x200x100"`` (mm; ``x``, ``X`` or ``×``) → a reference size with L ≥ W."""
    parts = re.split(r"\s*[xX×]\s*", text.strip())
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) and 10.0 <= v <= 3000.0 for v in vals):
        raise CalibrationError(f"--reference {text!r}: expected LxWxH in mm, each 10..3000, e.g. 300x200x100")
    length, width = max(vals[0], vals[1]), min(vals[0], vals[1])
    return ReferenceSize(length, width, vals[2])


@dataclass
class ScaleCalibration:
    factors: dict[str, float]
    before: dict[str, dict[str, float]]
    after: dict[str, dict[str, float]]
    reference: ReferenceSize
    measured: list[dict[str, Any]]

    def as_json(self) -> dict[str, Any]:
        return {
            "factors": {k: round(v, 6) for k, v in self.factors.items()},
            "reference_mm": dict(zip(AXES, self.reference.as_tuple(), strict=True)),
            "before": self.before,
            "after": self.after,
            "captures": self.measured,
        }


def error_stats(errors_mm: np.ndarray, truth_mm: float) -> dict[str, float]:
    """Bias, RMSE, largest error and the paper's mean accuracy % for one axis."""
    return {
        "bias_mm": round(float(errors_mm.mean()), 3),
        "rmse_mm": round(float(np.sqrt(np.mean(errors_mm**2))), 3),
        "max_abs_mm": round(float(np.max(np.abs(errors_mm))), 3),
        "accuracy_pct": round(float(100.0 * (1.0 - np.mean(np.abs(errors_mm)) / truth_mm)), 3),
    }


def solve_scale(
    measured: list[tuple[str, float, float, float]], reference: ReferenceSize
) -> ScaleCalibration:
    """Factors from (capture, L, W, H) measurements of the reference, with errors before and after."""
    if not measured:
        raise CalibrationError("scale calibration: no capture of the reference could be measured")
    m = np.array([row[1:] for row in measured], dtype=np.float64)
    t = np.array(reference.as_tuple())
    k = (m * t).sum(axis=0) / (m**2).sum(axis=0)
    for axis, f in zip(AXES, k, strict=True):
        if not MIN_FACTOR <= f <= MAX_FACTOR:
            raise CalibrationError(
                f"scale calibration: the {axis} factor would be {f:.3f} "
                f"(allowed {MIN_FACTOR}..{MAX_FACTOR}); "
                f"check --reference and that the captures show the reference object"
            )
    before_err, after_err = m - t, m * k - t
    rows = [
        {
            "capture": cid,
            **{f"{a}_mm": round(float(v), 2) for a, v in zip(AXES, m[i], strict=True)},
            **{f"{a}_error_before_mm": round(float(v), 2) for a, v in zip(AXES, before_err[i], strict=True)},
            **{f"{a}_error_after_mm": round(float(v), 2) for a, v in zip(AXES, after_err[i], strict=True)},
        }
        for i, (cid, *_) in enumerate(measured)
    ]
    return ScaleCalibration(
        factors={a: float(f) for a, f in zip(AXES, k, strict=True)},
        before={a: error_stats(before_err[:, i], t[i]) for i, a in enumerate(AXES)},
        after={a: error_stats(after_err[:, i], t[i]) for i, a in enumerate(AXES)},
        reference=reference,
        measured=rows,
    )
