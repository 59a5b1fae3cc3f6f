"""The arrows point down: the interlocks import neither motion nor the station config."""

from __future__ import annotations

import subprocess
import sys


def _modules_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return set(out.stdout.split())


def test_safety_does_not_import_motion() -> None:
    loaded = _modules_after_import("edge.safety")
    assert not {m for m in loaded if m == "edge.motion" or m.startswith("edge.motion.")}
    assert "edge.config" not in loaded
