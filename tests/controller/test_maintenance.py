"""The maintenance API the technician's CLI uses: rig moves only in Maintenance, only with the
interlocks made; status is plain data."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from edge.controller.acting import WorkFailed
from edge.controller.errors import StationError
from edge.controller.maintenance import maintenance_refusal, parse_unit_mode
from edge.controller.sim_station import SimulatedStation
from edge.faults import FaultCode
from edge.packml import Command, MoveKind, State, UnitMode
from edge.safety.interlock import Permissive
from edge.vision.capture import read_capture
from tests.controller.sim_helpers import scanned_sim_station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


@pytest.fixture
async def sim(tmp_path: Path) -> AsyncIterator[SimulatedStation]:
    async with scanned_sim_station(tmp_path) as s:
        yield s


async def _until(sim: SimulatedStation, state: State) -> None:
    for _ in range(2000):
        if sim.station.machine.state is state:
            return
        await sim.clock.sleep(0.05)
    raise AssertionError(f"station never reached {state.name}; it is in {sim.station.machine.state.name}")


async def test_moves_need_maintenance_mode_and_the_interlocks(sim: SimulatedStation, tmp_path: Path) -> None:
    st = sim.station
    with pytest.raises(StationError, match="jog needs unit mode Maintenance") as ei:
        await st.maintenance.jog(-30.0)
    assert ei.value.hint == (
        "in Stopped (unit mode Production): run `edge unit-mode maintenance`, then `edge reset`, "
        "then `edge jog`"
    )
    st.maintenance.set_unit_mode("maintenance")
    assert await st.command(Command.RESET)
    await _until(sim, State.IDLE)  # Resetting homed the rig
    assert st.rig.homed

    assert await st.maintenance.jog(-30.0) == pytest.approx(-30.0, abs=0.3)
    status = st.status()
    assert status["state"] == "Idle" and status["unit_mode"] == "Maintenance" and status["rig"]["homed"]
    assert status["interlocks"]["guard_closed"] and status["fault"] is None

    sim.plant.guard_closed = False
    await sim.clock.sleep(0.2)
    with pytest.raises(StationError, match=r"^jog refused: guard_closed does not hold") as ei:
        await st.maintenance.jog(10.0)
    assert ei.value.hint == "make guard_closed hold (`edge status`: permissives), then run `edge jog` again"
    assert st.rig.rail.position_deg == pytest.approx(-30.0, abs=0.3)  # nothing moved
    sim.plant.guard_closed = True
    await sim.clock.sleep(0.2)

    await sim.conveyor.next_bag()
    out = await st.maintenance.capture(tmp_path / "cap")
    cap = read_capture(out)
    assert [f.angle_deg for f in cap.frames] == [-60.0, 0.0, 60.0]
    assert all(f.camera_to_world is not None for f in cap.frames)

    with pytest.raises(StationError, match="unit mode 'turbo' is not one of"):
        st.maintenance.set_unit_mode("turbo")
    assert st.machine.mode is UnitMode.MAINTENANCE


async def test_clear_is_refused_while_the_estop_is_pressed_and_the_station_stays_aborted(
    sim: SimulatedStation,
) -> None:
    st = sim.station
    sim.plant.estop_healthy = False
    await _until(sim, State.ABORTED)  # fault 101 latched at rest: the status loop aborts
    with pytest.raises(
        StationError,
        match=r"^clear: the station ended in Aborted, not Stopped "
        r"\(Clearing failed: reset refused: estop_healthy",
    ) as ei:
        await st.maintenance.command("clear")
    # The Clearing work (the same as for the PLC's 9) found the cause; the station aborted again.
    assert st.machine.state is State.ABORTED and st.status()["fault"]["code"] == 101
    assert ei.value.hint == ("remove the cause; then in Aborted (unit mode Production): run `edge clear`")
    sim.plant.estop_healthy = True
    await sim.clock.sleep(0.2)
    assert await st.maintenance.command("clear") == {
        "command": "Clear",
        "from": "Aborted",
        "state": "Stopped",
    }
    assert st.status()["fault"] is None and st.status()["next"] == (
        "in Stopped (unit mode Production): run `edge reset`"
    )


async def test_a_reset_whose_homing_meets_the_conveyor_is_a_failure_not_a_success(
    sim: SimulatedStation,
) -> None:
    st = sim.station
    st.maintenance.set_unit_mode("maintenance")
    reset = asyncio.ensure_future(st.maintenance.command("reset"))
    for _ in range(2000):
        if st.rig.rail.moving:
            break
        await sim.clock.sleep(0.01)
    assert st.rig.rail.moving  # Resetting is homing the rail
    sim.plant.conveyor_running = True  # the line starts its belt mid-move
    with pytest.raises(StationError, match=r"^reset: the station ended in Aborted, not Idle \(") as ei:
        await reset
    assert "fault 103 (CONVEYOR_RUNNING)" in str(ei.value)
    assert ei.value.hint == (
        "remove the cause; then in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`"
    )
    assert not getattr(st.rig.rail.driver, "energised", True)  # failed to motor off


async def test_a_failed_work_names_the_fault_it_latched_in_either_order(sim: SimulatedStation) -> None:
    # CI's order: the move reported where it stopped ("stopped at -0.107 deg (interlock ...)"),
    # without the fault's number, while the supervisor had latched fault 103.
    st = sim.station
    st.maintenance.packml.last_failure = WorkFailed(State.RESETTING, "MotionStopped: stopped at 0.1 deg")
    st.supervisor.interlock.latch(FaultCode.CONVEYOR_RUNNING, "conveyor_stopped dropped", 0.0)
    assert st.maintenance._why_not(State.RESETTING) == (
        "Resetting failed: MotionStopped: stopped at 0.1 deg; "
        "fault 103 (CONVEYOR_RUNNING): conveyor_stopped dropped"
    )
    # A reason that already names it is not repeated.
    said = "MotionStopped: interlock tripped: fault 103 (CONVEYOR_RUNNING): conveyor_stopped dropped"
    st.maintenance.packml.last_failure = WorkFailed(State.RESETTING, said)
    assert st.maintenance._why_not(State.RESETTING) == f"Resetting failed: {said}"


async def test_commands_follow_packml_and_name_what_to_do_next(sim: SimulatedStation) -> None:
    st = sim.station
    with pytest.raises(StationError, match=r"^command Start is not legal in state Stopped") as ei:
        await st.maintenance.command("start")
    assert ei.value.hint == "in Stopped (unit mode Production): run `edge reset`, then `edge start`"
    with pytest.raises(StationError, match=r"^'go' is not a PackML command \(known: reset, start, stop"):
        await st.maintenance.command("go")
    assert st.machine.state is State.STOPPED  # nothing was sent
    assert (await st.maintenance.command("reset"))["state"] == "Idle"
    assert st.rig.homed
    assert (await st.maintenance.command("start"))["state"] == "Execute"
    with pytest.raises(StationError, match="unit mode cannot change") as ei:
        st.maintenance.set_unit_mode("maintenance")
    assert (
        ei.value.hint
        == "in Execute (unit mode Production): run `edge stop`, then `edge unit-mode maintenance`"
    )
    assert (await st.maintenance.command("hold"))["state"] == "Held"
    assert (await st.maintenance.command("unhold"))["state"] == "Execute"
    assert (await st.maintenance.command("abort"))["state"] == "Aborted"
    assert not getattr(st.rig.rail.driver, "energised", True)  # Abort de-energised the rail


async def test_shutdown_mid_move_stops_the_rig_and_records_the_bag(
    sim: SimulatedStation, tmp_path: Path
) -> None:
    from edge.controller import sequencer as sq
    from edge.controller.journal import JournalDb
    from edge.fieldbus.base import BagArrived

    st = sim.station
    assert await st.command(Command.RESET)
    await _until(sim, State.IDLE)
    assert await st.command(Command.START)
    await _until(sim, State.EXECUTE)
    await sim.conveyor.next_bag()
    st.handle_event(BagArrived("test"))
    for _ in range(2000):
        if st.sequencer.phase is sq.Phase.MOVING and st.rig.rail.moving:
            break
        await sim.clock.sleep(0.01)
    assert st.rig.rail.moving
    await st.aclose()
    driver = st.rig.rail.driver
    assert not getattr(driver, "energised", True)  # de-energised on the way out
    db = JournalDb(tmp_path / sim.cfg.journal.file)
    (rec,) = db.history()
    db.close()
    assert rec.final and rec.status == "failed" and rec.reason == "aborted"
    assert "shutting down" in (rec.message or "")


async def test_the_cli_reaches_the_station_over_its_control_socket(sim: SimulatedStation) -> None:
    from edge.maintenance.control import ControlClient, ControlError, socket_path_for

    path = socket_path_for(sim.cfg.control.socket_path, sim.cfg.station.state_dir)
    client = ControlClient(path)
    status = await client.call("status")
    assert status["unit_mode"] == "Production" and "interlocks" in status
    with pytest.raises(ControlError, match="jog needs unit mode Maintenance"):
        await client.call("jog", angle_deg=-20.0)
    await client.call("set_unit_mode", mode="maintenance")
    assert sim.station.machine.mode is UnitMode.MAINTENANCE


# -- the decision, pure ---------------------------------------------------------------------------


def _refusal(
    mode: UnitMode, state: State, kind: MoveKind, busy: bool = False, missing: Any = ()
) -> str | None:
    refusal = maintenance_refusal(mode, state, kind, busy=busy, missing=lambda: list(missing))
    return None if refusal is None else str(refusal)


def test_maintenance_moves_need_the_mode_an_idle_rig_the_state_and_the_interlocks() -> None:
    M, P = UnitMode.MAINTENANCE, UnitMode.PRODUCTION
    assert _refusal(M, State.IDLE, MoveKind.JOG) is None
    assert (
        _refusal(P, State.IDLE, MoveKind.JOG)
        == "jog needs unit mode Maintenance (the station is in Production)"
    )
    assert _refusal(M, State.IDLE, MoveKind.HOME, busy=True) == "home refused: the rig is busy"
    assert _refusal(M, State.STOPPED, MoveKind.JOG) == (
        "jog moves are not allowed in state Stopped in unit mode Maintenance (allowed in: Idle, Execute)"
    )
    open_guard = [(Permissive.GUARD_CLOSED, "open"), (Permissive.ESTOP_HEALTHY, "chain open")]
    assert _refusal(M, State.IDLE, MoveKind.JOG, missing=open_guard) == (
        "jog refused: guard_closed does not hold (open); estop_healthy does not hold (chain open)"
    )


def test_the_interlocks_are_read_only_when_everything_else_allows_the_move() -> None:
    asked: list[int] = []

    def missing() -> list[tuple[Permissive, str]]:
        asked.append(1)
        return []

    assert maintenance_refusal(UnitMode.PRODUCTION, State.IDLE, MoveKind.JOG, busy=False, missing=missing)
    assert asked == []


def test_unit_modes_by_name_or_number() -> None:
    assert parse_unit_mode("Maintenance") is UnitMode.MAINTENANCE
    assert parse_unit_mode(3) == 3  # numbers are checked by the PackML machine
    with pytest.raises(
        StationError, match=r"^unit mode 'turbo' is not one of production, maintenance, manual$"
    ):
        parse_unit_mode("turbo")


async def test_a_technician_recovers_a_stall_from_the_cli(sim: SimulatedStation) -> None:
    """Issue 17: fault 201 latched; `edge unit-mode`, `edge reset` and `edge home` used to be the
    dead end.  Now the refusals say what to do, and `edge clear`, `edge reset` recover it."""
    from typer.testing import CliRunner

    from edge.cli import app
    from edge.maintenance.control import socket_path_for
    from edge.motion.sim import SimFault, sim_drive

    sock = str(socket_path_for(sim.cfg.control.socket_path, sim.cfg.station.state_dir))

    async def edge(*args: str) -> tuple[int, str, str]:
        res = await asyncio.to_thread(CliRunner().invoke, app, [*args, "--socket", sock])
        # The station, in this process, logs to the same (captured) stderr: keep the CLI's own lines.
        said = [line for line in res.stderr.splitlines(keepends=True) if line.startswith(("error:", "hint:"))]
        return res.exit_code, res.stdout, "".join(said)

    st = sim.station
    assert await edge("unit-mode", "maintenance") == (0, "unit mode maintenance\n", "")
    assert (await edge("reset"))[:2] == (0, "reset: Stopped -> Idle\n")
    sim_drive(st.rig.rail).inject(SimFault.STALL, after=0.2)
    code, _, err = await edge("jog", "--angle", "-40")
    assert code == 2 and err.startswith("error: jog failed: ") and "201" in err
    await _until(sim, State.ABORTED)
    assert st.status()["fault"]["code"] == 201

    code, out, err = await edge("home")
    assert code == 2 and out == ""
    assert err == (
        "error: home moves are not allowed in state Aborted in unit mode Maintenance "
        "(allowed in: Idle, Execute, Resetting)\n"
        "hint: in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`, then `edge home`\n"
    )
    code, _, err = await edge("reset")
    assert code == 2 and err.splitlines() == [
        "error: command Reset is not legal in state Aborted (legal here: Clear)",
        "hint: in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`",
    ]
    code, out, _ = await edge("status")
    assert code == 0 and "Next        in Aborted (unit mode Maintenance): run `edge clear`, then" in out
    assert max(len(line) for line in out.splitlines()) <= 80

    assert await edge("clear") == (0, "clear: Aborted -> Stopped\n", "")
    assert st.status()["fault"] is None
    assert await edge("reset") == (0, "reset: Stopped -> Idle\n", "")  # Resetting homed the rail
    assert (await edge("home"))[:2] == (0, "homed\n")
    assert (await edge("jog", "--angle", "-40"))[:2] == (0, "at -40 deg\n")
