"""What the station's shell process imports: the controller, the fieldbus, the journal and the fleet
link, not the measurement's libraries (ONNX Runtime and Open3D), which live in the worker process
(the simulator's Open3D in its render process).  Each is counted in the station's resident size
(docs/benchmarks.md, issue 16)."""

from __future__ import annotations

import subprocess
import sys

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
