"""The plc-axis driver: its handshake against a scripted PLC in virtual time, then over real Modbus TCP."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import AsyncIterator

import pytest

from edge.clock import MonotonicClock, VirtualClock
from edge.config import config_from_dict
from edge.errors import ConfigError
from edge.faults import FaultCode
from edge.motion.base import AxisFault, MotionStopped
from edge.motion.config import RailSection
from edge.motion.drivers import open_rig
from edge.motion.errors import DriveError
from edge.motion.plc_axis import ACTUAL, COMMAND, STATUS, TARGET, Cmd, PlcAxisDriver, from_int16, to_int16
from edge.motion.rig import RailAxis
from tests.motion.helpers import ScriptedGate
from tests.motion.plc_emulator import PlcAxisProgram, ScriptedRegisters

RAIL = RailSection(settle_s=0.1)


def scripted(clock: VirtualClock, program: PlcAxisProgram) -> tuple[RailAxis, ScriptedRegisters]:
    regs = ScriptedRegisters(program, clock)
    driver = PlcAxisDriver(
        "rail", regs, clock=clock, base_register=100, counts_per_unit=100, span=(-90, 90), owns=True
    )
    return RailAxis("rail", driver, RAIL.tuning(), clock=clock, gate=ScriptedGate()), regs


def test_int16_encoding_round_trips_and_refuses_overflow() -> None:
    assert to_int16(-6000) == 59536 and from_int16(59536) == -6000
    assert from_int16(to_int16(32767)) == 32767 and from_int16(to_int16(-32768)) == -32768
    with pytest.raises(ValueError, match="32768 does not fit a signed 16-bit register"):
        to_int16(32768)


def test_home_and_move_follow_the_request_ack_handshake() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        plc = PlcAxisProgram(ack_after_scans=3)  # a slow PLC scan: ACK only on the third read
        axis, regs = scripted(clock, plc)
        await axis.home()
        assert plc.requests[0] == ("home", 0, 1000)  # 10 deg/s homing speed = 1000 counts/s
        assert axis.homed and axis.position_deg == pytest.approx(0.0)
        regs.writes.clear()
        await axis.move_to(-60.0)
        assert plc.requests[-1] == ("move", -6000, 3000)
        assert axis.position_deg == pytest.approx(-60.0) and axis.ready_for_capture
        assert regs.writes[:2] == [(100 + COMMAND, [int(Cmd.ENABLE)]), (100 + TARGET, [59536, 3000])]
        # request raised once, then dropped after the PLC acknowledged it
        cmds = regs.commands()
        assert cmds[0] == Cmd.ENABLE
        assert cmds[1] == Cmd.ENABLE | Cmd.MOVE_REQUEST
        assert cmds[2] == Cmd.ENABLE
        # the stale IN_POSITION of the homing move was not taken for this move's end
        assert regs.memory[STATUS] & 1 and from_int16(regs.memory[ACTUAL]) == -6000

    asyncio.run(scenario())


def test_a_plc_that_never_acknowledges_is_a_stall_and_the_motor_goes_off() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        plc = PlcAxisProgram()
        axis, regs = scripted(clock, plc)
        await axis.home()
        plc.never_ack = True
        with pytest.raises(AxisFault) as info:
            await axis.move_to(30.0)
        assert info.value.code is FaultCode.AXIS_STALL
        assert regs.commands()[-1] == Cmd.STOP  # ENABLE low
        await axis.read_position()  # one more PLC scan
        assert not regs.memory[STATUS] & 0x10  # the PLC reports the drive disabled

    asyncio.run(scenario())


def test_a_drive_fault_reported_by_the_plc_latches_and_reset_pulses_fault_reset() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        plc = PlcAxisProgram()
        axis, regs = scripted(clock, plc)
        await axis.home()
        task = asyncio.create_task(axis.move_to(60.0))
        await clock.sleep(0.5)
        plc.fault_code = 17
        with pytest.raises(AxisFault) as info:
            await task
        assert info.value.code is FaultCode.AXIS_DRIVE_FAULT
        assert info.value.cause == "PLC reports drive fault code 17 on rail"
        assert Cmd.ENABLE not in regs.commands()[-1]
        await axis.clear_fault()
        assert regs.commands()[-2:] == [Cmd.STOP | Cmd.FAULT_RESET, Cmd.STOP]  # held until the PLC cleared it
        assert plc.fault_code == 0
        await axis.move_to(60.0)

    asyncio.run(scenario())


def test_lost_comms_mid_move_is_an_axis_comms_fault() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        axis, regs = scripted(clock, PlcAxisProgram())
        await axis.home()
        regs.fail_reads_after = regs.reads + 20
        with pytest.raises(AxisFault) as info:
            await axis.move_to(60.0)
        assert info.value.code is FaultCode.AXIS_COMMS
        assert "no response" in info.value.cause
        assert regs.commands()[-1] == Cmd.STOP  # the disable was still written

    asyncio.run(scenario())


def test_stop_writes_the_stop_bit_and_keeps_enable() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        plc = PlcAxisProgram()
        axis, regs = scripted(clock, plc)
        await axis.home()
        task = asyncio.create_task(axis.move_to(60.0))
        await clock.sleep(0.5)
        await axis.stop()
        with pytest.raises(MotionStopped):
            await task
        assert regs.commands()[-1] == Cmd.ENABLE | Cmd.STOP
        await axis.read_position()  # one more PLC scan
        assert not plc.moving and 0 < plc.position < 6000
        await axis.aclose()
        assert regs.commands()[-1] == Cmd.STOP and regs.closed

    asyncio.run(scenario())


def test_register_and_range_config_errors() -> None:
    clock = VirtualClock()
    regs = ScriptedRegisters(PlcAxisProgram(), clock)
    with pytest.raises(ConfigError, match=r"soft limit -90 at 1000 counts per unit does not fit"):
        PlcAxisDriver(
            "rail", regs, clock=clock, base_register=100, counts_per_unit=1000, span=(-90, 90), owns=False
        )
    with pytest.raises(ConfigError, match="base register 65534 leaves no room for its block"):
        PlcAxisDriver(
            "rail", regs, clock=clock, base_register=65534, counts_per_unit=100, span=(-90, 90), owns=False
        )


# -- over real Modbus TCP on loopback ------------------------------------------------------------


@contextlib.asynccontextmanager
async def plc_server(program: PlcAxisProgram) -> AsyncIterator[int]:
    """A pymodbus TCP server on 127.0.0.1 (ephemeral port) with the PLC program scanning every 2 ms."""
    from pymodbus.server import ModbusTcpServer
    from pymodbus.simulator import DataType, SimData, SimDevice

    device = SimDevice(id=1, simdata=[SimData(100, count=30, values=0, datatype=DataType.REGISTERS)])
    server = ModbusTcpServer(device, address=("127.0.0.1", 0))
    await server.serve_forever(background=True)
    port = server.transport.sockets[0].getsockname()[1]

    async def scan() -> None:
        loop = asyncio.get_running_loop()
        last = loop.time()
        while True:
            await asyncio.sleep(0.002)
            now = loop.time()
            block = await server.async_getValues(1, 3, 100, 6)
            await server.async_setValues(1, 16, 100 + STATUS, program.scan(list(block), now - last))
            last = now

    task = asyncio.create_task(scan())
    try:
        yield port
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await server.shutdown()


def test_plc_axis_over_modbus_tcp_loopback() -> None:
    async def scenario() -> None:
        program = PlcAxisProgram(home_time_s=0.05)
        async with plc_server(program) as port:
            cfg = config_from_dict(
                {
                    "motion": {
                        "driver": "plc-axis",
                        "plc_axis": {"port": port, "timeout_s": 1.0},
                        "rail": {
                            "speed_deg_s": 90.0,
                            "homing_speed_deg_s": 50.0,
                            "settle_s": 0.02,
                            "poll_s": 0.005,
                        },
                    }
                }
            )
            rig = await open_rig(cfg.motion, clock=MonotonicClock(), gate=ScriptedGate())
            try:
                await rig.rail.home()
                await rig.rail.move_to(3.5)
                assert rig.rail.position_deg == pytest.approx(3.5)
                await rig.rail.move_to(-2.25)
                assert rig.rail.position_deg == pytest.approx(-2.25)
                assert program.requests[-1] == ("move", -225, 9000)
            finally:
                await rig.aclose()
            await asyncio.sleep(0.02)  # a few PLC scans
            assert program._last_cmd == Cmd.STOP  # ENABLE dropped on close, over the wire

    asyncio.run(asyncio.wait_for(scenario(), timeout=20))


def test_unreachable_plc_is_a_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound but not listening: connection refused

        async def scenario() -> None:
            cfg = config_from_dict(
                {"motion": {"driver": "plc-axis", "plc_axis": {"port": port, "timeout_s": 0.5}}}
            )
            with pytest.raises(DriveError) as info:
                await open_rig(cfg.motion, clock=MonotonicClock(), gate=ScriptedGate())
            assert str(info.value) == f"plc-axis: cannot connect to the PLC at 127.0.0.1:{port}"

        asyncio.run(scenario())


def test_a_modbus_exception_answer_becomes_a_drive_error() -> None:
    async def scenario() -> None:
        from edge.motion.plc_axis import open_modbus_registers

        async with plc_server(PlcAxisProgram()) as port:
            cfg = config_from_dict({"motion": {"plc_axis": {"port": port}}}).motion.plc_axis
            regs = await open_modbus_registers(cfg)
            try:
                with pytest.raises(DriveError, match=r"reading registers 5000\+3 answered ExceptionResponse"):
                    await regs.read_holding(5000, 3)
                assert len(await regs.read_holding(100 + COMMAND, 6)) == 6
            finally:
                await regs.aclose()

    asyncio.run(scenario())
