"""`edge bench calibration`: prove the calibrations on simulated rigs whose true geometry is known.

Rig: each trial builds a rig that differs from its configuration (radius, axis height, and a rail angle
error per stop, the paper's main error source), captures the reference box, calibrates, and compares
what was recovered with what was injected; then it measures fresh bags recorded *without* poses (as a
station using the rig model records them) under the configured and under the calibrated rig.

Scale: a reference bag is captured by a camera whose depth reads a little long; the factors come from
some captures and are checked on others the calibration never saw.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np

from edge.calibration.rig import angle_key, observe_capture, solve_rig
from edge.calibration.scale import AXES, ReferenceSize, error_stats, solve_scale
from edge.config import StationConfig, config_from_dict, measure_settings
from edge.results import ResultStatus
from edge.vision.config import ScaleSection
from edge.vision.fused import apply_scale
from edge.vision.pipeline import measure_capture
from edge.vision.scene import ReferenceBox
from edge.vision.sim import (
    random_bag,
    random_scene,
    reference_scene,
    scene_truth,
    shape_for,
    simulate_capture,
)

T = TypeVar("T")
Progress = Callable[[Iterable[T]], Iterator[T]]

ANGLES = (-60.0, 0.0, 60.0)
CONFIGURED_RADIUS_M = 0.55
CONFIGURED_AXIS_M = 0.05


def _identity(items: Iterable[T]) -> Iterator[T]:
    yield from items


def _dims_errors(cap: Any, cfg: StationConfig, truth: dict[str, float]) -> list[float] | None:
    m = measure_capture(cap, measure_settings(cfg))
    if m.status is not ResultStatus.OK or m.dims is None:
        return None
    d = m.dims
    return [
        d.length_mm - truth["length_mm"],
        d.width_mm - truth["width_mm"],
        d.height_mm - truth["height_mm"],
    ]


def _reference_observations(
    rng: np.random.Generator,
    rig_true: tuple[float, float, tuple[float, ...]],
    captures: int,
    configured: StationConfig,
) -> list[Any]:
    """``captures`` of the reference box at random places on the rig as built, observed as the
    configured rig sees them."""
    radius, axis, injected = rig_true
    obs = []
    for _ in range(captures):
        box = ReferenceBox(
            300.0,
            200.0,
            100.0,
            yaw_deg=float(rng.uniform(-45, 45)),
            offset_x_mm=float(rng.uniform(-50, 50)),
            offset_y_mm=float(rng.uniform(-40, 40)),
        )
        spec = reference_scene(box, radius_m=radius, axis_height_m=axis, angle_errors_deg=injected)
        obs.append(
            observe_capture(simulate_capture(spec, rng, with_pose=False), configured.rig, configured.vision)
        )
    return obs


def _trial_row(t: int, rig_true: tuple[float, float, tuple[float, ...]], cal: Any) -> dict[str, Any]:
    radius, axis, injected = rig_true
    offset_err = {
        angle_key(a): cal.angle_offsets_deg[angle_key(a)] - e for a, e in zip(ANGLES, injected, strict=True)
    }
    return {
        "trial": t,
        "injected_offsets_deg": {angle_key(a): round(e, 4) for a, e in zip(ANGLES, injected, strict=True)},
        "recovered_offsets_deg": {k: round(v, 4) for k, v in cal.angle_offsets_deg.items()},
        "offset_error_deg": {k: round(v, 4) for k, v in offset_err.items()},
        "radius_true_mm": round(radius * 1000, 2),
        "radius_error_mm": round((cal.radius_m - radius) * 1000, 3),
        "axis_true_mm": round(axis * 1000, 2),
        "axis_error_mm": round((cal.axis_height_m - axis) * 1000, 3),
        "residuals": {k: round(v, 3) for k, v in cal.residuals.items()},
    }


def _validate(
    rng: np.random.Generator,
    rig_true: tuple[float, float, tuple[float, ...]],
    configs: dict[str, StationConfig],
    bags: int,
    meas: dict[str, list[list[float]]],
    failed: dict[str, int],
) -> None:
    """Measure ``bags`` random bags on the rig as built with each config, levelled and not; add the
    errors to ``meas`` (or count a failure)."""
    radius, axis, injected = rig_true
    for _ in range(bags):
        spec = random_scene(
            rng,
            cut=False,
            bag=replace(random_bag(rng, warehouse=False), yaw_deg=float(rng.uniform(-90, 90))),
        )
        # The rail repeats its stops to a few hundredths of a degree around the systematic error.
        spec = replace(
            spec,
            radius_m=radius,
            axis_height_m=axis,
            angle_errors_deg=tuple(e + float(rng.normal(0, 0.03)) for e in injected),
        )
        truth = scene_truth(spec)
        cap = simulate_capture(spec, rng, with_pose=False)
        for name, cfg in configs.items():
            for suffix, refine in (("", True), ("_no_refine", False)):
                run_cfg = cfg.model_copy(
                    update={"vision": cfg.vision.model_copy(update={"refine_views": refine})}
                )
                err = _dims_errors(cap, run_cfg, truth)
                if err is None:
                    failed[name + suffix] += 1
                else:
                    meas[name + suffix].append(err)


def _measurement_summary(meas: dict[str, list[list[float]]], failed: dict[str, int]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, v in meas.items():
        row: dict[str, Any] = {"n": len(v), "not_ok": failed[name]}
        if v:
            e = np.array(v)
            row.update(
                {f"{a}_rmse_mm": round(float(np.sqrt(np.mean(e[:, i] ** 2))), 2) for i, a in enumerate(AXES)}
            )
            row.update({f"{a}_max_mm": round(float(np.max(np.abs(e[:, i]))), 2) for i, a in enumerate(AXES)})
        out[name] = row
    return out


def bench_rig(
    trials: int = 5,
    seed: int = 7,
    captures: int = 3,
    validation_bags: int = 2,
    progress: Progress[int] | None = None,
) -> dict[str, Any]:
    """Recovered vs injected rig geometry over ``trials`` random rigs, and what it does to measurements."""
    prog = progress or _identity
    configured = config_from_dict(
        {"rig": {"radius_m": CONFIGURED_RADIUS_M, "axis_height_m": CONFIGURED_AXIS_M}}
    )
    rows: list[dict[str, Any]] = []
    meas: dict[str, list[list[float]]] = {
        "configured": [],
        "calibrated": [],
        "configured_no_refine": [],
        "calibrated_no_refine": [],
    }
    failed: dict[str, int] = {k: 0 for k in meas}
    for t in prog(range(trials)):
        rng = np.random.default_rng(seed * 1000 + t)
        radius = CONFIGURED_RADIUS_M + float(rng.uniform(-0.03, 0.03))
        axis = CONFIGURED_AXIS_M + float(rng.uniform(-0.02, 0.02))
        rig_true = (radius, axis, tuple(float(rng.uniform(-1.5, 1.5)) for _ in ANGLES))
        cal = solve_rig(_reference_observations(rng, rig_true, captures, configured))
        rows.append(_trial_row(t, rig_true, cal))
        calibrated = config_from_dict(
            {
                "rig": {
                    "radius_m": cal.radius_m,
                    "axis_height_m": cal.axis_height_m,
                    "angle_offsets_deg": cal.angle_offsets_deg,
                }
            }
        )
        _validate(
            rng, rig_true, {"configured": configured, "calibrated": calibrated}, validation_bags, meas, failed
        )
    all_off = np.array([list(r["offset_error_deg"].values()) for r in rows])
    return {
        "trials": trials,
        "captures_per_trial": captures,
        "offset_error_deg": {
            "max_abs": round(float(np.abs(all_off).max()), 4),
            "rms": round(float(np.sqrt(np.mean(all_off**2))), 4),
        },
        "radius_error_mm": {"max_abs": round(max(abs(r["radius_error_mm"]) for r in rows), 3)},
        "axis_error_mm": {"max_abs": round(max(abs(r["axis_error_mm"]) for r in rows), 3)},
        "measurement": _measurement_summary(meas, failed),
        "rows": rows,
    }


def bench_scale(
    depth_errors: tuple[float, ...] = (0.0, 0.01),
    seed: int = 11,
    fit: int = 4,
    check: int = 4,
    progress: Progress[int] | None = None,
) -> dict[str, Any]:
    """Per depth-scale error: factors from ``fit`` captures, errors before/after on ``check`` others."""
    prog = progress or _identity
    raw_cfg = StationConfig()
    out: dict[str, Any] = {"fit_captures": fit, "check_captures": check, "cases": []}
    jobs = [(e, i) for e in depth_errors for i in range(fit + check)]
    results: dict[float, list[tuple[str, list[float]]]] = {e: [] for e in depth_errors}
    truths: dict[float, tuple[float, float, float]] = {}
    for k in prog(range(len(jobs))):
        err, i = jobs[k]
        rng = np.random.default_rng(seed * 1000 + k)
        shape = shape_for(250.0, 175.0, 110.0, np.random.default_rng(seed))  # one reference bag throughout
        bag = replace(
            shape,
            yaw_deg=float(rng.uniform(-90, 90)),
            offset_x_mm=float(rng.uniform(-40, 40)),
            offset_y_mm=float(rng.uniform(-30, 30)),
        )
        spec = random_scene(rng, cut=False, bag=bag)
        spec = replace(spec, depth_scale_error=err)
        truth = scene_truth(spec)
        truths[err] = (truth["length_mm"], truth["width_mm"], truth["height_mm"])
        m = measure_capture(simulate_capture(spec, rng), measure_settings(raw_cfg))
        if m.status is ResultStatus.OK and m.dims is not None:
            results[err].append((f"c{i}", [m.dims.length_mm, m.dims.width_mm, m.dims.height_mm]))
    for err in depth_errors:
        ref = ReferenceSize(*truths[err])
        rows = results[err]
        fit_rows, check_rows = rows[:fit], rows[fit:]
        cal = solve_scale([(c, d[0], d[1], d[2]) for c, d in fit_rows], ref)
        scale = ScaleSection.model_validate(cal.factors)
        t = np.array(ref.as_tuple())
        before = np.array([d for _, d in check_rows]) - t
        after = (
            np.array(
                [[getattr(apply_scale(_dims(d), scale), f"{a}_mm") for a in AXES] for _, d in check_rows]
            )
            - t
        )
        out["cases"].append(
            {
                "depth_scale_error_pct": round(err * 100, 2),
                "reference_mm": [round(v, 2) for v in ref.as_tuple()],
                "factors": {k: round(v, 5) for k, v in cal.factors.items()},
                "measured_ok": len(rows),
                "check_before": {a: error_stats(before[:, i], t[i]) for i, a in enumerate(AXES)}
                if len(before)
                else {},
                "check_after": {a: error_stats(after[:, i], t[i]) for i, a in enumerate(AXES)}
                if len(after)
                else {},
            }
        )
    return out


def _dims(lwh: list[float]) -> Any:
    from edge.vision.dimensions import BagDimensions

    return BagDimensions(lwh[0], lwh[1], lwh[2], 0.0, 0.0, (0.0, 0.0), (), (0.0, 0.0, 0.0, 0.0))


def format_rig(summary: dict[str, Any]) -> list[str]:
    """Plain lines for the terminal (and docs/benchmarks.md)."""
    lines = ["trial | injected offsets deg (-60/0/60) | recovered | radius err mm | axis err mm"]
    for r in summary["rows"]:
        inj, rec = r["injected_offsets_deg"], r["recovered_offsets_deg"]
        lines.append(
            f"{r['trial']} | {inj['-60']:+.3f} {inj['0']:+.3f} {inj['60']:+.3f} | "
            f"{rec['-60']:+.3f} {rec['0']:+.3f} {rec['60']:+.3f} | {r['radius_error_mm']:+.2f} | "
            f"{r['axis_error_mm']:+.2f}"
        )
    o = summary["offset_error_deg"]
    lines.append(
        f"offset error: max {o['max_abs']:.3f} deg, rms {o['rms']:.3f} deg; radius error max "
        f"{summary['radius_error_mm']['max_abs']:.2f} mm; axis height error max "
        f"{summary['axis_error_mm']['max_abs']:.2f} mm"
    )
    for name, m in summary["measurement"].items():
        if m["n"]:
            lines.append(
                f"{name}: n={m['n']} (not ok {m['not_ok']}), RMSE L/W/H {m['length_rmse_mm']:.2f}/"
                f"{m['width_rmse_mm']:.2f}/{m['height_rmse_mm']:.2f} mm, max {m['length_max_mm']:.2f}/"
                f"{m['width_max_mm']:.2f}/{m['height_max_mm']:.2f} mm"
            )
        else:
            lines.append(f"{name}: nothing measured ({m['not_ok']} not ok)")
    return lines
