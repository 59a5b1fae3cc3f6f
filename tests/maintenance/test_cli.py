from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.maintenance.control import ControlServer
from tests.maintenance.fakes import FakeController

runner = CliRunner()


@pytest.fixture
def controller(tmp_path: Path) -> Iterator[tuple[Path, FakeController]]:
    """A control server on its own event loop thread, as the real controller would run it."""
    fake = FakeController()
    path = tmp_path / "control.sock"
    loop = asyncio.new_event_loop()
    server = ControlServer(fake, path)
    ready = threading.Event()

    def run() -> None:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(server.start())
        ready.set()
        loop.run_forever()
        loop.run_until_complete(server.aclose())

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(5)
    yield path, fake
    loop.call_soon_threadsafe(loop.stop)
    thread.join(5)
    loop.close()


def test_status_is_grouped_for_a_person(controller: tuple[Path, FakeController]) -> None:
    path, _ = controller
    res = runner.invoke(app, ["status", "--socket", str(path)])
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == [
        "State       Idle, unit mode Production",
        "Fault       none",
        "Counters    ok 3",
    ]


def test_status_json(controller: tuple[Path, FakeController]) -> None:
    path, _ = controller
    res = runner.invoke(app, ["status", "--json", "--socket", str(path)])
    assert json.loads(res.stdout)["unit_mode"] == "Production"


def test_jog_refused_outside_maintenance_is_one_line(controller: tuple[Path, FakeController]) -> None:
    path, fake = controller
    res = runner.invoke(app, ["jog", "--angle", "30", "--socket", str(path)])
    assert res.exit_code == 2
    assert res.stderr == (
        "error: jog needs unit mode Maintenance (now Production)\n"
        "hint: run `edge unit-mode maintenance`, then `edge jog`\n"
    )
    assert fake.angle_deg == 0.0


def test_home_jog_capture_in_maintenance(
    controller: tuple[Path, FakeController], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path, fake = controller
    fake.mode = "Maintenance"
    assert runner.invoke(app, ["home", "--socket", str(path)]).stdout == "homed\n"
    assert runner.invoke(app, ["jog", "--angle", "-45.5", "--socket", str(path)]).stdout == "at -45.5 deg\n"
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["capture", "--out", "caps/c1", "--socket", str(path)])
    assert res.exit_code == 0, res.output
    # A relative directory is sent as an absolute path: the controller has another working directory.
    moves = [c for c in fake.calls if c[0] != "status"]  # the progress polls the status meanwhile
    assert moves[-1] == ("capture", str(tmp_path / "caps" / "c1"))
    assert res.stdout == f"captured {tmp_path / 'caps' / 'c1'}\n"
    assert fake.angle_deg == -45.5


def test_out_of_range_angle_is_refused_before_sending(controller: tuple[Path, FakeController]) -> None:
    path, fake = controller
    res = runner.invoke(app, ["jog", "--angle", "120", "--socket", str(path)])
    assert res.exit_code == 2
    assert fake.calls == []


def test_no_controller(tmp_path: Path) -> None:
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[station]\nstate_dir = "{tmp_path}"\n', encoding="utf-8")
    res = runner.invoke(app, ["status", "--config", str(cfg)])
    assert res.exit_code == 2
    assert res.stderr == (
        f"error: controller not running at {tmp_path / 'control.sock'}\n"
        "hint: `systemctl status edge`; the CLI finds the socket from --config, else $EDGE_CONFIG, "
        "else /etc/edge/edge.toml\n"
    )


def test_config_resolution_order(tmp_path: Path) -> None:
    from edge.maintenance.config import SYSTEM_CONFIG, resolve_config_path

    given = tmp_path / "given.toml"
    assert resolve_config_path(given, env={"EDGE_CONFIG": "/x.toml"}) == given
    assert resolve_config_path(None, env={"EDGE_CONFIG": "/x.toml"}) == Path("/x.toml")
    assert resolve_config_path(None, env={}) == (SYSTEM_CONFIG if SYSTEM_CONFIG.is_file() else None)


def test_edge_config_env_points_the_cli_at_the_station(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[control]\nsocket_path = "{tmp_path}/ctl.sock"\n', encoding="utf-8")
    monkeypatch.setenv("EDGE_CONFIG", str(cfg))
    res = runner.invoke(app, ["home"])
    assert res.stderr.splitlines()[0] == f"error: controller not running at {tmp_path}/ctl.sock"


def test_unit_mode_and_reset(controller: tuple[Path, FakeController]) -> None:
    path, fake = controller
    res = runner.invoke(app, ["unit-mode", "Maintenance", "--socket", str(path)])
    assert res.exit_code == 0, res.output
    assert res.stdout == "unit mode maintenance\n"
    assert fake.mode == "Maintenance"
    assert runner.invoke(app, ["clear", "--socket", str(path)]).stdout == "clear: Aborted -> Stopped\n"
    assert fake.calls[-2:] == [("set_unit_mode", "Maintenance"), ("command", "clear")]


def test_a_refused_packml_command_prints_its_hint_and_exits_2(
    controller: tuple[Path, FakeController],
) -> None:
    path, fake = controller
    res = runner.invoke(app, ["reset", "--socket", str(path)])
    assert res.exit_code == 2
    assert res.stdout == ""
    assert res.stderr == "error: command Reset is not legal in state Aborted\nhint: run `edge clear`\n"
    assert fake.calls == [("command", "reset")]


def test_every_packml_command_is_an_edge_command() -> None:
    from edge.packml import Command

    for cmd in Command:
        res = runner.invoke(app, [cmd.name.lower(), "--help"])
        assert res.exit_code == 0, cmd
        assert f"PackML {cmd.name.title()} ({cmd.value})" in " ".join(res.stdout.split())


def test_unknown_unit_mode_is_refused_before_sending(controller: tuple[Path, FakeController]) -> None:
    path, fake = controller
    res = runner.invoke(app, ["unit-mode", "turbo", "--socket", str(path)])
    assert res.exit_code == 2
    assert fake.calls == []


def test_a_long_capture_shows_its_progress_as_plain_lines_when_not_on_a_terminal(
    controller: tuple[Path, FakeController], tmp_path: Path
) -> None:
    path, fake = controller
    fake.mode, fake.capture_s = "Maintenance", 1.6
    res = runner.invoke(app, ["capture", "--out", str(tmp_path / "c"), "--socket", str(path)])
    assert res.exit_code == 0, res.output
    assert res.stdout == f"captured {tmp_path / 'c'}\n"  # the result alone on stdout
    steps = [line.split(", ")[0] for line in res.stderr.splitlines()]
    # one plain line per step (no carriage returns off a terminal), each with its elapsed time
    assert steps == ["capture: view 1/2: grabbing at -60 deg", "capture: view 2/2: grabbing at 60 deg"]
    assert "\r" not in res.stderr and all(line.endswith(" s") for line in res.stderr.splitlines())


def test_a_capture_that_fails_after_its_progress_still_exits_2(
    controller: tuple[Path, FakeController], tmp_path: Path
) -> None:
    path, fake = controller
    fake.mode, fake.capture_s = "Maintenance", 1.2
    res = runner.invoke(app, ["capture", "--out", str(tmp_path / "full"), "--socket", str(path)])
    assert res.exit_code == 2
    assert res.stderr.splitlines()[-1] == "error: capture failed: disk full"
    assert res.stdout == ""
