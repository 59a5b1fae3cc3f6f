"""`edge run --config` on its hardware path: the station assembled from config, not around the
simulated plant.  The hardware that is absent here is replaced at its lowest seam only: gpiozero's
MockFactory pins (the e-stop relay contact and the guard switch are driven like wires), the sim
motion driver, and the replay camera playing a recorded capture.  The PLC is a real pymodbus client
over loopback doing what the register map asks of a PLC program; systemd is a datagram socket."""

from __future__ import annotations

import asyncio
import re
import socket
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from gpiozero.pins.mock import MockFactory
from pymodbus.client import AsyncModbusTcpClient
from typer.testing import CliRunner

from edge.cli import app
from edge.config import StationConfig
from edge.controller.hardware import HardwareStation, hardware_config
from edge.controller.journal import JournalDb
from edge.errors import EdgeError
from edge.fieldbus.registers import BY_NAME, StatusBit, value_from_words
from edge.maintenance.sdnotify import SdNotifier
from edge.motion.sim import SimAxisDriver
from edge.packml import Command, State
from edge.vision.camera.base import CameraError

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

FIXTURE = Path(__file__).parents[1] / "fixtures" / "capture-320"
ESTOP_PIN, GUARD_PIN = 27, 22


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cfg(tmp_path: Path, captures: Path = FIXTURE, **over: Any) -> StationConfig:
    data: dict[str, Any] = {
        "station": {"state_dir": str(tmp_path / "state")},
        # The rig the fixture was recorded on (tests/fixtures/capture-320/truth.json).
        "rig": {"radius_m": 0.5818, "axis_height_m": 0.0599},
        "modbus": {"mode": "server", "bind_host": "127.0.0.1", "port": _free_port()},
        "opcua": {"enabled": False},
        # The e-stop and guard contacts are [safety] inputs here, so [gpio] does not claim them.
        "gpio": {"pin_factory": "mock", "estop_aux": {"enabled": False}, "guard": {"enabled": False}},
        "control": {"socket_path": str(tmp_path / "control.sock")},
        "camera": {"driver": "replay", "replay": {"captures": str(captures)}},
        "motion": {"driver": "sim", "rail": {"speed_deg_s": 180.0, "accel_deg_s2": 1000.0, "settle_s": 0.05}},
        "safety": {
            "estop_healthy": {"source": "gpio", "pin": ESTOP_PIN},
            "guard_closed": {"source": "gpio", "pin": GUARD_PIN},
        },
        "cycle": {"measure_worker": "thread"},
    }
    for key, value in over.items():
        data[key] = {**data.get(key, {}), **value}
    return StationConfig.model_validate(data)


class Systemd:
    """The notify socket systemd would pass in $NOTIFY_SOCKET."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.path = path
        self.lines: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.lines.extend(self.sock.recv(4096).decode().splitlines())
            except BlockingIOError:
                return self.lines

    def close(self) -> None:
        self.sock.close()


class Plc:
    """A PLC program: heartbeat and conveyor state every scan (FC16 102..103), Reset/Start, the
    bag trigger, and the result handshake (read 0..20, ack the sequence)."""

    def __init__(self, port: int) -> None:
        self.client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=3, retries=0)
        self.beat = 0
        self.conveyor_running = False
        self.results: list[list[int]] = []
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        assert await self.client.connect()
        self._task = asyncio.ensure_future(self._scan())

    async def _scan(self) -> None:
        while True:
            self.beat = (self.beat + 1) & 0xFFFF
            await self.client.write_registers(102, [self.beat, int(self.conveyor_running)])
            words = (await self.client.read_holding_registers(0, count=21)).registers
            self.words = words
            if words[3] >> StatusBit.RESULT_VALID & 1 and (
                not self.results or self.results[-1][5] != words[5]
            ):
                self.results.append(list(words))
                await self.client.write_register(101, words[5])
            await asyncio.sleep(0.05)

    async def command(self, value: int) -> None:
        assert not (await self.client.write_register(100, value)).isError()

    async def until(self, what: str, cond: Any, timeout_s: float = 60.0) -> None:
        for _ in range(int(timeout_s / 0.05)):
            if hasattr(self, "words") and cond(self.words):
                return
            await asyncio.sleep(0.05)
        raise AssertionError(f"PLC never saw {what}; registers {getattr(self, 'words', None)}")

    async def aclose(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        self.client.close()


async def _opcua_policies(port: int) -> set[str]:
    """The security policies the station's OPC UA endpoint offers (GetEndpoints needs no session)."""
    from asyncua import Client

    client = Client(f"opc.tcp://127.0.0.1:{port}/edge/", timeout=5)
    endpoints = await client.connect_and_get_server_endpoints()
    return {e.SecurityPolicyUri.rsplit("#", 1)[-1] for e in endpoints}


@pytest.fixture
async def pins() -> AsyncIterator[MockFactory]:
    factory = MockFactory()
    yield factory
    factory.close()


async def test_station_runs_on_configured_hardware_and_reports_to_systemd(
    tmp_path: Path, pins: MockFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # WatchdogSec=0.2s: pet every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    systemd = Systemd(tmp_path / "notify.sock")
    # OPC UA as on a rig: its own certificate, Basic256Sha256 only, no anonymous access.
    cfg = _cfg(tmp_path, opcua={"enabled": True, "bind_host": "127.0.0.1", "port": _free_port()})
    hw = HardwareStation(
        hardware_config(cfg), notifier=SdNotifier(address=str(systemd.path)), pin_factory=pins
    )
    plc = Plc(cfg.modbus.port)
    seen: dict[str, Any] = {}

    async def drive(station: Any) -> None:
        assert "READY=1" in systemd.drain(), "READY only once every part is up"
        # The contacts close once the inputs exist (opening a pulled-up pin lets it float high,
        # so until now the station read the e-stop chain open and latched that, as a real one
        # powered up with the chain open would).  The PLC's start-up: Clear, then Reset.
        pins.pin(ESTOP_PIN).drive_low()
        pins.pin(GUARD_PIN).drive_low()
        seen["opcua"] = await _opcua_policies(cfg.opcua.port)
        await plc.start()
        await plc.until("Aborted (chain was open at start)", lambda w: w[1] == State.ABORTED)
        await plc.command(int(Command.CLEAR))
        await plc.until("Stopped", lambda w: w[1] == State.STOPPED)
        await plc.command(int(Command.RESET))
        await plc.until("Idle", lambda w: w[1] == State.IDLE)
        await plc.command(int(Command.START))
        await plc.until("Execute + ready", lambda w: w[1] == State.EXECUTE and w[3] & 1)
        await plc.command(100)  # bag arrived (conveyor already stopped: register 103 = 0)
        await plc.until("result 1 acknowledged", lambda w: plc.results and not w[3] >> 2 & 1)
        # The guard opened while the rig is at rest: no fault, but the permissive is gone and the
        # PLC sees interlocks_healthy drop; closing it brings the bit back.
        pins.pin(GUARD_PIN).drive_high()
        healthy = 1 << StatusBit.INTERLOCKS_HEALTHY
        await plc.until("interlocks_healthy = 0", lambda w: not w[3] & healthy)
        seen["status"] = station.status()
        pins.pin(GUARD_PIN).drive_low()
        await plc.until("interlocks_healthy = 1", lambda w: w[3] & healthy and w[1] == State.EXECUTE)
        hw.request_stop()

    async def systemd_reads() -> None:  # as systemd does: its queue holds only ~10 datagrams
        while True:
            systemd.drain()
            await asyncio.sleep(0.02)

    reader = asyncio.ensure_future(systemd_reads())
    try:
        await asyncio.wait_for(hw.run(on_started=drive), 90)
    finally:
        reader.cancel()
        await plc.aclose()
    lines = systemd.drain()
    systemd.close()
    assert lines.count("READY=1") == 1
    assert lines.count("WATCHDOG=1") >= 2, "the event loop pets the watchdog"
    assert "STOPPING=1" in lines and lines.index("STOPPING=1") > lines.index("READY=1")
    assert any(line.startswith("STATUS=Execute") for line in lines)

    assert seen["opcua"] == {"Basic256Sha256", "Aes128_Sha256_RsaOaep"}, "no None policy on a rig"
    words = plc.results[0]
    status = words[BY_NAME["result_status"].address]
    length = value_from_words(words[11:13], "float32", "ABCD")
    assert status == 1, f"the replayed bag measured OK (status {status}, reason {words[7]})"
    assert length == pytest.approx(240.6, abs=10.0)  # truth.json: 240.6 x 180.8 x 102.6 mm
    assert value_from_words(words[13:15], "float32", "ABCD") == pytest.approx(180.8, abs=10.0)
    assert value_from_words(words[15:17], "float32", "ABCD") == pytest.approx(102.6, abs=10.0)
    assert seen["status"]["interlocks"]["guard_closed"] is False

    db = JournalDb(Path(cfg.station.state_dir) / cfg.journal.file)
    try:
        [rec] = db.history()
    finally:
        db.close()
    assert (rec.sequence, rec.status, rec.acked) == (1, "ok", True)
    assert rec.length_mm == pytest.approx(length, abs=0.01)
    # Shut down safely: the rail's drive is de-energised and the journal is closed.
    driver = hw.station.rig.rail.driver if hw.station is not None else None
    assert isinstance(driver, SimAxisDriver) and not driver.energised


async def test_a_part_that_cannot_start_stops_the_start_and_closes_the_others(
    tmp_path: Path, pins: MockFactory
) -> None:
    empty = tmp_path / "nothing-recorded"
    empty.mkdir()
    cfg = _cfg(tmp_path, captures=empty)
    hw = HardwareStation(hardware_config(cfg), notifier=SdNotifier(address=None), pin_factory=pins)
    with pytest.raises(CameraError, match=r"camera\.replay\.captures .*no edge-capture/1 directory"):
        await hw.run()
    assert hw.station is None
    # The supervisor and the rig gave their pins back: a second start can claim them again.
    hw2 = HardwareStation(
        hardware_config(_cfg(tmp_path)), notifier=SdNotifier(address=None), pin_factory=pins
    )
    station = await hw2.assemble()
    await station.aclose()
    await hw2.aclose()


async def test_corrupt_detector_model_is_a_start_up_error_naming_the_file(
    tmp_path: Path, pins: MockFactory
) -> None:
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"not an onnx model")
    cfg = _cfg(tmp_path, vision={"roi": "detector", "detector": {"model_path": str(bad)}})
    hw = HardwareStation(cfg, notifier=SdNotifier(address=None), pin_factory=pins)
    with pytest.raises(EdgeError, match=re.escape(str(bad))):
        await hw.assemble()
    assert not (Path(cfg.station.state_dir) / cfg.journal.file).exists(), "nothing started half-way"


async def test_state_dir_that_cannot_be_written_is_named(tmp_path: Path, pins: MockFactory) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cfg = _cfg(tmp_path, station={"state_dir": str(blocker / "state")})
    with pytest.raises(EdgeError, match=r"station.state_dir .*file/state.*cannot create"):
        await HardwareStation(cfg, notifier=SdNotifier(address=None), pin_factory=pins).assemble()


def test_cli_sim_only_options_need_sim(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["run", "--faults", "estop@1", "--state-dir", str(tmp_path)])
    assert r.exit_code == 2
    assert "--faults is for the simulated station; add --sim" in r.output


def test_cli_missing_camera_library_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The dev extra installs pyrealsense2 (for the recording tests); hide it, as on a station without it.
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    toml = tmp_path / "edge.toml"
    toml.write_text(
        f'[station]\nstate_dir = "{tmp_path / "state"}"\n[gpio]\npin_factory = "mock"\n'
        f'[control]\nsocket_path = "{tmp_path / "c.sock"}"\n[opcua]\nenabled = false\n'
        f"[modbus]\nport = {_free_port()}\n"
    )
    r = CliRunner().invoke(app, ["run", "--config", str(toml)])
    assert r.exit_code == 1
    assert "error: the realsense camera driver needs pyrealsense2" in r.output
    assert "Traceback" not in r.output


def test_edge_run_as_systemd_starts_it_and_sigterm_stops_it_cleanly(tmp_path: Path) -> None:
    """The real command in its own process, as edge.service runs it: READY=1, then SIGTERM → exit 0."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = _cfg(tmp_path)
    toml = tmp_path / "edge.toml"
    toml.write_text(
        f'[station]\nstate_dir = "{cfg.station.state_dir}"\n'
        f"[rig]\nradius_m = 0.5818\naxis_height_m = 0.0599\n"
        f'[modbus]\nbind_host = "127.0.0.1"\nport = {cfg.modbus.port}\n'
        f"[opcua]\nenabled = false\n"
        f'[gpio]\npin_factory = "mock"\n'
        f'[control]\nsocket_path = "{tmp_path / "control.sock"}"\n'
        f'[camera]\ndriver = "replay"\n[camera.replay]\ncaptures = "{FIXTURE}"\n'
        f'[motion]\ndriver = "sim"\n'
    )
    systemd = Systemd(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(systemd.path), "WATCHDOG_USEC": "1000000"}
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge", "run", "--config", str(toml)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while "READY=1" not in systemd.drain():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "no READY=1 within 60 s"
            time.sleep(0.05)
        time.sleep(1.2)  # a watchdog period
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = systemd.drain()
    systemd.close()
    assert proc.returncode == 0, err.decode()[-2000:]
    assert "WATCHDOG=1" in lines, "petted while running"
    assert "STOPPING=1" in lines
    assert b"station_stopped" in err and b"Traceback" not in err
