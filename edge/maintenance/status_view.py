"""`edge status` for a person: the controller's status document grouped and rounded, in 80 columns.

Pure: a status document (`edge.controller.maintenance.StationMaintenance.status`, what
`edge status --json` prints) in, lines out.  Fields the document lacks are left out, so an older
controller still prints.
"""

from __future__ import annotations

import re
import textwrap
from typing import Any

WIDTH = 80
LABEL = 12


def duration(seconds: float | None) -> str:
    """``seconds`` rounded for a person: ``0.4 s``, ``12 s``, ``5 min 03 s``, ``2 h 07 min``, ``3 d 4 h``."""
    if seconds is None:
        return "never"
    s = max(0.0, float(seconds))
    if s < 10:
        return f"{s:.1f} s"
    if s < 60:
        return f"{s:.0f} s"
    m, sec = divmod(int(s), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    if h < 48:
        return f"{h} h {m:02d} min"
    d, h = divmod(h, 24)
    return f"{d} d {h} h"


def _row(label: str, text: str) -> list[str]:
    # A command in backticks (`edge unit-mode maintenance`) is never split across lines.
    kept = re.sub(r"`[^`]*`", lambda m: m.group(0).replace(" ", "\x00"), text)
    lines = textwrap.wrap(kept, WIDTH - LABEL, break_on_hyphens=False) or [""]
    lines = [line.replace("\x00", " ") for line in lines]
    return [f"{label:<{LABEL}}{lines[0]}"] + [" " * LABEL + line for line in lines[1:]]


def _station(doc: dict[str, Any]) -> list[str]:
    out = _row("State", f"{doc.get('state', '?')}, unit mode {doc.get('unit_mode', '?')}")
    if "version" in doc:
        up = f", up {duration(doc.get('uptime_s'))}" if "uptime_s" in doc else ""
        out += _row("Version", f"edge {doc['version']}{up}")
    rig = doc.get("rig")
    if isinstance(rig, dict):
        homed = "homed" if rig.get("homed") else "not homed"
        angle = rig.get("angle_deg")
        at = f"at {angle:.1f} deg" if isinstance(angle, int | float) else "angle unknown"
        out += _row("Rig", f"{at}, {homed}, {rig.get('state', '?')}")
    job = doc.get("maintenance")
    phase = doc.get("cycle_phase")
    if isinstance(job, dict) and job.get("job"):
        out += _row("Job", f"{job['job']}: {job.get('step', '')}")
    elif phase is not None:
        out += _row("Cycle", str(phase))
    return out


def _plc(doc: dict[str, Any]) -> list[str]:
    plc = doc.get("plc")
    if not isinstance(plc, dict):
        return []
    fresh = (doc.get("interlocks") or {}).get("plc_heartbeat_fresh")
    age = plc.get("last_write_age_s")
    if age is None:
        return _row("PLC link", "no heartbeat written yet")
    state = "connected" if fresh else "not connected (heartbeat stale)"
    return _row("PLC link", f"{state}, last write {duration(age)} ago")


def _permissives(doc: dict[str, Any]) -> list[str]:
    perms = doc.get("interlocks")
    if not isinstance(perms, dict):
        return []
    missing = doc.get("interlocks_missing") or {}
    if all(perms.values()):
        return _row("Permissives", f"all {len(perms)} hold")
    held = [k for k, v in perms.items() if v]
    out: list[str] = []
    for name, ok in perms.items():
        if not ok:
            out += _row("Permissives" if not out else "", f"{name}: {missing.get(name, 'does not hold')}")
    if held:
        out += _row("", f"hold: {', '.join(held)}")
    return out


def _fault(doc: dict[str, Any]) -> list[str]:
    fault = doc.get("fault")
    out = _row("Fault", "none") if fault is None else []
    if isinstance(fault, dict):
        out = _row("Fault", f"{fault.get('code')} {fault.get('name')}: {fault.get('cause')}")
    if doc.get("next"):
        out += _row("Next", str(doc["next"]))
    return out


def _calibration(doc: dict[str, Any]) -> list[str]:
    cal = doc.get("calibration")
    if not isinstance(cal, dict):
        return []
    in_use = cal.get("in_use") or {}
    parts = [f"{k} {duration(v.get('age_s'))} old" for k, v in in_use.items()]
    text = ", ".join(parts) if parts else "none (nominal config values)"
    if cal.get("restart_needed"):
        text += f"; newer on disk ({', '.join(cal.get('newer_on_disk', []))}): restart the service"
    return _row("Calibration", text)


def _last(doc: dict[str, Any]) -> list[str]:
    out: list[str] = []
    last = doc.get("last_result")
    if isinstance(last, dict):
        ms = last.get("cycle_time_ms")
        took = f", {ms / 1000:.2f} s" if isinstance(ms, int | float) else ""
        why = f" ({last['reason']})" if last.get("reason") not in (None, "none", "ok") else ""
        dims = [last.get(k) for k in ("length_mm", "width_mm", "height_mm")]
        size = ""
        if all(isinstance(d, int | float) for d in dims):
            size = ", " + " x ".join(f"{d:.0f}" for d in dims) + " mm"
        out += _row("Last bag", f"#{last.get('sequence')} {last.get('status')}{why}{size}{took}")
    counters = doc.get("counters")
    if isinstance(counters, dict):
        text = ", ".join(f"{k} {v}" for k, v in counters.items())
        if "unacknowledged" in doc:
            text += f"; unacknowledged {doc['unacknowledged']}"
        out += _row("Counters", text)
    return out


def _loop(doc: dict[str, Any]) -> list[str]:
    loop = doc.get("loop")
    out: list[str] = []
    if isinstance(loop, dict) and "lag_ms" in loop:
        out += _row(
            "Loop lag",
            f"{loop['lag_ms']:.0f} ms now, worst {loop.get('worst_ms', 0):.0f} ms, "
            f"{loop.get('stalls', 0)} stalls over {loop.get('stall_ms', 0):.0f} ms",
        )
    spark = doc.get("sparkplug")
    if isinstance(spark, dict):
        out += _row("Sparkplug", str(spark.get("state")))
    return out


def _processes(doc: dict[str, Any]) -> list[str]:
    procs = doc.get("processes")
    if not isinstance(procs, dict):
        return []
    parts = []
    for name, p in procs.items():
        if not isinstance(p, dict):
            continue
        where = f"in process {p['pid']}" if p.get("pid") is not None else "being restarted"
        restarts = p.get("restarts", 0)
        parts.append(f"{name} {where}" + (f", restarted {restarts}x" if restarts else ""))
    return _row("Processes", "; ".join(parts)) if parts else []


def render_status(doc: dict[str, Any]) -> list[str]:
    """The status document as grouped lines of at most 80 columns."""
    return [
        *_station(doc),
        *_plc(doc),
        *_permissives(doc),
        *_fault(doc),
        *_calibration(doc),
        *_last(doc),
        *_loop(doc),
        *_processes(doc),
    ]


__all__ = ["duration", "render_status"]
