from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
from typer.testing import CliRunner

from edge.cli import app
from tests.calibration.conftest import INJECTED_OFFSETS_DEG

runner = CliRunner()


def _rig_toml(tmp_path: Path) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text("[rig]\nradius_m = 0.55\naxis_height_m = 0.05\n", encoding="utf-8")
    return p


def test_calibrate_rig_writes_file_and_report(tmp_path: Path, box_captures: list[Path]) -> None:
    res = runner.invoke(
        app,
        [
            "calibrate",
            "rig",
            "--json",
            "--config",
            str(_rig_toml(tmp_path)),
            "--state-dir",
            str(tmp_path / "state"),
            *map(str, box_captures),
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(doc["angle_offsets_deg"]) == {"-60", "0", "60"}
    assert abs(doc["angle_offsets_deg"]["-60"] - INJECTED_OFFSETS_DEG[0]) < 0.05
    assert Path(doc["file"]).is_file() and Path(doc["file"]).parent == tmp_path / "state" / "calibration"
    png = cv2.imread(doc["report"])
    assert png is not None and png.shape[0] > 300


def test_calibrate_plane_and_a_second_run_keeps_the_first(tmp_path: Path, empty_captures: list[Path]) -> None:
    args = ["calibrate", "plane", "--json", "--state-dir", str(tmp_path), *map(str, empty_captures)]
    first = runner.invoke(app, args)
    second = runner.invoke(app, args)
    assert first.exit_code == 0 and second.exit_code == 0, first.output + second.output
    files = sorted((tmp_path / "calibration").glob("plane-*.json"))
    assert len(files) == 2
    assert len(json.loads(files[0].read_text())["coeffs"]) == 4
    assert len(list((tmp_path / "calibration").glob("plane-*.png"))) == 2
    assert json.loads(first.stdout.splitlines()[-1])["restart_needed"] is True


def test_a_calibration_says_the_running_station_needs_a_restart(
    tmp_path: Path, empty_captures: list[Path]
) -> None:
    res = runner.invoke(app, ["calibrate", "plane", "--state-dir", str(tmp_path), *map(str, empty_captures)])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines()[-1] == (
        "the running station applies it only after a restart: sudo systemctl restart edge "
        "(`edge status` shows a calibration newer on disk until then)"
    )


def test_calibrate_scale_json_has_before_and_after(
    tmp_path: Path, reference_bag_captures: tuple[list[Path], tuple[float, float, float]]
) -> None:
    caps, (length, width, height) = reference_bag_captures
    res = runner.invoke(
        app,
        [
            "calibrate",
            "scale",
            "--json",
            "--reference",
            f"{length:.2f}x{width:.2f}x{height:.2f}",
            "--state-dir",
            str(tmp_path),
            *map(str, caps),
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(doc) >= {"before", "after", "factors", "file", "report"}
    for axis in ("length", "width", "height"):
        assert abs(doc["after"][axis]["bias_mm"]) <= abs(doc["before"][axis]["bias_mm"]) + 1e-6
    # The camera reads 1 % deep: the height (a depth difference) must be corrected down.
    assert doc["factors"]["height"] < 1.0


def test_missing_capture_is_one_clear_line(tmp_path: Path) -> None:
    res = runner.invoke(app, ["calibrate", "rig", "--state-dir", str(tmp_path), str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert res.stderr.strip() == f"error: {tmp_path / 'nope'}: capture directory not found"
    assert not (tmp_path / "calibration").exists()


def test_bad_reference_is_one_clear_line(tmp_path: Path) -> None:
    res = runner.invoke(
        app, ["calibrate", "scale", "--reference", "big", "--state-dir", str(tmp_path), str(tmp_path)]
    )
    assert res.exit_code == 2
    assert "error: --reference 'big': expected LxWxH in mm" in res.stderr


def test_measure_applies_the_newest_scale_calibration(tmp_path: Path) -> None:
    from edge.calibration.store import save_calibration
    from tests.conftest import FIXTURES

    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[station]\nstate_dir = "{tmp_path}"\n', encoding="utf-8")
    capture = str(FIXTURES / "capture-320")

    def measured() -> dict[str, float]:
        res = runner.invoke(app, ["measure", "--json", "--config", str(cfg), capture])
        assert res.exit_code == 0, res.output
        row = json.loads(res.stdout.strip().splitlines()[-1])
        assert row["status"] == "ok", row
        return row

    raw = measured()
    save_calibration(tmp_path, "scale", {"factors": {"length": 1.02, "width": 0.98, "height": 1.01}})
    corrected = measured()
    assert corrected["length_mm"] == pytest.approx(raw["length_mm"] * 1.02, abs=0.02)
    assert corrected["width_mm"] == pytest.approx(raw["width_mm"] * 0.98, abs=0.02)
    assert corrected["height_mm"] == pytest.approx(raw["height_mm"] * 1.01, abs=0.02)
