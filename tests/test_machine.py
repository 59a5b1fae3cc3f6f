"""What a benchmark says about the machine it ran on (`edge.machine`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edge import machine
from edge.machine import cpu_description, describe_machine, machine_info

# Abridged /proc/cpuinfo of the machine kinds the benchmarks have run on, and of the target board.
EPYC_AVX512 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse4_1 sse4_2 avx avx2 fma avx512f avx512dq avx512bw
processor\t: 1
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse4_1 sse4_2 avx avx2 fma avx512f avx512dq avx512bw
"""
EPYC_AVX2 = """processor\t: 0
model name\t: AMD EPYC
flags\t\t: fpu sse4_1 sse4_2 avx sse4a avx2 fma
"""
PI4 = """processor\t: 0
BogoMIPS\t: 108.00
Features\t: fp asimd evtstrm crc32 cpuid
CPU implementer\t: 0x41
CPU part\t: 0xd08

Hardware\t: BCM2835
Model\t\t: Raspberry Pi 4 Model B Rev 1.5
"""


@pytest.mark.parametrize(
    ("text", "model", "vector"),
    [
        (EPYC_AVX512, "AMD EPYC 9R14", "avx512"),
        (EPYC_AVX2, "AMD EPYC", "avx2"),
        (PI4, "Raspberry Pi 4 Model B Rev 1.5", "neon"),
    ],
)
def test_the_processor_and_its_widest_vector_extension(text: str, model: str, vector: str) -> None:
    assert cpu_description(text) == (model, vector)


def test_a_cpuinfo_with_nothing_known_in_it_says_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(machine.platform, "processor", lambda: "")
    assert cpu_description("") == ("unknown", "unknown")
    assert cpu_description("garbage without a colon\n\x00\n") == ("unknown", "unknown")


def test_an_unreadable_cpuinfo_is_no_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(machine, "CPUINFO", tmp_path / "missing")
    monkeypatch.setattr(machine.platform, "processor", lambda: "")
    assert cpu_description() == ("unknown", "unknown")
    assert machine_info()["cpu"] == "unknown"


def test_machine_info_is_json_and_names_this_machine() -> None:
    info = json.loads(json.dumps(machine_info()))
    assert set(info) == {"arch", "cpu", "vector", "cores", "load_1min", "python", "numpy", "onnxruntime"}
    assert info["cores"] >= 1 and info["arch"]
    assert info["numpy"] != "not installed" and info["onnxruntime"] != "not installed"
    assert info["load_1min"] is None or info["load_1min"] >= 0.0


def test_one_line_for_a_table() -> None:
    info = {"arch": "x86_64", "cpu": "AMD EPYC", "vector": "avx2", "cores": 2, "load_1min": 0.12}
    assert describe_machine(info) == "x86_64 AMD EPYC (avx2), 2 cores, load 0.12"
    assert describe_machine({**info, "load_1min": None}) == "x86_64 AMD EPYC (avx2), 2 cores"
