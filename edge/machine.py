"""What machine a benchmark ran on: its processor, widest vector instructions, cores, load and the
numeric libraries' versions.

A figure in milliseconds means little without the machine: the same code on two "2-core x86_64"
machines of one cloud ran ONNX Runtime's detector network in the pipeline in ~2.5 ms on one with
AVX-512 and in 4.7-5.4 ms on one with only AVX2 (docs/benchmarks.md, issue 16).  Every
`edge bench` that reports time carries `machine_info()` in its JSON, so each figure says where it
was measured.
"""

from __future__ import annotations

import os
import platform
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

CPUINFO = Path("/proc/cpuinfo")

#: The vector extensions that change the numeric libraries' kernels, widest first, as /proc/cpuinfo
#: spells their flags (x86: "flags", Arm: "Features").
VECTOR_LEVELS: tuple[tuple[str, str], ...] = (
    ("avx512f", "avx512"),
    ("avx2", "avx2"),
    ("avx", "avx"),
    ("sve", "sve"),
    ("asimd", "neon"),
    ("sse4_2", "sse4.2"),
)


def _cpuinfo_fields(text: str) -> dict[str, str]:
    """The first value of each ``key : value`` line of /proc/cpuinfo (the first processor's)."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            out.setdefault(key.strip().lower(), value.strip())
    return out


def cpu_description(cpuinfo_text: str | None = None) -> tuple[str, str]:
    """(processor model, widest vector extension) from /proc/cpuinfo's text (read when not given).

    The model is x86's ``model name``, or on a Raspberry Pi its board ``Model`` (its cores have no
    name line); the extension one of `VECTOR_LEVELS`' names, or ``"unknown"``."""
    if cpuinfo_text is None:
        try:
            cpuinfo_text = CPUINFO.read_text(encoding="utf-8", errors="replace")
        except OSError:
            cpuinfo_text = ""
    fields = _cpuinfo_fields(cpuinfo_text)
    model = fields.get("model name") or fields.get("model") or platform.processor() or "unknown"
    flags = set((fields.get("flags") or fields.get("features") or "").split())
    level = next((name for flag, name in VECTOR_LEVELS if flag in flags), "unknown")
    return model, level


def package_version(module: str) -> str:
    """The installed version of the distribution ``module``, or ``"not installed"``."""
    try:
        return version(module)
    except PackageNotFoundError:
        return "not installed"


def machine_info() -> dict[str, Any]:
    """The machine, as a benchmark's JSON carries it: architecture, processor, widest vector
    extension, logical cores, the 1-minute load average when the benchmark started (above ~0.3 the
    machine was not quiet), and the Python, numpy and ONNX Runtime versions."""
    model, level = cpu_description()
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {
        "arch": platform.machine(),
        "cpu": model,
        "vector": level,
        "cores": os.cpu_count(),
        "load_1min": load,
        "python": platform.python_version(),
        "numpy": package_version("numpy"),
        "onnxruntime": package_version("onnxruntime"),
    }


def describe_machine(info: dict[str, Any] | None = None) -> str:
    """One line for a benchmark's table: ``x86_64 AMD EPYC (avx2), 2 cores, load 0.12``."""
    m = info or machine_info()
    load = "" if m.get("load_1min") is None else f", load {m['load_1min']}"
    return f"{m['arch']} {m['cpu']} ({m['vector']}), {m['cores']} cores{load}"
