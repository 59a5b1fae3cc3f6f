"""A scripted station node for the host's tests: Sparkplug messages built with the station's own
metric table (`edge.fleet.metrics`) and payload codec, as (topic, bytes) pairs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime

from edge.fieldbus.base import StationStatus
from edge.fleet import metrics as m
from edge.fleet.payload import Metric, Payload, encode
from edge.fleet.topics import MessageType, node_topic
from edge.packml import State
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus

GROUP = "plant"
NODE = "station-1"
DEVICE = "Rig"
JOURNAL = "J-7f3a"
T0_MS = 1_800_000_000_000  # 2027-01-15T08:00:00Z

Message = tuple[str, bytes]


def report(
    sequence: int,
    *,
    journal: str = JOURNAL,
    length_mm: float = 1200.0,
    width_mm: float = 650.0,
    height_mm: float = 300.0,
    rejected: bool = False,
    finished_ms: int | None = None,
    sigma_mm: float | None = 2.5,
) -> m.BagReport:
    """A bag's final result, finished ``sequence`` seconds after T0 unless told."""
    quality = None
    if sigma_mm is not None:
        dq = DimensionQuality(Evidence.SEEN_FACE, sigma_mm)
        quality = Quality(dq, dq, dq)
    if rejected:
        result = BagResult(
            ResultStatus.REJECTED, ReasonCode.SIZE_OUT_OF_LIMITS, quality=quality, cycle_time_ms=900
        )
    else:
        result = BagResult(
            ResultStatus.OK,
            length_mm=length_mm,
            width_mm=width_mm,
            height_mm=height_mm,
            volume_l=round(length_mm * width_mm * height_mm / 1e6, 1),
            cycle_time_ms=1800,
            quality=quality,
        )
    ms = finished_ms if finished_ms is not None else T0_MS + 1000 * sequence
    return m.BagReport(journal, sequence, datetime.fromtimestamp(ms / 1000, UTC), result)


@dataclass
class FakeNode:
    """The messages one station node sends, with its seq counter (0..255, wrapping)."""

    group: str = GROUP
    node: str = NODE
    journal: str = JOURNAL
    bd_seq: int = 0
    seq: int = 0
    status: StationStatus = field(default_factory=lambda: StationStatus(state=State.EXECUTE, ready=True))
    counters: m.Counters = field(default_factory=m.Counters)

    def topic(self, mtype: MessageType, device: str | None = None) -> str:
        return node_topic(self.group, mtype, self.node, device)

    def _next_seq(self) -> int:
        seq, self.seq = self.seq, (self.seq + 1) % 256
        return seq

    def nbirth(self, ts_ms: int = T0_MS) -> Message:
        self.seq = 0
        metrics = m.birth_metrics(
            bd_seq=self.bd_seq,
            journal_id=self.journal,
            status=self.status,
            counters=self.counters,
            timestamp_ms=ts_ms,
        )
        return self.topic(MessageType.NBIRTH), encode(Payload(ts_ms, metrics, seq=self._next_seq()))

    def dbirth(self, ts_ms: int = T0_MS) -> Message:
        metrics = m.device_birth_metrics(self.status, ts_ms)
        return self.topic(MessageType.DBIRTH, DEVICE), encode(Payload(ts_ms, metrics, seq=self._next_seq()))

    def ndata(self, metrics: Sequence[Metric], ts_ms: int = T0_MS, *, seq: int | None = None) -> Message:
        """NDATA with the next seq (or ``seq``, which then becomes the counter's)."""
        if seq is not None:
            self.seq = seq
        return self.topic(MessageType.NDATA), encode(Payload(ts_ms, metrics, seq=self._next_seq()))

    def ddata(self, metrics: Sequence[Metric], ts_ms: int = T0_MS) -> Message:
        return self.topic(MessageType.DDATA, DEVICE), encode(Payload(ts_ms, metrics, seq=self._next_seq()))

    def bag(self, r: m.BagReport, *, historical: bool = False, seq: int | None = None) -> Message:
        self.counters = self.counters.plus(r.result.status)
        return self.ndata(m.bag_metrics(r, historical=historical), m.epoch_ms(r.finished_at), seq=seq)

    def status_change(self, ts_ms: int = T0_MS, **changes: object) -> Message:
        new = replace(self.status, **changes)  # type: ignore[arg-type]
        metrics = m.changed(m.status_values(new), m.status_values(self.status), ts_ms)
        self.status = new
        return self.ndata(metrics, ts_ms)

    def ndeath(self, bd_seq: int | None = None, ts_ms: int = T0_MS) -> Message:
        bd = self.bd_seq if bd_seq is None else bd_seq
        return self.topic(MessageType.NDEATH), encode(Payload(ts_ms, [m.BD_SEQ.metric(bd, birth=True)]))
