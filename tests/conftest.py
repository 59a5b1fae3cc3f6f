"""Shared test helpers: small rendered scenes, cached per session because rendering takes a moment."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog

from edge.vision.capture import Capture
from edge.vision.sim import SceneSpec, random_scene, scene_truth, shape_for, simulate_capture

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(autouse=True)
def _structlog_as_it_was() -> Iterator[None]:
    """Each test starts from structlog's defaults: a CLI command run in a test configures logging for
    the process (e.g. at level warning), and `structlog.testing.capture_logs` in a later test would
    then miss its info lines."""
    yield
    structlog.reset_defaults()


@pytest.fixture(scope="session")
def _opcua_shelf_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("opcua-shelf")


_SHELF: list[Path] = []


def seed_opcua_shelf(opcua_dir: Path, source_dir: Path) -> None:
    """Give ``opcua_dir`` (a state dir's ``opcua/``) the standard address-space shelf, written once per
    session by the product's own child process into ``source_dir`` and hard-linked from there.

    Each OPC UA server start in a fresh state dir writes its shelf first (5-10 s of a child process:
    about 40 of them in a full run).  The shelf opens read-only, so a link is as good as a copy;
    tests/fieldbus/test_opcua_aspace.py writes it from scratch, as a station's first start does."""
    from edge.fieldbus.opcua_aspace import shelf_path

    source = shelf_path(source_dir)
    if not _SHELF:
        if not source.exists():
            subprocess.run([sys.executable, "-m", "edge.fieldbus.opcua_aspace", str(source)], check=True)
        _SHELF.append(source)
    target = shelf_path(opcua_dir)
    if target.exists():
        return
    opcua_dir.mkdir(parents=True, exist_ok=True)
    for f in sorted(source_dir.glob(f"{source.name}*"), key=lambda p: p.name == source.name):
        dest = opcua_dir / f.name  # the bare name last: it is what the server checks for
        try:
            os.link(f, dest)
        except OSError:
            shutil.copy2(f, dest)


@pytest.fixture
def seed_shelf(_opcua_shelf_dir: Path) -> Callable[[Path], None]:
    """For a station run as another process: ``seed_shelf(state_dir)`` before starting it."""
    return lambda state_dir: seed_opcua_shelf(Path(state_dir) / "opcua", _opcua_shelf_dir)


@pytest.fixture(autouse=True)
def _prebuilt_opcua_shelf(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, _opcua_shelf_dir: Path
) -> None:
    """In-process OPC UA servers find their shelf already there (see `seed_opcua_shelf`); a test marked
    ``cold_shelf`` meets the product's own path."""
    if request.node.get_closest_marker("cold_shelf") is not None:
        return
    import edge.fieldbus.opcua_server as server_mod

    original = server_mod.standard_address_space

    async def seeded(directory: Path) -> Path | None:
        seed_opcua_shelf(Path(directory), _opcua_shelf_dir)
        return await original(directory)

    monkeypatch.setattr(server_mod, "standard_address_space", seeded)
    import edge.fieldbus.process as process_mod

    spawn = process_mod.ProcessEndpoint._spawn

    async def spawn_seeded(self: Any) -> Any:  # an OPC UA server in a process of its own, as stations run it
        state_dir = self.kwargs.get("state_dir")
        if self.builder.endswith(":OpcUaServer") and state_dir is not None:
            seed_opcua_shelf(Path(state_dir) / "opcua", _opcua_shelf_dir)
        return await spawn(self)

    monkeypatch.setattr(process_mod.ProcessEndpoint, "_spawn", spawn_seeded)


@lru_cache(maxsize=32)
def rendered(
    length_mm: float, width_mm: float, height_mm: float, yaw_deg: float, seed: int = 1, cut: bool = False
) -> tuple[SceneSpec, Capture, dict[str, float]]:
    """A rendered scene of a bag of the given size and yaw, with its truth."""
    rng = np.random.default_rng(seed)
    bag = replace(shape_for(length_mm, width_mm, height_mm, rng), yaw_deg=yaw_deg)
    spec = random_scene(rng, cut=cut, bag=None if cut else bag)
    capture = simulate_capture(spec, rng)
    return spec, capture, scene_truth(spec)
