from __future__ import annotations

from datetime import datetime

import pytest

from edge.config import config_from_dict
from edge.errors import ConfigError
from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    FieldbusHub,
    FieldbusValueError,
    Result,
    ResultAcknowledged,
    StationStatus,
    next_sequence,
)
from edge.fieldbus.passwords import hash_password, verify_password
from edge.fieldbus.sim import MemoryEndpoint, MemoryFieldbus
from edge.packml import Command
from edge.results import DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus
from tests.fieldbus.helpers import QUALITY, result

pytestmark = pytest.mark.anyio


def test_sequence_wraps_past_zero() -> None:
    assert next_sequence(0) == 1
    assert next_sequence(41) == 42
    assert next_sequence(65535) == 1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sequence": 0}, "result sequence 0 is outside 1..65535"),
        ({"length_mm": -1.0}, "result length_mm = -1.0 is outside 0..6553.5 mm"),
        ({"height_mm": float("nan")}, "result height_mm = nan is outside"),
        ({"reason": ReasonCode.BAG_PARTIAL}, "an OK result carries no reason code, got bag_partial"),
        ({"timestamp": datetime(2026, 1, 1)}, "timestamp must be timezone-aware"),
        ({"cycle_time_ms": -5}, "cycle_time_ms = -5 is outside"),
        ({"measured_volume_l": -1.0}, "measured_volume_l = -1.0 is not a volume"),
    ],
)
def test_result_rejects_unrepresentable_values(kwargs: dict[str, object], message: str) -> None:
    base: dict[str, object] = {
        "sequence": 1, "status": ResultStatus.OK, "reason": ReasonCode.NONE, "length_mm": 600.0,
        "width_mm": 400.0, "height_mm": 150.0, "cycle_time_ms": 4000,
    }  # fmt: skip
    base.update(kwargs)
    with pytest.raises(FieldbusValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Result.of(**base)  # type: ignore[arg-type]


def _tampered(name: str, field: str, value: object) -> Quality:
    """`QUALITY` with one part's field set around `DimensionQuality`'s own check."""
    part = DimensionQuality(Evidence.SEEN_FACE, 1.0)
    object.__setattr__(part, field, value)
    parts = {"length": QUALITY.length, "width": QUALITY.width, "height": QUALITY.height, name: part}
    return Quality(**parts)


@pytest.mark.parametrize(
    ("quality", "message"),
    [
        (
            _tampered("width", "uncertainty_mm", -0.5),
            "result width_uncertainty_mm = -0.5 is not an uncertainty (a finite number of mm >= 0)",
        ),
        (
            _tampered("height", "uncertainty_mm", float("nan")),
            "result height_uncertainty_mm = nan is not an uncertainty (a finite number of mm >= 0)",
        ),
        (
            _tampered("length", "uncertainty_mm", float("inf")),
            "result length_uncertainty_mm = inf is not an uncertainty (a finite number of mm >= 0)",
        ),
        (
            _tampered("length", "uncertainty_mm", "2.0"),
            "result length_uncertainty_mm = '2.0' is not an uncertainty (a finite number of mm >= 0)",
        ),
        (_tampered("width", "evidence", 7), "result width_evidence = 7 is not an Evidence"),
        ({"length": 1.0}, "result quality {'length': 1.0} is not a Quality"),
    ],
)
def test_result_refuses_a_quality_it_cannot_publish(quality: object, message: str) -> None:
    with pytest.raises(FieldbusValueError) as err:
        Result.of(1, ResultStatus.OK, ReasonCode.NONE, 600.0, 400.0, 150.0, 4000, quality=quality)  # type: ignore[arg-type]
    assert str(err.value) == message


def test_a_result_carries_its_quality_also_when_rejected() -> None:
    assert result(1).quality is None
    assert result(1, quality=QUALITY).quality == QUALITY
    low = Quality(QUALITY.length, QUALITY.width, DimensionQuality(Evidence.MODEL, 12.5))
    rejected = Result.of(
        2, ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, 0.0, 0.0, 0.0, 4000, quality=low
    )
    assert rejected.quality is not None and rejected.quality.height.uncertainty_mm == 12.5
    with pytest.raises(ValueError, match=r"uncertainty -1.0 mm is not a non-negative number"):
        DimensionQuality(Evidence.SEEN_FACE, -1.0)  # what `_tampered` steps around


def test_volume_is_litres_measured_when_known_else_the_bounding_box() -> None:
    r = result(1, 600.0, 400.0, 150.0)
    assert r.volume_l == pytest.approx(36.0)
    measured = Result.of(r.sequence, r.status, r.reason, 600.0, 400.0, 150.0, 4000, measured_volume_l=29.5)
    assert measured.volume_l == 29.5


def test_status_rejects_unknown_interlock() -> None:
    with pytest.raises(
        FieldbusValueError, match="unknown interlock\\(s\\) door; known: estop, guard, motor_ready"
    ):
        StationStatus(interlocks={"door": True})
    assert StationStatus(interlocks={"estop": True, "guard": True, "motor_ready": True}).interlocks_healthy
    assert not StationStatus(
        interlocks={"estop": True, "guard": False, "motor_ready": True}
    ).interlocks_healthy


async def test_hub_fans_out_and_merges_events() -> None:
    a, b = MemoryEndpoint("a"), MemoryEndpoint("b")
    async with FieldbusHub([a, b]) as hub:
        await hub.publish_result(result(1))
        await hub.set_status(StationStatus(ready=True))
        a.emit(CommandReceived(Command.START, "a"))
        b.emit(BagArrived("b"))
        stream = hub.events()
        assert await anext(stream) == CommandReceived(Command.START, "a")
        assert await anext(stream) == BagArrived("b")
        assert a.results == b.results == [result(1)]
        assert a.statuses[0].ready and b.statuses[0].ready
    assert a.closed and b.closed


async def test_hub_closes_started_endpoints_when_one_fails_to_start() -> None:
    class Broken(MemoryEndpoint):
        async def start(self, sink: object) -> None:
            raise ConnectionRefusedError("port busy")

    good = MemoryEndpoint("good")
    hub = FieldbusHub([good, Broken("broken")])
    with pytest.raises(ConnectionRefusedError):
        await hub.start()
    assert good.closed


async def test_one_endpoint_refusing_a_result_does_not_starve_the_others() -> None:
    from edge.fieldbus.handshake import HandshakeError

    class Full(MemoryEndpoint):
        async def show_result(self, result: Result) -> None:
            raise HandshakeError(f"result {result.sequence} refused: queue full")

    full, other = Full("full"), MemoryEndpoint("other")
    async with FieldbusHub([full, other]) as hub:
        with pytest.raises(HandshakeError, match="result 5 refused: queue full"):
            await hub.publish_result(result(5))
    assert other.results == [result(5)]


async def test_memory_fieldbus_runs_the_same_handshake() -> None:
    bus = MemoryFieldbus()
    await bus.publish_result(result(1))
    await bus.publish_result(result(2))
    assert bus.handshake.shown == result(1)
    bus.inject(ResultAcknowledged(1, "test"))
    assert bus.handshake.shown == result(2)
    assert await anext(bus.events()) == ResultAcknowledged(1, "test")


def test_password_hash_round_trip_and_tamper() -> None:
    h = hash_password("s3cret", n=2**10)
    assert verify_password("s3cret", h)
    assert not verify_password("s3cret!", h)
    assert not verify_password("s3cret", h.replace("scrypt", "md5"))
    assert not verify_password("s3cret", "scrypt$x$8$1$AAAA$AAAA")
    with pytest.raises(ConfigError, match="password must not be empty"):
        hash_password("")


def test_station_config_carries_fieldbus_sections_with_clear_errors() -> None:
    cfg = config_from_dict({})
    assert cfg.modbus.bind_host == "127.0.0.1"
    assert cfg.opcua.allow_none_policy is False
    assert cfg.opcua.anonymous == "none"
    with pytest.raises(
        ConfigError, match=r"modbus\.bind_host = 'plc\.local' : Value error, bind_host 'plc\.local' is not"
    ):
        config_from_dict({"modbus": {"bind_host": "plc.local"}})
    with pytest.raises(ConfigError, match=r"modbus.max_connections = 0 : .*\(allowed: \[1, 64\]\)"):
        config_from_dict({"modbus": {"max_connections": 0}})
    with pytest.raises(ConfigError, match="allow_clients entry 'everyone' is not an address or CIDR network"):
        config_from_dict({"modbus": {"allow_clients": ["everyone"]}})
    with pytest.raises(ConfigError, match="result block and command block overlap"):
        config_from_dict({"modbus": {"client": {"result_address": 90, "command_address": 100}}})
    # 76 fitted the 21-register block below 100; the 44-register one does not, and the error says why.
    with pytest.raises(
        ConfigError,
        match=r"overlap in the PLC's registers \(results 76\.\.119, 44 registers; commands 100\.\.105\)",
    ):
        config_from_dict({"modbus": {"client": {"result_address": 76, "command_address": 100}}})
    with pytest.raises(
        ConfigError, match=r"modbus\.unit_id = 250 : Value error, unit_id 250 is reserved by Modbus"
    ):
        config_from_dict({"modbus": {"unit_id": 250}})
    with pytest.raises(ConfigError, match=r"modbus\.unit_id = 0 : .*\(allowed: \[1, 255\]\)"):
        config_from_dict({"modbus": {"unit_id": 0}})
    with pytest.raises(ConfigError, match="password_hash is not a scrypt hash"):
        config_from_dict({"opcua": {"users": [{"name": "op", "password_hash": "plain", "role": "operator"}]}})
    with pytest.raises(ConfigError, match=r"opcua\.users\.0\.role"):
        config_from_dict({"opcua": {"users": [{"name": "op", "password_hash": hash_password("x", n=2**10),
                                               "role": "superuser"}]}})  # fmt: skip
