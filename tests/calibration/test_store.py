from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import pytest

from edge.calibration.store import calibration_files, latest_calibration, save_calibration
from edge.config import StationConfig, apply_calibration, config_from_dict
from edge.errors import CalibrationError

T0 = datetime(2026, 12, 13, 8, 0, 0, tzinfo=UTC)
T1 = datetime(2026, 12, 13, 9, 0, 0, tzinfo=UTC)
RIG = {"radius_m": 0.58, "axis_height_m": 0.07, "angle_offsets_deg": {"-60": 1.2, "0": -0.8, "60": 0.5}}


def test_new_runs_keep_the_previous_file_and_the_newest_wins(tmp_path: Path) -> None:
    first = save_calibration(tmp_path, "rig", {**RIG, "radius_m": 0.57}, now=T0)
    second = save_calibration(tmp_path, "rig", RIG, now=T1)
    assert first.name == "rig-20261213T080000000000Z.json"
    assert calibration_files(tmp_path, "rig") == [first, second]
    assert json.loads(first.read_text())["radius_m"] == 0.57
    latest = latest_calibration(tmp_path, "rig")
    assert latest is not None and latest["radius_m"] == 0.58 and latest["path"] == str(second)


def test_same_timestamp_never_overwrites(tmp_path: Path) -> None:
    a = save_calibration(tmp_path, "plane", {"coeffs": [0, 0, 1, 0]}, now=T0)
    b = save_calibration(tmp_path, "plane", {"coeffs": [0, 0, 1, 0.001]}, now=T0)
    assert a != b and b.name.endswith("-1.json")
    latest = latest_calibration(tmp_path, "plane")
    assert latest is not None and latest["coeffs"][3] == 0.001


def test_kinds_are_kept_apart(tmp_path: Path) -> None:
    save_calibration(tmp_path, "rig", RIG, now=T0)
    assert latest_calibration(tmp_path, "scale") is None
    assert latest_calibration(tmp_path / "nowhere", "rig") is None


def test_apply_folds_every_kind_into_the_config(tmp_path: Path) -> None:
    save_calibration(tmp_path, "rig", RIG, now=T0)
    save_calibration(tmp_path, "plane", {"coeffs": [0.0, 0.001, 1.0, -0.0005]}, now=T0)
    save_calibration(tmp_path, "scale", {"factors": {"length": 1.01, "width": 0.99, "height": 1.002}}, now=T0)
    cfg = apply_calibration(config_from_dict({"vision": {"belt_plane": "calibrated"}}), tmp_path)
    assert cfg.rig.radius_m == 0.58 and cfg.rig.axis_height_m == 0.07
    assert cfg.rig.offset_for(-60.0) == 1.2
    assert cfg.vision.belt_plane_coeffs == [0.0, 0.001, 1.0, -0.0005]
    assert (cfg.vision.scale.length, cfg.vision.scale.width, cfg.vision.scale.height) == (1.01, 0.99, 1.002)


def test_apply_without_files_changes_nothing(tmp_path: Path) -> None:
    cfg = StationConfig()
    assert apply_calibration(cfg, tmp_path) is cfg


def test_corrupt_newest_file_is_named(tmp_path: Path) -> None:
    path = save_calibration(tmp_path, "rig", RIG, now=T0)
    path.write_text("{not json", encoding="utf-8")
    with pytest.raises(CalibrationError, match=rf"{path.name}: invalid JSON at line 1"):
        apply_calibration(StationConfig(), tmp_path)


def test_out_of_range_calibration_is_refused_like_config(tmp_path: Path) -> None:
    save_calibration(tmp_path, "scale", {"factors": {"length": 2.0, "width": 1.0, "height": 1.0}}, now=T0)
    with pytest.raises(Exception, match=r"vision\.scale\.length = 2\.0"):
        apply_calibration(StationConfig(), tmp_path)
