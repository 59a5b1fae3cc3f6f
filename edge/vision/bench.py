"""Accuracy and speed benchmarks of the measurement pipeline on simulated scenes.

`edge bench accuracy` measures the paper's 21 Table-4 bag sizes plus random ones (warehouse sizes
included) at random yaw, offsets, neighbours, guards and rail angle errors, plus bags cut off at the
image edge that must be rejected.  `edge bench pipeline` times one three-view capture per stage.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from edge.config import StationConfig
from edge.vision.pipeline import measure_capture
from edge.vision.sim import random_scene, scene_truth, shape_for, simulate_capture

# Guo et al. 2023, Table 4: measured length, width, height (mm) of the 21 test bags.
PAPER_TABLE4_MM: tuple[tuple[float, float, float], ...] = (
    (153, 155, 85),
    (225, 190, 90),
    (240, 180, 90),
    (235, 160, 105),
    (240, 170, 104),
    (205, 175, 118),
    (240, 226, 127),
    (235, 175, 105),
    (283, 225, 98),
    (235, 195, 85),
    (220, 185, 89),
    (210, 185, 95),
    (174, 167, 78),
    (165, 150, 83),
    (186, 177, 109),
    (250, 212, 102),
    (248, 192, 121),
    (251, 215, 94),
    (256, 197, 86),
    (263, 230, 81),
    (272, 220, 112),
)
PAPER = {
    "accuracy_pct": {"length": 97.76, "width": 97.02, "height": 96.81},
    "rmse_mm": {"length": 5.38, "width": 5.79, "height": 3.45},
    "max_residual_mm": {"length": 8.53, "width": 8.78, "height": 6.94},
}
TARGET_ACCURACY_PCT = 98.0
TARGET_RMSE_MM = {"length": 5.0, "width": 5.0, "height": 3.0}
TARGET_MAX_RESIDUAL_MM = {"length": 10.0, "width": 10.0, "height": 6.5}
TARGET: dict[str, Any] = {
    "accuracy_pct": TARGET_ACCURACY_PCT,
    "rmse_mm": TARGET_RMSE_MM,
    "max_residual_mm": TARGET_MAX_RESIDUAL_MM,
}
DIMS = ("length", "width", "height")


def orientation_of(yaw_deg: float) -> str:
    """Which way the bag's length lies relative to the rail axis (world X)."""
    a = abs((yaw_deg + 90.0) % 180.0 - 90.0)
    if a <= 20.0:
        return "along_x"
    if a >= 70.0:
        return "across_x"
    return "diagonal"


@dataclass
class Case:
    name: str
    seed: int
    cut: bool
    sizes_mm: tuple[float, float, float] | None = None


@dataclass
class CaseResult:
    case: Case
    status: str
    reason: str
    truth: dict[str, Any]
    measured: dict[str, float] = field(default_factory=dict)
    total_ms: float = 0.0


def default_cases(random_count: int = 40, cut_count: int = 8, seed: int = 2024) -> list[Case]:
    """The paper's 21 sizes, ``random_count`` random bags (warehouse sizes included), cut-off bags."""
    cases = [Case(f"paper-{i + 1:02d}", seed + i, False, s) for i, s in enumerate(PAPER_TABLE4_MM)]
    cases += [Case(f"random-{i + 1:02d}", seed + 1000 + i, False) for i in range(random_count)]
    cases += [Case(f"cut-{i + 1:02d}", seed + 2000 + i, True) for i in range(cut_count)]
    return cases


def run_case(case: Case, angles_deg: tuple[float, ...], cfg: StationConfig) -> CaseResult:
    rng = np.random.default_rng(case.seed)
    bag = None
    if case.sizes_mm is not None:
        # Fixed sizes still get a random yaw and offset, set before the scene is built so that the
        # neighbours are placed around where the bag really is.
        length, width, height = case.sizes_mm
        bag = replace(
            shape_for(length, width, height, rng),
            yaw_deg=float(rng.uniform(-90.0, 90.0)),
            offset_x_mm=float(rng.uniform(-60, 60)),
            offset_y_mm=float(rng.uniform(-40, 40)),
        )
    spec = random_scene(rng, cut=case.cut, bag=bag, angles_deg=angles_deg)
    capture = simulate_capture(spec, rng)
    truth = scene_truth(spec)
    m = measure_capture(capture, cfg)
    res = CaseResult(
        case,
        m.status,
        m.reason.slug if m.status != "ok" else "",
        truth,
        total_ms=m.timings_ms.get("total", 0.0),
    )
    if m.status == "ok" and m.dims is not None:
        res.measured = {"length": m.dims.length_mm, "width": m.dims.width_mm, "height": m.dims.height_mm}
    return res


def dimension_stats(pairs: list[tuple[float, float]]) -> dict[str, float]:
    """Mean accuracy (the paper's 100·(1 − |pred − true|/true)), RMSE, max residual, bias, R²."""
    if not pairs:
        return {"n": 0}
    t = np.array([p[0] for p in pairs])
    p = np.array([p[1] for p in pairs])
    r = p - t
    ss_res = float(np.sum(r**2))
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    return {
        "n": len(pairs),
        "accuracy_pct": float(np.mean(100.0 * (1.0 - np.abs(r) / t))),
        "rmse_mm": float(np.sqrt(np.mean(r**2))),
        "max_residual_mm": float(np.max(np.abs(r))),
        "bias_mm": float(np.mean(r)),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
    }


def summarise(results: list[CaseResult], angles_deg: tuple[float, ...]) -> dict[str, Any]:
    measurable = [r for r in results if not r.case.cut]
    cut = [r for r in results if r.case.cut]
    ok = [r for r in measurable if r.status == "ok"]
    groups: dict[str, list[CaseResult]] = {"all": ok}
    for r in ok:
        groups.setdefault(orientation_of(float(r.truth["yaw_deg"])), []).append(r)
    stats: dict[str, Any] = {}
    for g, rs in groups.items():
        stats[g] = {
            d: dimension_stats([(float(r.truth[f"{d}_mm"]), r.measured[d]) for r in rs]) for d in DIMS
        }
    overall = stats["all"]
    passed = bool(ok) and all(
        overall[d]["accuracy_pct"] >= TARGET_ACCURACY_PCT
        and overall[d]["rmse_mm"] <= TARGET_RMSE_MM[d]
        and overall[d]["max_residual_mm"] <= TARGET_MAX_RESIDUAL_MM[d]
        for d in DIMS
    )
    wrongly_rejected = [f"{r.case.name} ({r.reason})" for r in measurable if r.status != "ok"]
    cut_accepted = [r.case.name for r in cut if r.status == "ok"]
    return {
        "angles_deg": list(angles_deg),
        "cases": len(results),
        "measurable": len(measurable),
        "measured_ok": len(ok),
        "wrongly_rejected": wrongly_rejected,
        "cut_off": len(cut),
        "cut_off_rejected": len(cut) - len(cut_accepted),
        "cut_off_accepted": cut_accepted,
        "stats": stats,
        "paper": PAPER,
        "target": TARGET,
        "meets_target": passed and not wrongly_rejected and not cut_accepted,
        "median_ms_total": statistics.median(r.total_ms for r in results) if results else 0.0,
        "per_case": [
            {
                "name": r.case.name,
                "status": r.status,
                "reason": r.reason,
                "orientation": orientation_of(float(r.truth["yaw_deg"])),
                **{f"true_{d}_mm": round(float(r.truth[f"{d}_mm"]), 2) for d in DIMS},
                **{f"{d}_mm": round(r.measured[d], 2) for d in r.measured},
            }
            for r in results
        ],
    }


def bench_accuracy(
    angles_deg: tuple[float, ...] = (-60.0, 0.0, 60.0),
    random_count: int = 40,
    cut_count: int = 8,
    seed: int = 2024,
    cfg: StationConfig | None = None,
    progress: Callable[[Iterable[Case]], Iterable[Case]] | None = None,
) -> dict[str, Any]:
    cfg = cfg or StationConfig()
    cases = default_cases(random_count, cut_count, seed)
    it = progress(cases) if progress else cases
    results = [run_case(c, angles_deg, cfg) for c in it]
    return summarise(results, angles_deg)


def bench_pipeline(runs: int = 15, seed: int = 7, cfg: StationConfig | None = None) -> dict[str, Any]:
    """Median wall time per stage and in total, measuring one three-view capture ``runs`` times."""
    cfg = cfg or StationConfig()
    rng = np.random.default_rng(seed)
    spec = random_scene(rng, cut=False)
    capture = simulate_capture(spec, rng)
    measure_capture(capture, cfg)  # warm-up: imports, allocator, caches
    per_stage: dict[str, list[float]] = {}
    for _ in range(runs):
        t0 = time.perf_counter()
        m = measure_capture(capture, cfg)
        wall = (time.perf_counter() - t0) * 1000.0
        for k, v in m.timings_ms.items():
            per_stage.setdefault(k, []).append(v)
        per_stage.setdefault("wall", []).append(wall)
    out: dict[str, Any] = {"runs": runs, "frames": len(capture.frames), "status": m.status}
    for stage, samples in per_stage.items():
        out[f"median_ms_{stage}"] = round(statistics.median(samples), 2)
    out["p90_ms_total"] = round(float(np.percentile(per_stage["total"], 90)), 2)
    # The station runs the per-view stages while the rail moves on; what is left after the last view:
    per_view = [k for k in PER_VIEW_STAGES if k in per_stage]
    n = len(per_stage["total"])
    pv = [sum(per_stage[k][i] for k in per_view) for i in range(n)]
    out["median_ms_per_view_stages"] = round(statistics.median(pv), 2)
    out["median_ms_after_last_view"] = round(
        statistics.median([per_stage["total"][i] - pv[i] * (1 - 1 / out["frames"]) for i in range(n)]), 2
    )
    return out


#: Stages `edge.vision.pipeline.prepare_view` runs, one view at a time.
PER_VIEW_STAGES = ("validate", "roi", "detect", "deproject", "refine")


def format_accuracy(summary: dict[str, Any]) -> list[list[str]]:
    """Rows (group, dim, accuracy, rmse, max, bias, r2, paper accuracy, paper rmse) for a table."""
    rows = []
    for g, per_dim in summary["stats"].items():
        for d in DIMS:
            s = per_dim[d]
            if not s.get("n"):
                continue
            paper_acc = f"{PAPER['accuracy_pct'][d]:.2f}" if g == "all" else ""
            paper_rmse = f"{PAPER['rmse_mm'][d]:.2f}" if g == "all" else ""
            rows.append(
                [
                    g,
                    d,
                    str(s["n"]),
                    f"{s['accuracy_pct']:.2f}",
                    f"{s['rmse_mm']:.2f}",
                    f"{s['max_residual_mm']:.2f}",
                    f"{s['bias_mm']:+.2f}",
                    f"{s['r2']:.4f}" if math.isfinite(s["r2"]) else "-",
                    paper_acc,
                    paper_rmse,
                ]
            )
    return rows
