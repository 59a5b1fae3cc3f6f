"""`edge status` for a person: grouped, rounded, in 80 columns; the JSON stays whole."""

from __future__ import annotations

from typing import Any

from edge.maintenance.status_view import duration, render_status

DOC: dict[str, Any] = {
    "state": "Aborted",
    "state_number": 9,
    "unit_mode": "Maintenance",
    "cycle_phase": "ready",
    "interlocks": {
        "estop_healthy": True,
        "guard_closed": True,
        "conveyor_stopped": True,
        "rig_homed": True,
        "plc_heartbeat_fresh": True,
        "no_latched_fault": False,
    },
    "interlocks_missing": {"no_latched_fault": "fault 201 (AXIS_STALL): rail stuck"},
    "fault": {
        "code": 201,
        "name": "AXIS_STALL",
        "cause": "rail: move to -60 deg: position stuck at -4.998140142 deg for 0.50 s (less than 0.05 deg)",
    },
    "rig": {"angle_deg": -4.998140142005366, "homed": True, "state": "fault"},
    "last_result": {"sequence": 1, "status": "failed", "reason": "motion_fault", "cycle_time_ms": 921},
    "counters": {"arrived": 1, "ok": 0, "failed": 1},
    "unacknowledged": 0,
    "sparkplug": {"state": "disabled"},
    "loop": {"lag_ms": 11.24, "worst_ms": 31.7, "stalls": 2, "stall_ms": 20.0},
    "maintenance": {},
    "next": "in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`",
    "version": "0.1.0",
    "uptime_s": 7523.4,
    "plc": {"heartbeat_signal": "plc.heartbeat", "last_write_age_s": 0.0712, "last_change_age_s": 0.07},
    "calibration": {
        "in_use": {"rig": {"file": "rig-x.json", "created": "", "age_s": 3 * 86400 + 5 * 3600.0}},
        "newer_on_disk": ["scale"],
        "restart_needed": True,
    },
}


def test_durations_are_rounded_for_a_person() -> None:
    assert [duration(s) for s in (0.0712, 12.4, 303.0, 7523.4, 277200.0, None)] == [
        "0.1 s",
        "12 s",
        "5 min 03 s",
        "2 h 05 min",
        "3 d 5 h",
        "never",
    ]


def test_status_is_grouped_rounded_and_80_columns_wide() -> None:
    lines = render_status(DOC)
    assert max(len(line) for line in lines) <= 80
    assert lines == [
        "State       Aborted, unit mode Maintenance",
        "Version     edge 0.1.0, up 2 h 05 min",
        "Rig         at -5.0 deg, homed, fault",
        "Cycle       ready",
        "PLC link    connected, last write 0.1 s ago",
        "Permissives no_latched_fault: fault 201 (AXIS_STALL): rail stuck",
        "            hold: estop_healthy, guard_closed, conveyor_stopped, rig_homed,",
        "            plc_heartbeat_fresh",
        "Fault       201 AXIS_STALL: rail: move to -60 deg: position stuck at",
        "            -4.998140142 deg for 0.50 s (less than 0.05 deg)",
        "Next        in Aborted (unit mode Maintenance): run `edge clear`, then",
        "            `edge reset`",
        "Calibration rig 3 d 5 h old; newer on disk (scale): restart the service",
        "Last bag    #1 failed (motion_fault), 0.92 s",
        "Counters    arrived 1, ok 0, failed 1; unacknowledged 0",
        "Loop lag    11 ms now, worst 32 ms, 2 stalls over 20 ms",
        "Sparkplug   disabled",
    ]


def test_a_stale_plc_and_a_job_under_way_read_as_such() -> None:
    doc = {
        **DOC,
        "interlocks": {**DOC["interlocks"], "plc_heartbeat_fresh": False, "no_latched_fault": True},
        "interlocks_missing": {"plc_heartbeat_fresh": "plc.heartbeat unchanged for 12.0 s"},
        "fault": None,
        "maintenance": {"job": "capture", "step": "view 2/3: grabbing at 0 deg"},
        "plc": {"last_write_age_s": 12.04},
        "calibration": {"in_use": {}, "newer_on_disk": [], "restart_needed": False},
    }
    lines = render_status(doc)
    assert "Job         capture: view 2/3: grabbing at 0 deg" in lines
    assert "PLC link    not connected (heartbeat stale), last write 12 s ago" in lines
    assert "Permissives plc_heartbeat_fresh: plc.heartbeat unchanged for 12.0 s" in lines
    assert "Calibration none (nominal config values)" in lines and "Fault       none" in lines


def test_endpoints_in_processes_of_their_own_say_where_they_run_and_their_restarts() -> None:
    doc = {**DOC, "processes": {"opcua": {"pid": 4242, "restarts": 0}}}
    assert render_status(doc)[-1] == "Processes   opcua in process 4242"
    doc = {**DOC, "processes": {"opcua": {"pid": None, "restarts": 3}}}
    assert render_status(doc)[-1] == "Processes   opcua being restarted, restarted 3x"
    assert not [line for line in render_status({**DOC, "processes": {}}) if line.startswith("Processes")]
