from __future__ import annotations

from typer.testing import CliRunner

from edge.calibration.bench import bench_rig, bench_scale, format_rig
from edge.cli import app


def test_bench_rig_recovers_a_random_rig() -> None:
    out = bench_rig(trials=1, seed=3, captures=2, validation_bags=0)
    assert out["trials"] == 1 and len(out["rows"]) == 1
    assert out["offset_error_deg"]["max_abs"] < 0.05
    assert out["radius_error_mm"]["max_abs"] < 3.0 and out["axis_error_mm"]["max_abs"] < 3.0
    lines = format_rig(out)
    assert lines[-1] == "calibrated_no_refine: nothing measured (0 not ok)"


def test_bench_scale_reports_held_out_errors() -> None:
    out = bench_scale(depth_errors=(0.01,), seed=2, fit=2, check=1)
    (case,) = out["cases"]
    assert case["depth_scale_error_pct"] == 1.0
    # Depth read 1 % long makes the bag look taller: the height factor must pull it down.
    assert case["factors"]["height"] < 1.0
    assert set(case["check_before"]) == set(case["check_after"]) == {"length", "width", "height"}


def test_bench_part_is_checked() -> None:
    res = CliRunner().invoke(app, ["bench", "calibration", "--part", "everything"])
    assert res.exit_code == 2
    assert res.stderr == "error: --part 'everything': expected rig, scale or all\n"
