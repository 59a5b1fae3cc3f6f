"""What the station's shell process imports: the controller, the fieldbus, the journal and the fleet
link, not the measurement's libraries (ONNX Runtime and Open3D), which live in the worker process
(the simulator's Open3D in its render process).  Each is counted in the station's resident size
(docs/benchmarks.md, issue 16)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

_SCRIPT = """
import sys
import {module}
print(" ".join(sorted(m for m in {heavy!r} if m in sys.modules)))
"""

#: Never in the shell: the detector's runtime, the trainer's, and Open3D's Plotly viewer.
WORKER_ONLY = ("onnxruntime", "torch", "dash", "plotly", "scipy", "sklearn", "matplotlib", "pandas")


@pytest.mark.parametrize(
    ("module", "heavy"),
    [
        ("edge.controller.hardware", (*WORKER_ONLY, "open3d")),  # the real station renders nothing
        # The simulated camera ray-casts with Open3D in its render process; the shell plans the scenes
        # and computes their truth with numpy (Open3D was ~37 MB of the shell's resident size).
        ("edge.controller.sim_station", (*WORKER_ONLY, "open3d")),
        ("edge.controller.bench", WORKER_ONLY),
    ],
)
def test_the_station_shell_does_not_import_the_measurements_libraries(
    module: str, heavy: tuple[str, ...]
) -> None:
    script = _SCRIPT.format(module=module, heavy=heavy)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"importing {module} imports {out.stdout.strip()}"


_RUN = """
import asyncio, json, socket, sys
from pathlib import Path

from edge.config import StationConfig
from edge.controller.sim_station import SimulatedStation

def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

state = Path(sys.argv[1])
cfg = StationConfig.model_validate(
    {"cycle": {"keep_captures": 2, "depth_previews": True}, "opcua": {"enabled": False}}
)
sim = SimulatedStation(cfg, bags=2, seed=3, time_scale=0.0, state_dir=state, modbus_port=free_port(),
                       measure_worker="process")
asyncio.run(sim.run())
print(json.dumps({
    "cv2": "cv2" in sys.modules,
    "pictures": len(list((state / "pictures").glob("*.png"))),
    "depth": len(list((state / "captures").glob("*/depth_*[0-9].png"))),
    "previews": len(list((state / "captures").glob("*/depth_*_colour.png"))),
}))
"""


@pytest.mark.timeout(300)
def test_the_shell_draws_no_picture_itself_and_never_loads_opencv(tmp_path: Path) -> None:
    """The bag pictures and kept captures are drawn and encoded by the measurement worker
    (`edge.controller.offload`): after two bags, with captures and their previews kept, the
    simulated station's shell has not imported OpenCV (~30 MB resident), and every file is there."""
    out = subprocess.run(
        [sys.executable, "-c", _RUN, str(tmp_path)], capture_output=True, text=True, timeout=280
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["cv2"] is False, "the shell imported OpenCV"
    assert (got["pictures"], got["depth"], got["previews"]) == (2, 6, 6), got
