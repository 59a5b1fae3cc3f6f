"""The thin async shell around the interlock: reads the permissives, stops the rig, logs the edges.

`SafetySupervisor` is the rig's `MotionGate` (every `Axis` asks it before and during each motion)
and also runs its own watch loop, so a permissive that drops while an axis is busy talking to its
drive still stops every axis within one poll.  What the station controller calls::

    supervisor = SafetySupervisor(sources, clock=clock)   # or build_supervisor(cfg.safety, ...)
    rig = await open_rig(cfg.motion, clock=clock, gate=supervisor)
    supervisor.attach(rig)
    task = asyncio.create_task(supervisor.run())
    supervisor.status()          # permitted?, what does not hold, the latched fault: for PackTags/OPC UA
    await supervisor.reset()     # the explicit reset (PLC command, OPC UA method, CLI); never moves

A latched fault is the controller's cue to issue PackML Abort.  Nothing here can bypass a rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from edge.clock import Clock
from edge.faults import FaultCode
from edge.log import get_logger
from edge.packml import MoveKind
from edge.safety.interlock import (
    INPUT_PERMISSIVES,
    Interlock,
    LatchedFault,
    Permissive,
    Reading,
)
from edge.safety.permissives import PermissiveSource, RigHomedPermissive
from edge.typing import GuardedRig

log = get_logger("safety")

#: Permissives that drop in normal operation, their edges logged at info: the conveyor runs between
#: bags by design.  Any other drop is news (a warning); a drop during motion latches a fault (an error).
ROUTINE_DROPS: frozenset[Permissive] = frozenset({Permissive.CONVEYOR_STOPPED})


@dataclass(frozen=True)
class SafetyStatus:
    """What SCADA and the PLC are told."""

    permitted: bool  # a capture move could start now
    missing: tuple[tuple[Permissive, str], ...]
    latched: LatchedFault | None

    @property
    def fault_code(self) -> FaultCode:
        return self.latched.code if self.latched else FaultCode.NONE


class SafetySupervisor:
    """Watches the permissives and stops the rig; implements `edge.typing.MotionGate`."""

    def __init__(
        self,
        sources: Mapping[Permissive, PermissiveSource],
        *,
        clock: Clock,
        poll_s: float = 0.02,
        interlock: Interlock | None = None,
    ) -> None:
        unknown = set(sources) - set(INPUT_PERMISSIVES)
        if unknown:
            raise ValueError(f"no source can be given for {', '.join(sorted(p.value for p in unknown))}")
        self._sources = dict(sources)
        self._clock = clock
        self._poll_s = poll_s
        self.interlock = interlock or Interlock()
        self._rig: GuardedRig | None = None
        self._kinds: dict[str, MoveKind] = {}
        self._last: dict[Permissive, bool] = {}

    def attach(self, rig: GuardedRig) -> None:
        """Watch (and stop) this rig; its axes also give the rig-homed permissive."""
        self._rig = rig
        self._sources.setdefault(Permissive.RIG_HOMED, RigHomedPermissive(lambda: rig.homed))

    # -- readings -------------------------------------------------------------------------------

    def snapshot(self) -> dict[Permissive, Reading]:
        """Read every configured source now; a missing source reads as "does not hold"."""
        now = self._clock.now()
        snap: dict[Permissive, Reading] = {}
        for p in INPUT_PERMISSIVES:
            src = self._sources.get(p)
            if src is None:
                snap[p] = Reading(False, "no source configured")
                continue
            try:
                snap[p] = src.read(now)
            except Exception as exc:  # a source with a bug reads as "does not hold", never as "holds"
                snap[p] = Reading(False, f"source failed: {type(exc).__name__}: {exc}")
        self._log_edges(snap)
        return snap

    def status(self) -> SafetyStatus:
        missing = tuple(self.interlock.missing(self.snapshot(), MoveKind.CAPTURE))
        return SafetyStatus(not missing, missing, self.interlock.latched)

    # -- MotionGate -----------------------------------------------------------------------------

    def require_start(self, axis: str, kind: MoveKind) -> None:
        snap = self.snapshot()
        try:
            self.interlock.check_start(snap, kind)
        except Exception as exc:
            log.warning("motion_refused", axis=axis, kind=kind.value, reason=str(exc))
            raise
        self._kinds[axis] = kind

    def require_continue(self, axis: str, kind: MoveKind) -> None:
        before = self.interlock.latched
        try:
            self.interlock.check_motion(self.snapshot(), kind, self._clock.now())
        finally:
            if before is None and self.interlock.latched is not None:
                log.error("fault_latched", axis=axis, **_fault_fields(self.interlock.latched))

    # -- the watch loop -------------------------------------------------------------------------

    async def run(self) -> None:
        """Poll until cancelled: trip the rig when a permissive drops in motion; latch axis faults."""
        log.info("supervisor_started", poll_s=self._poll_s)
        try:
            while True:
                try:
                    await self.poll_once()
                except Exception as exc:  # a broken supervisor must fail to motor off, then keep watching
                    log.exception("supervisor_error")
                    await self._fail_safe(f"the supervisor failed: {type(exc).__name__}: {exc}")
                await self._clock.sleep(self._poll_s)
        finally:
            log.info("supervisor_stopped")

    async def poll_once(self) -> None:
        """One watch step (the loop body; tests may call it directly)."""
        rig = self._rig
        snap = self.snapshot()
        now = self._clock.now()
        before = self.interlock.latched
        self._latch_axis_faults()
        if rig is not None:
            for a in rig.axes:
                if a.moving:
                    self.interlock.observe_motion(snap, self._kinds.get(a.name, MoveKind.CAPTURE), now)
        self.interlock.observe_at_rest(snap, now)
        latched = self.interlock.latched
        if latched is not None and before is None:
            log.error("fault_latched", **_fault_fields(latched))
        if latched is not None and rig is not None:
            for a in rig.axes:
                if a.moving:
                    await a.trip(latched.code, latched.cause)

    async def reset(self) -> LatchedFault | None:
        """The explicit reset: clear the latch (if its cause is gone) and the axes' faults.  Never moves."""
        self._latch_axis_faults()
        cleared = self.interlock.reset(self.snapshot())
        if self._rig is not None:
            for a in self._rig.axes:
                if a.fault is not None:  # a faulted axis is at rest by construction
                    await a.clear_fault()
        if cleared is not None:
            log.info("fault_reset", **_fault_fields(cleared))
        return cleared

    async def _fail_safe(self, cause: str) -> None:
        latched = self.interlock.latch(FaultCode.SUPERVISOR_FAILED, cause, self._clock.now())
        if self._rig is not None:
            for a in self._rig.axes:
                if a.moving:
                    await a.trip(latched.code, latched.cause)

    def _latch_axis_faults(self) -> None:
        if self._rig is not None:
            for a in self._rig.axes:
                if a.fault is not None:
                    self.interlock.latch(a.fault.code, f"{a.name}: {a.fault.cause}", self._clock.now())

    def close(self) -> None:
        """Release the input devices."""
        for src in self._sources.values():
            src.close()

    def _log_edges(self, snap: Mapping[Permissive, Reading]) -> None:
        for p, r in snap.items():
            prev = self._last.get(p)
            if prev is not None and prev != r.holds:
                if r.holds:
                    log.info("permissive_restored", permissive=p.value, detail=r.detail)
                elif p in ROUTINE_DROPS:
                    log.info("permissive_dropped", permissive=p.value, detail=r.detail)
                else:
                    log.warning("permissive_dropped", permissive=p.value, detail=r.detail)
            self._last[p] = r.holds


def _fault_fields(f: LatchedFault) -> dict[str, object]:
    return {"code": int(f.code), "fault": f.code.name, "cause": f.cause}
