"""`edge status`'s station facts: PLC link age, version, uptime, calibration in use and newer."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

from edge import __version__
from edge.calibration.store import save_calibration
from edge.controller.about import StationAbout
from edge.safety.signals import SignalTable

T0 = datetime(2026, 12, 21, 12, 0, tzinfo=UTC)


def test_plc_link_version_uptime_and_a_calibration_waiting_for_a_restart(tmp_path: Path) -> None:
    save_calibration(tmp_path, "scale", {"factor": 1.0}, now=T0 - timedelta(days=2))
    signals = SignalTable()
    station_s = [100.0]
    mono = [50.0]
    wall = [T0]
    about = StationAbout(
        signals=signals,
        heartbeat_signal="plc.heartbeat",
        now_s=lambda: station_s[0],
        state_dir=tmp_path,
        wall=lambda: wall[0],
        monotonic=lambda: mono[0],
    )
    doc = about()
    assert doc["version"] == __version__ and doc["uptime_s"] == 0.0
    assert doc["plc"] == {
        "heartbeat_signal": "plc.heartbeat",
        "last_write_age_s": None,
        "last_change_age_s": None,
    }
    assert doc["calibration"]["in_use"]["scale"]["age_s"] == 2 * 86400
    assert doc["calibration"]["restart_needed"] is False

    signals.set("plc.heartbeat", 7, 99.0)
    signals.set("plc.heartbeat", 7, 99.5)  # written again, unchanged
    mono[0] += 3600.0
    save_calibration(tmp_path, "scale", {"factor": 1.01}, now=T0)  # a technician recalibrates
    doc = about()
    assert doc["uptime_s"] == 3600.0
    assert doc["plc"]["last_write_age_s"] == 0.5 and doc["plc"]["last_change_age_s"] == 1.0
    assert doc["calibration"]["newer_on_disk"] == ["scale"] and doc["calibration"]["restart_needed"]
    # the one in use is still the older file: calibration is folded in at start only
    assert doc["calibration"]["in_use"]["scale"]["age_s"] == 2 * 86400


class _InProcess:
    name = "modbus"


class _OwnProcess:
    name = "opcua"

    def process_status(self) -> dict[str, object]:
        return {"pid": 4242, "restarts": 1, "sessions": 2}


def test_endpoints_in_processes_of_their_own_are_listed_with_their_restarts(tmp_path: Path) -> None:
    about = StationAbout(
        signals=SignalTable(), heartbeat_signal=None, now_s=lambda: 0.0, state_dir=tmp_path,
        endpoints=lambda: (_InProcess(), _OwnProcess()),
    )  # fmt: skip
    assert about()["processes"] == {"opcua": {"pid": 4242, "restarts": 1, "sessions": 2}}
    bare = StationAbout(signals=SignalTable(), heartbeat_signal=None, now_s=lambda: 0.0, state_dir=tmp_path)
    assert bare()["processes"] == {}
