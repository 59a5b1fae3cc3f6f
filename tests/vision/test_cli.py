"""The vision commands through the real CLI: every capture reported, bad arguments refused."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from tests.conftest import FIXTURES

runner = CliRunner()


def test_sim_scene_then_measure_json(tmp_path: Path) -> None:
    out = tmp_path / "scene"
    r = runner.invoke(
        app,
        [
            "sim-scene",
            "--out",
            str(out),
            "--length",
            "250",
            "--width",
            "180",
            "--height",
            "100",
            "--yaw",
            "30",
            "--seed",
            "3",
        ],
    )
    assert r.exit_code == 0, r.output
    truth = json.loads((out / "truth.json").read_text())
    assert abs(truth["length_mm"] - 250) < 3 and abs(truth["yaw_deg"] - 30) < 1e-6
    broken = tmp_path / "broken"
    shutil.copytree(FIXTURES / "capture-320", broken)
    (broken / "depth_0.png").write_bytes(b"not a png")
    snap = tmp_path / "snap.png"
    r = runner.invoke(
        app, ["measure", "--json", "--snapshot", str(snap), str(out), str(broken), str(tmp_path / "missing")]
    )
    # Every capture is reported; the two that cannot be read also make the exit status non-zero.
    assert r.exit_code == 2, r.output
    assert f"error: {tmp_path / 'missing'}: capture directory not found" in r.stderr.splitlines()
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert [x["capture"] for x in lines] == [str(out), str(broken), str(tmp_path / "missing")]
    ok, bad, missing = lines
    assert ok["status"] == "ok" and abs(ok["length_mm"] - truth["length_mm"]) < 8
    assert set(ok) >= {"length_mm", "width_mm", "height_mm", "volume_l", "yaw_deg", "timings_ms"}
    assert "reason" not in ok
    assert bad["status"] == "failed" and bad["reason"]["code"] == "bad_capture"
    assert "depth_0.png: not a readable PNG" in bad["reason"]["message"]
    assert "length_mm" not in bad
    assert missing["reason"]["message"].endswith("capture directory not found")
    assert snap.stat().st_size > 10_000


def test_measure_of_a_directory_that_does_not_exist_exits_non_zero() -> None:
    r = runner.invoke(app, ["measure", "/nonexistent"])
    assert r.exit_code == 2
    assert r.stderr.splitlines()[0] == "error: /nonexistent: capture directory not found"


def test_measure_table_and_mesh(tmp_path: Path) -> None:
    mesh = tmp_path / "bag.ply"
    r = runner.invoke(app, ["measure", "--mesh", str(mesh), str(FIXTURES / "capture-320")])
    assert r.exit_code == 0, r.output
    assert "ok" in r.stdout and mesh.stat().st_size > 1000


def test_bad_arguments_exit_2_with_a_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[vision]\nmin_range_m = 9.0\n")
    r = runner.invoke(app, ["measure", "--config", str(bad), str(FIXTURES / "capture-320")])
    assert r.exit_code == 2
    assert "vision.min_range_m = 9.0" in r.stderr and "(unit: m)" in r.stderr and "[0.1, 2.0]" in r.stderr
    r = runner.invoke(app, ["bench", "accuracy", "--angles", "-60,zero"])
    assert r.exit_code == 2 and "--angles '-60,zero'" in r.stderr
    r = runner.invoke(app, ["sim-scene", "--out", str(tmp_path / "x"), "--length", "200"])
    assert r.exit_code == 2 and "go together" in r.stderr
    r = runner.invoke(app, ["sim-scene", "--out", str(tmp_path / "y"), "--cut", "--yaw", "10"])
    assert r.exit_code == 2
    assert "--cut places a random bag off the station; leave out --yaw" in r.stderr


def test_bench_accuracy_json_on_a_tiny_set() -> None:
    r = runner.invoke(
        app,
        ["bench", "accuracy", "--json", "--count", "1", "--bands", "1", "--cut", "1", "--angles", "-60,0,60",
         "--no-real"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["cases"] == 21 + 1 + 1 + 3 and s["cut_off"] == 1 and "real" not in s
    for d in ("length", "width", "height"):
        assert {"accuracy_pct", "rmse_mm", "max_residual_mm", "bias_mm", "r2"} <= set(s["stats"]["all"][d])
        assert {"within_1_sigma", "within_2_sigma", "median_sigma_mm"} <= set(s["calibration"][d])
    assert set(s["bands_meet_target"]) <= {"0.50-0.75 m", "0.75-1.00 m", "1.00-1.20 m"}
    assert set(s["by_evidence"]) <= {"seen_face", "free_space", "model"}
    case = next(c for c in s["per_case"] if c["status"] == "ok")
    assert set(case["evidence"]) == set(case["uncertainty_mm"]) == {"length", "width", "height"}
    assert 0.0 <= s["yield"] <= 1.0 and s["measured_ok"] + len(s["low_confidence"]) <= s["measurable"]
    assert s["machine"]["cores"] >= 1 and s["machine"]["vector"]  # the figures say where they were measured


def test_capture_import_of_a_real_cloud_then_measure(tmp_path: Path) -> None:
    from edge.vision.bench_real import REALDATA_DIR

    out = tmp_path / "box"
    r = runner.invoke(
        app,
        ["capture", "import", str(REALDATA_DIR / "calibration" / "box.ply"), "--floor",
         str(REALDATA_DIR / "calibration" / "calibration.ply"), "--out", str(out)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "1 view(s) at -29.3 deg" in r.stdout and "the empty-floor recording" in r.stdout
    assert f"measure it with: edge measure {out}" in r.stdout
    cfg = tmp_path / "rigid.toml"
    cfg.write_text('[vision]\nbag_shape = "rigid"\nmax_uncertainty_mm = 8.0\n')
    r = runner.invoke(app, ["measure", "--json", "--config", str(cfg), str(out)])
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)
    assert row["status"] == "ok" and 600 < row["length_mm"] < 670 and row["evidence"]["height"] == "seen_face"
    r = runner.invoke(
        app,
        ["capture", "import", "--json", str(REALDATA_DIR / "example_1.ply"), "--out", str(tmp_path / "e1")],
    )
    doc = json.loads(r.stdout)
    assert doc["frames"][0]["depth"] == "depth_0.png" and doc["depth_noise_mm_at_1m"] > 0
    assert doc["views"][0]["source"].endswith("example_1.ply")


def test_capture_import_bad_input_exits_2_naming_the_problem(tmp_path: Path) -> None:
    (tmp_path / "x.ply").write_text("not a cloud")
    x, out = str(tmp_path / "x.ply"), ["--out", str(tmp_path / "o")]
    cases = [
        (["capture", "import", x, *out], "x.ply: no points"),
        (["capture", "import", str(tmp_path / "nope.ply"), *out], "nope.ply: recording not found"),
        (["capture", "import", x, *out, "--axes", "up"], "--axes 'up'"),
        (["capture", "import", x, *out, "--centre", "biggest"], "--centre 'biggest': expected"),
        (["capture", "import", x, *out, "--angles", "0", "--pose", str(tmp_path / "p.json")],
         "--pose and --angles both place the views"),
        (["capture", "import", str(tmp_path / "d.png"), *out, "--intrinsics", str(tmp_path / "none.json")],
         "none.json: intrinsics file not found"),
        (["capture"], "edge capture needs --out DIR"),
    ]  # fmt: skip
    for args, message in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert message in r.stderr, (message, r.stderr)
        assert "Traceback" not in r.output


def test_bench_pipeline_json_splits_per_view_stages_from_what_follows_the_last_view() -> None:
    r = runner.invoke(app, ["bench", "pipeline", "--json", "--runs", "1"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["frames"] == 3
    assert {"arch", "cpu", "vector", "cores", "load_1min", "onnxruntime"} <= set(s["machine"])
    stages = ("validate", "roi", "detect", "deproject", "refine")  # detect: the default ROI is the detector
    assert all(f"median_ms_{k}" in s for k in stages)
    assert s["median_ms_per_view_stages"] == pytest.approx(sum(s[f"median_ms_{k}"] for k in stages), abs=0.05)
    assert 0 < s["median_ms_after_last_view"] < s["median_ms_total"]
    # Measured as the station waits: the last view's own stages, then the finish (one run: one sum).
    assert s["median_ms_after_last_view"] == pytest.approx(
        s["median_ms_last_view"] + s["median_ms_finish"], abs=0.02
    )
    finish_stages = ("fuse", "plane", "segment", "dimensions")
    assert s["median_ms_finish"] >= sum(s[f"median_ms_{k}"] for k in finish_stages) - 0.05
    # The detect stage split into the network's run and the stage's own work around it.
    assert 0 < s["median_ms_detect_network"] < s["median_ms_detect"]
    assert s["median_ms_detect_beyond_network"] == pytest.approx(
        s["median_ms_detect"] - s["median_ms_detect_network"], abs=0.02
    )


def test_measure_json_stdout_is_only_json_with_the_detector_loading() -> None:
    # The detector logs when it loads; that line belongs on stderr, never in the JSON on stdout.
    r = runner.invoke(app, ["measure", "--json", str(FIXTURES / "capture-320")])
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert [row["status"] for row in rows] == ["ok"]
    assert "detect" in rows[0]["timings_ms"]


def test_bench_pipeline_runs_as_the_worker_with_its_threads_bounded_and_counts_cpu_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from edge.config import StationConfig
    from edge.vision.bench_pipeline import bench_pipeline_as_worker

    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    cfg = StationConfig.model_validate({"cycle": {"worker_threads": 1}})
    s = bench_pipeline_as_worker(1, cfg=cfg)
    assert s["worker_threads"] == 1 and s["status"] == "ok"  # the worker's libraries saw one thread
    assert s["median_ms_cpu"] > 0
    assert os.environ["OMP_NUM_THREADS"] == "7"  # the bench's own environment is restored
    # Through the worker's own calls: its heap warmed before the first view, outside every stage.
    assert s["median_ms_heap_warm"] > 0
    assert s["median_ms_wall"] >= s["median_ms_total"] + s["median_ms_heap_warm"] * 0.9


def test_bench_pipeline_json_on_stdout_is_only_json_though_its_worker_is_another_process() -> None:
    # The worker is spawned: its log lines reach the real stdout, which no CliRunner captures.
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "edge", "bench", "pipeline", "--runs", "1", "--json"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["status"] == "ok" and doc["runs"] == 1
