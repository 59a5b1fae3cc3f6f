"""Config: validated at load, errors name the key, value, unit and range; the example file is current."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.config import StationConfig, config_from_dict, example_toml, load_config
from edge.errors import ConfigError

EXAMPLE = Path(__file__).parents[1] / "deploy" / "edge.example.toml"


def test_defaults_validate() -> None:
    cfg = StationConfig()
    assert cfg.rig.angles_deg == [-60.0, 0.0, 60.0]


def test_error_names_path_value_unit_and_range() -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict({"rig": {"radius_m": 0.1}})
    msg = str(info.value)
    assert "rig.radius_m = 0.1" in msg and "(unit: m)" in msg and "(allowed: (0.2, 3.0])" in msg


def test_unknown_key_and_bad_types_are_errors() -> None:
    with pytest.raises(ConfigError, match=r"vision.roi_stage is not a known key"):
        config_from_dict({"vision": {"roi_stage": "x"}})
    with pytest.raises(ConfigError, match=r"rig.angles_deg"):
        config_from_dict({"rig": {"angles_deg": [0, 0]}})
    with pytest.raises(ConfigError, match=r"outside -90..90"):
        config_from_dict({"rig": {"angles_deg": [0, 120]}})


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[rig\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(p)


def test_example_file_is_current_and_loads_to_the_defaults() -> None:
    assert EXAMPLE.read_text() == example_toml(), (
        "deploy/edge.example.toml is stale: run `edge config example`"
    )
    loaded = StationConfig.model_validate(tomllib.loads(EXAMPLE.read_text()))
    assert loaded == StationConfig()


def test_config_check_command(tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["config", "check", str(EXAMPLE)])
    assert r.exit_code == 0 and "OK" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[vision]\ngrid_mm = 50\n")
    r = runner.invoke(app, ["config", "check", str(bad)])
    assert r.exit_code == 2 and "vision.grid_mm = 50" in r.stderr and "(unit: mm)" in r.stderr
