"""The seam between the station controller and the plant networks.

The controller sees one `Fieldbus`: it publishes results, sets state and status, and reads one async
stream of `FieldbusEvent`s (commands, acknowledgements, arrivals, heartbeats).  Behind it a
`FieldbusHub` fans out to the endpoints (Modbus server or client, OPC UA, GPIO inputs), each of which
implements `FieldbusEndpoint` and pushes what it hears into the hub's `EventSink`.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import IntEnum
from typing import Protocol, runtime_checkable

from edge.errors import EdgeError
from edge.errors import FieldbusError as FieldbusError  # defined there: edge.gpio raises it too
from edge.log import get_logger
from edge.packml import Command, CommandRefusal, State, UnitMode
from edge.results import BagResult, Evidence, Quality, ReasonCode, ResultStatus

log = get_logger("fieldbus")

SEQUENCE_MAX = 65535  # sequences live in one uint16 register; 0 means "no result yet"
DIMENSION_MAX_MM = 6553.5  # the largest value the uint16 0.1 mm registers can carry


class FieldbusValueError(EdgeError, ValueError):
    """A value handed to the fieldbus cannot be represented on the wire."""


TRACKING_ID_MAX = 0xFFFFFFFF  # the PLC's tracking ID is a uint32 register pair


def check_tracking_id(value: int, what: str) -> int:
    """``value`` if it is a tracking ID (0..4294967295, 0 = none), else a `FieldbusValueError`."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= TRACKING_ID_MAX:
        raise FieldbusValueError(f"{what}: tracking_id {value!r} is outside 0..{TRACKING_ID_MAX}")
    return value


def next_sequence(previous: int) -> int:
    """The sequence number after ``previous``: 1..65535, wrapping past 0 (which means no result)."""
    return 1 if previous >= SEQUENCE_MAX else previous + 1


@dataclass(frozen=True)
class Result:
    """One bag's result as the plant sees it: the journal's `BagResult` under its wire sequence.

    The properties are what the registers and nodes carry: a dimension the result has not (a
    rejection, a failure) reads 0.0."""

    sequence: int
    result: BagResult
    timestamp: datetime = field(default_factory=lambda: datetime.now(UTC))
    tracking_id: int = 0  # the PLC's own ID for the bag, written with its trigger (0: none)
    clock_synced: bool | None = None  # was the wall clock NTP-synchronised at `timestamp` (None: unknown)

    @classmethod
    def of(
        cls,
        sequence: int,
        status: ResultStatus,
        reason: ReasonCode,
        length_mm: float,
        width_mm: float,
        height_mm: float,
        cycle_time_ms: int,
        *,
        timestamp: datetime | None = None,
        measured_volume_l: float | None = None,
        quality: Quality | None = None,
        tracking_id: int = 0,
        clock_synced: bool | None = None,
    ) -> Result:
        """A result from the values the wire carries (a peer's or a tool's view); one that is not a
        valid result is a `FieldbusValueError`, like one the wire cannot carry."""
        try:
            bag = BagResult(
                status,
                reason,
                "",
                length_mm,
                width_mm,
                height_mm,
                measured_volume_l,
                cycle_time_ms,
                None,
                quality,
            )
        except ValueError as exc:
            raise FieldbusValueError(f"result {sequence}: {exc}") from None
        return cls(sequence, bag, timestamp or datetime.now(UTC), tracking_id, clock_synced)

    def __post_init__(self) -> None:
        if not 1 <= self.sequence <= SEQUENCE_MAX:
            raise FieldbusValueError(f"result sequence {self.sequence} is outside 1..{SEQUENCE_MAX}")
        for name in ("length_mm", "width_mm", "height_mm"):
            v = getattr(self, name)
            if not math.isfinite(v) or not 0.0 <= v <= DIMENSION_MAX_MM:
                raise FieldbusValueError(f"result {name} = {v!r} is outside 0..{DIMENSION_MAX_MM} mm")
        if not 0 <= self.cycle_time_ms <= 0xFFFFFFFF:
            raise FieldbusValueError(
                f"result cycle_time_ms = {self.cycle_time_ms} is outside 0..4294967295 ms"
            )
        if self.measured_volume_l is not None and not (
            math.isfinite(self.measured_volume_l) and self.measured_volume_l >= 0.0
        ):
            raise FieldbusValueError(f"result measured_volume_l = {self.measured_volume_l!r} is not a volume")
        if self.timestamp.tzinfo is None:
            raise FieldbusValueError("result timestamp must be timezone-aware (UTC)")
        check_tracking_id(self.tracking_id, f"result {self.sequence}")
        if self.quality is not None:
            self._check_quality(self.quality)

    @property
    def status(self) -> ResultStatus:
        return self.result.status

    @property
    def reason(self) -> ReasonCode:
        return self.result.reason

    @property
    def length_mm(self) -> float:
        return self.result.length_mm or 0.0

    @property
    def width_mm(self) -> float:
        return self.result.width_mm or 0.0

    @property
    def height_mm(self) -> float:
        return self.result.height_mm or 0.0

    @property
    def cycle_time_ms(self) -> int:
        return self.result.cycle_time_ms or 0

    @property
    def measured_volume_l(self) -> float | None:
        """The volume under the bag's height map, when the pipeline measured it."""
        return self.result.volume_l

    @property
    def quality(self) -> Quality | None:
        """Evidence and 1-sigma uncertainty of L, W, H: on ok results, and on rejections that
        measured the bag (a low_confidence one says which dimension was too uncertain)."""
        return self.result.quality

    @staticmethod
    def _check_quality(quality: Quality) -> None:
        """`DimensionQuality` checks itself when built; checked again here, where a value leaves for
        the wire, so a part mutated or built around its constructor is refused naming the field."""
        if not isinstance(quality, Quality):
            raise FieldbusValueError(f"result quality {quality!r} is not a Quality")
        for name, q in quality:
            v = q.uncertainty_mm
            if not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0.0):
                raise FieldbusValueError(
                    f"result {name}_uncertainty_mm = {v!r} is not an uncertainty (a finite number of mm >= 0)"
                )
            if not isinstance(q.evidence, Evidence):
                raise FieldbusValueError(f"result {name}_evidence = {q.evidence!r} is not an Evidence")

    @property
    def volume_l(self) -> float:
        """The measured volume in litres (dm³); the bounding box L × W × H when none was measured."""
        if self.measured_volume_l is not None:
            return self.measured_volume_l
        return self.length_mm * self.width_mm * self.height_mm / 1e6


INTERLOCK_NAMES = ("estop", "guard", "motor_ready")


class ArrivalRefusal(IntEnum):
    """Why the station refused a bag arrival (``last_arrival_refusal``; `edge.controller.arrival_gate`)."""

    NONE = 0
    BAG_HELD = 1
    DEBOUNCE = 2

    @property
    def text(self) -> str:
        return {
            ArrivalRefusal.NONE: "none refused yet",
            ArrivalRefusal.BAG_HELD: "a bag is held: its cycle runs or its result waits for the ack",
            ArrivalRefusal.DEBOUNCE: "within [cycle] arrival_debounce_s of the last accepted arrival",
        }[self]


@dataclass(frozen=True)
class ArrivalCounts:
    """The arrival gate's counts as the buses show them (each wraps at 65535 on Modbus)."""

    taken: int = 0  # arrivals taken, each journalled before it counts
    refused: int = 0
    last_refusal: ArrivalRefusal = ArrivalRefusal.NONE
    chatter: int = 0  # photo-eye arrivals refused


@dataclass(frozen=True)
class CommandOutcome:
    """What became of one PackML command (from any source): ``serial`` counts commands judged, so
    two refusals of the same command are told apart."""

    serial: int
    command: int
    refusal: CommandRefusal = CommandRefusal.NONE
    source: str = ""

    @property
    def accepted(self) -> bool:
        return self.refusal is CommandRefusal.NONE


@dataclass(frozen=True)
class StationStatus:
    """What the station says about itself on every bus."""

    state: State = State.STOPPED
    unit_mode: UnitMode = UnitMode.PRODUCTION
    ready: bool = False
    busy: bool = False
    fault_code: int = 0
    fault_text: str = ""
    interlocks: Mapping[str, bool] = field(default_factory=lambda: dict.fromkeys(INTERLOCK_NAMES, False))
    #: Each of the six permissives by name (`edge.safety.interlock.Permissive` values), as in
    #: ``edge status``; on OPC UA, not Modbus.  Empty: not known (every one shows False).
    permissives: Mapping[str, bool] = field(default_factory=dict)
    rig_homed: bool = False
    rig_angle_deg: float = 0.0
    sparkplug_state: str = "disabled"  # the fleet link (edge.fleet.node.Phase): on OPC UA, not Modbus
    sparkplug_backlog: int = 0  # results the MQTT broker has not had yet
    last_command: CommandOutcome | None = None  # the controller's verdict on the newest command
    arrivals: ArrivalCounts = field(default_factory=ArrivalCounts)

    def __post_init__(self) -> None:
        if not 0 <= self.fault_code <= 0xFFFF:
            raise FieldbusValueError(f"fault_code {self.fault_code} is outside 0..65535")
        unknown = set(self.interlocks) - set(INTERLOCK_NAMES)
        if unknown:
            raise FieldbusValueError(
                f"unknown interlock(s) {', '.join(sorted(unknown))}; known: {', '.join(INTERLOCK_NAMES)}"
            )
        if not math.isfinite(self.rig_angle_deg):
            raise FieldbusValueError(f"rig_angle_deg = {self.rig_angle_deg!r} is not a finite angle")

    @property
    def fault(self) -> bool:
        return self.fault_code != 0

    @property
    def interlocks_healthy(self) -> bool:
        """Every interlock made (a permissive for motion, never a safety function)."""
        return all(self.interlocks.get(name, False) for name in INTERLOCK_NAMES)


# --- events in --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CommandReceived:
    """A PackML command from the PLC or SCADA."""

    command: Command
    source: str


@dataclass(frozen=True)
class ResultAcknowledged:
    """The peer consumed the result with this sequence number."""

    sequence: int
    source: str


@dataclass(frozen=True)
class BagArrived:
    """A bag is in the station (PLC trigger, photo-eye or SCADA Trigger method), with the PLC's
    tracking ID for it when the PLC wrote one (0: none)."""

    source: str
    tracking_id: int = 0


@dataclass(frozen=True)
class PeerHeartbeat:
    """The peer's heartbeat counter changed."""

    value: int
    source: str


@dataclass(frozen=True)
class InputChanged:
    """A digital input (e-stop aux, guard, home switch) changed level."""

    name: str
    active: bool
    source: str


@dataclass(frozen=True)
class PeerSignal:
    """A value the PLC writes on every scan (e.g. ``conveyor_running``); each write refreshes it,
    so the station can tell a current value from one the PLC stopped sending."""

    name: str
    value: int
    source: str


FieldbusEvent = CommandReceived | ResultAcknowledged | BagArrived | PeerHeartbeat | InputChanged | PeerSignal
EventSink = Callable[[FieldbusEvent], None]


@runtime_checkable
class Fieldbus(Protocol):
    """What the controller uses."""

    async def publish_result(self, result: Result) -> None: ...

    async def set_status(self, status: StationStatus) -> None: ...

    def events(self) -> AsyncIterator[FieldbusEvent]: ...


class FieldbusEndpoint(Protocol):
    """One plant connection (Modbus server, Modbus client, OPC UA, GPIO) behind the hub."""

    name: str

    async def start(self, sink: EventSink) -> None: ...

    async def show_result(self, result: Result) -> None: ...

    async def show_status(self, status: StationStatus) -> None: ...

    async def aclose(self) -> None: ...


async def _done() -> None:
    return None


@runtime_checkable
class DurableAcks(Protocol):
    """A fieldbus (or endpoint) that can keep "result valid" set after the PLC's ack until the
    controller has journalled it (issue 18: an ack written just before a crash was lost)."""

    def hold_acks(self) -> None:
        """From now on, an ack leaves the result shown until `ack_durable` names its sequence."""

    async def ack_durable(self, sequence: int) -> None:
        """The ack of wire ``sequence`` is journalled: clear result valid, or show the next."""


class FieldbusHub:
    """The `Fieldbus` the controller holds: fans results and status out, merges events in."""

    def __init__(self, endpoints: list[FieldbusEndpoint], max_events: int = 1024) -> None:
        self._endpoints = list(endpoints)
        self._events: asyncio.Queue[FieldbusEvent] = asyncio.Queue(maxsize=max_events)
        self._started: list[FieldbusEndpoint] = []

    def __repr__(self) -> str:
        names = ", ".join(e.name for e in self._endpoints)
        return f"<FieldbusHub [{names}] started={len(self._started)}>"

    @property
    def endpoints(self) -> tuple[FieldbusEndpoint, ...]:
        return tuple(self._endpoints)

    def _sink(self, event: FieldbusEvent) -> None:
        try:
            self._events.put_nowait(event)
        except asyncio.QueueFull:
            # A controller that stopped reading is a bug upstream; keep the newest picture of the plant.
            dropped = self._events.get_nowait()
            log.warning("fieldbus_event_dropped", dropped=repr(dropped))
            self._events.put_nowait(event)

    async def start(self) -> None:
        """Start every endpoint; if one fails, the ones already started are closed again."""
        for ep in self._endpoints:
            try:
                await ep.start(self._sink)
            except BaseException:
                await self.aclose()
                raise
            self._started.append(ep)

    async def aclose(self) -> None:
        while self._started:
            ep = self._started.pop()
            try:
                await ep.aclose()
            except Exception as exc:  # closing the rest matters more than this one's failure
                log.error("fieldbus_endpoint_close_failed", endpoint=ep.name, error=str(exc))

    async def __aenter__(self) -> FieldbusHub:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.shield(self.aclose())

    async def publish_result(self, result: Result) -> None:
        """Show the result on every endpoint; one refusing it (e.g. a full handshake queue) does not
        keep it from the others, and the first refusal is raised afterwards."""
        await self._each("show_result", lambda ep: ep.show_result(result))

    async def set_status(self, status: StationStatus) -> None:
        await self._each("show_status", lambda ep: ep.show_status(status))

    def hold_acks(self) -> None:
        """Every endpoint that can (Modbus server and client) holds result valid until `ack_durable`."""
        for ep in self._endpoints:
            if isinstance(ep, DurableAcks):
                ep.hold_acks()

    async def ack_durable(self, sequence: int) -> None:
        await self._each(
            "ack_durable", lambda ep: ep.ack_durable(sequence) if isinstance(ep, DurableAcks) else _done()
        )

    async def _each(self, call: str, send: Callable[[FieldbusEndpoint], Awaitable[None]]) -> None:
        """``send`` to every started endpoint (``call`` names it in the log); raise the first refusal."""
        first: Exception | None = None
        for ep in self._started:
            try:
                await send(ep)
            except Exception as exc:
                log.error("fieldbus_endpoint_refused", endpoint=ep.name, call=call, error=str(exc))
                first = first or exc
        if first is not None:
            raise first

    async def events(self) -> AsyncIterator[FieldbusEvent]:
        while True:
            yield await self._events.get()
