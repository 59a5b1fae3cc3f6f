"""The soak's memory figures: the station's children split into its worker and the simulated camera."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge.controller.bench_memory import children_mem, is_sim_renderer, process_mem, role


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc")
def test_the_child_that_maps_open3d_counts_as_the_simulated_camera_not_the_worker() -> None:
    ready = "import sys, time; {}; print('ready', flush=True); time.sleep(30)"
    renderer = subprocess.Popen([sys.executable, "-c", ready.format("import open3d")], stdout=subprocess.PIPE)
    worker = subprocess.Popen([sys.executable, "-c", ready.format("import numpy")], stdout=subprocess.PIPE)
    try:
        for p in (renderer, worker):
            assert p.stdout is not None and p.stdout.readline().startswith(b"ready")
        assert is_sim_renderer(renderer.pid) and not is_sim_renderer(worker.pid)
        assert (role(renderer.pid), role(worker.pid)) == ("sim_camera", "worker")
        deadline = time.monotonic() + 5
        mem = children_mem()
        while mem["sim_camera"].rss_mb == 0.0 and time.monotonic() < deadline:  # /proc lists them promptly
            mem = children_mem()
        assert mem["sim_camera"].rss_mb > mem["worker"].rss_mb > 0.0  # Open3D's libraries outweigh numpy's
        assert mem["opcua"].rss_mb == 0.0
        assert 0.0 < mem["worker"].pss_mb <= mem["worker"].rss_mb, "shared pages divided, not counted whole"
    finally:
        for p in (renderer, worker):
            p.kill()
            p.wait()


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc")
def test_the_opcua_servers_process_counts_as_the_stations_own() -> None:
    child = subprocess.Popen(
        [sys.executable, "-m", "edge.fieldbus.process_child"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
    )  # waits for its first frame: alive until its stdin closes
    try:
        deadline = time.monotonic() + 10
        while process_mem(child.pid).rss_mb < 5.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert role(child.pid) == "opcua"
        assert children_mem()["opcua"].rss_mb > 5.0
    finally:
        assert child.stdin is not None
        child.stdin.close()
        child.wait(timeout=10)


def test_a_process_reports_its_peak_beside_its_resident_size() -> None:
    import numpy as np

    block = np.ones(8 << 20, np.uint8)  # 8 MB resident now: the peak holds it after it is freed
    during = process_mem()
    del block
    after = process_mem()
    assert 0 < during.rss_mb <= during.peak_rss_mb
    assert after.peak_rss_mb >= during.rss_mb
