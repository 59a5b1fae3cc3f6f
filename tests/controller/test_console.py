"""What `edge run --sim` prints for a person: normal operation logs no warning, every line is one
format with its journald priority, and Ctrl-C ends it without a traceback (a real subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    env["PYTHONPATH"] = str(ROOT)
    return {**env, **extra}


def test_a_normal_sim_run_logs_no_warning_and_every_line_carries_its_journal_priority(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    seed_shelf(tmp_path / "state")
    # A stall of the loop (`loop_stalled`, over 20 ms) is a real warning, but on a test machine that
    # others share it is the machine's load, not the station's operation: only a 1 s one counts here.
    config = tmp_path / "edge.toml"
    config.write_text("[cycle]\nloop_stall_ms = 1000\n")
    err_path = tmp_path / "stderr"
    with err_path.open("wb") as err:
        st = os.fstat(err.fileno())
        # As systemd runs it: stderr is the journal's stream, and JOURNAL_STREAM names it.
        done = subprocess.run(
            [sys.executable, "-m", "edge", "run", "--sim", "--bags", "3", "--time-scale", "0",
             "-c", str(config), "--state-dir", str(tmp_path / "state"),
             "--modbus-port", "0", "--opcua-port", "0"],
            stdout=subprocess.PIPE, stderr=err, cwd=tmp_path, timeout=240,
            env=_env(JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}"),
        )  # fmt: skip
    assert done.returncode == 0
    lines = err_path.read_text().splitlines()
    assert len(lines) > 50
    levels = {}
    for line in lines:
        assert line.startswith("<"), line  # no raw library text in the stream
        prio, _, rest = line[1:].partition(">")
        entry = json.loads(rest)
        levels[entry["event"]] = (int(prio), entry["level"])
    assert {(p, lv) for p, lv in levels.values()} <= {(6, "info"), (7, "debug")}, [
        (event, lv) for event, (_, lv) in levels.items() if lv not in ("info", "debug")
    ]
    assert "permissive_dropped" in levels and "interlock_trip" in levels  # present, and at info
    assert "cycle_done" in levels
    # Each bag's picture is kept by default.
    assert sorted(p.name for p in (tmp_path / "state" / "pictures").glob("*.png")) == [
        f"bag-{n:08d}.png" for n in (1, 2, 3)
    ]


def test_ctrl_c_ends_the_sim_without_a_traceback(tmp_path: Path, seed_shelf: Callable[[Path], None]) -> None:
    seed_shelf(tmp_path / "state")
    err_path = tmp_path / "stderr"
    with err_path.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge", "run", "--sim", "--time-scale", "1",
             "--state-dir", str(tmp_path / "state"), "--modbus-port", "0", "--opcua-port", "0"],
            stdout=subprocess.PIPE, stderr=err, cwd=tmp_path, env=_env(),
            start_new_session=True,  # its own process group, as a terminal's foreground job
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            while b'"bag_arrived"' not in err_path.read_bytes():  # mid-bag: the workers are busy
                assert proc.poll() is None, err_path.read_text()[-2000:]
                assert time.monotonic() < deadline, "no bag within 120 s"
                time.sleep(0.2)
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole group, workers included
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    text = err_path.read_text()
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
    assert proc.returncode in (0, 130)
    assert '"station_stopping"' in text


pytestmark = pytest.mark.timeout(300)
