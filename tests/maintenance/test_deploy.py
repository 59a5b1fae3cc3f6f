"""The deploy/ files: the unit passes systemd-analyze, the script parses, the example config validates."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from edge.config import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(DEPLOY / "edge.service")
    return parser


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze is not installed (apt-get install systemd)",
)
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    # verify insists that ExecStart exists: point a copy at a real executable, keep everything else.
    text = (DEPLOY / "edge.service").read_text(encoding="utf-8")
    assert re.search(r"^ExecStart=/opt/edge/venv/bin/edge run ", text, re.M)
    copy = tmp_path / "edge.service"
    copy.write_text(
        re.sub(r"^ExecStart=\S+", f"ExecStart={shutil.which('true')}", text, flags=re.M), encoding="utf-8"
    )
    res = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    # verify only warns about unknown keys and bad values; those are errors for us.
    problems = [line for line in res.stderr.splitlines() if str(copy) in line]
    assert problems == []


def test_unit_hardening_and_watchdog() -> None:
    svc = _unit()["Service"]
    assert svc["Type"] == "notify"
    assert svc["WatchdogSec"] == "10s"
    assert svc["Restart"] == "on-failure"
    assert svc["User"] == "edge"
    assert svc["SupplementaryGroups"].split() == ["gpio", "plugdev"]
    assert svc["NoNewPrivileges"] == "yes"
    assert svc["ProtectSystem"] == "strict"
    assert "/var/lib/edge" in svc["ReadWritePaths"].split()
    assert svc["StateDirectory"] == "edge" and svc["RuntimeDirectory"] == "edge"


def test_unit_leaves_device_access_to_groups() -> None:
    # Any DeviceAllow= (also implied by ProtectClock=) closes the device policy: no GPIO, no camera.
    svc = _unit()["Service"]
    for key in ("DeviceAllow", "ProtectClock"):
        assert key not in svc
    assert svc["PrivateDevices"] == "no" and svc["DevicePolicy"] == "auto"


def test_example_config_is_valid_and_matches_the_unit() -> None:
    cfg = load_config(DEPLOY / "edge.rig.example.toml")
    svc = _unit()["Service"]
    assert cfg.station.state_dir in svc["ReadWritePaths"].split()
    assert cfg.control.socket_path is not None
    assert str(Path(cfg.control.socket_path).parent) in svc["ReadWritePaths"].split()
    assert cfg.control.group == svc["Group"]
    stepper = cfg.motion.gpio_stepper
    stepper_pins = {
        f"GPIO{p}"
        for p in (
            stepper.step_pin,
            stepper.dir_pin,
            stepper.enable_pin,
            stepper.home_pin,
            stepper.limit_min_pin,
            stepper.limit_max_pin,
        )
    }
    inputs = {s.pin for s in cfg.gpio.wired().values()}
    assert stepper_pins.isdisjoint(inputs)
    # A real rig reads its e-stop chain and guard from pins and its conveyor/heartbeat from the PLC;
    # nothing is left on the simulated station's io.* signals, which nobody writes on a rig.
    assert cfg.safety.estop_healthy.source == "gpio" and cfg.safety.guard_closed.source == "gpio"
    for src in (cfg.safety.conveyor_stopped, cfg.safety.plc_heartbeat_fresh):
        assert src.source == "gpio" or src.signal.startswith("plc.")
    assert cfg.camera.driver == "realsense" and cfg.gpio.pin_factory == "lgpio"


def test_udev_rule_matches_the_d435i() -> None:
    rules = [
        line
        for line in (DEPLOY / "99-realsense.rules").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert rules
    for line in rules:
        assert re.search(r'ATTRS?\{idVendor\}=="8086"', line) and re.search(
            r'ATTRS?\{idProduct\}=="0b3a"', line
        )
    assert any('GROUP:="plugdev"' in line and 'MODE:="0660"' in line for line in rules)


def test_install_script_parses() -> None:
    res = subprocess.run(
        ["bash", "-n", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 0, res.stderr


@pytest.mark.skipif(
    shutil.which("shellcheck") is None, reason="shellcheck is not installed (apt-get install shellcheck)"
)
def test_install_script_is_shellcheck_clean() -> None:
    res = subprocess.run(
        ["shellcheck", str(DEPLOY / "install.sh")], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stdout


def test_install_script_refuses_without_root_or_unknown_options() -> None:
    res = subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), "--frobnicate"], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 2
    assert "install.sh: unknown option --frobnicate" in res.stderr
    res = subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), "--prefix"], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 2
    assert res.stderr == "install.sh: --prefix needs a directory\n"
