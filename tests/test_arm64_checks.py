"""deploy/arm64_checks.py's `built`: which compiled packages pip built from an sdist in a venv."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "arm64_checks.py"


def _checks():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("arm64_checks", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _wheel(venv: Path, name: str, tag: str) -> None:
    info = venv / "lib" / "python3.11" / "site-packages" / f"{name}.dist-info"
    info.mkdir(parents=True)
    (info / "WHEEL").write_text(f"Wheel-Version: 1.0\nGenerator: x\nRoot-Is-Purelib: false\nTag: {tag}\n")


def test_pypis_wheels_are_not_built_here(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _wheel(tmp_path, "lgpio-0.2.2.0", "cp311-cp311-manylinux_2_34_aarch64")
    _wheel(tmp_path, "edge_bagdim-0.1.0", "py3-none-any")
    assert _checks().built(tmp_path) == 0
    assert "nothing" in capsys.readouterr().out


def test_a_wheel_built_from_an_sdist_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _wheel(tmp_path, "numpy-2.4.6", "cp311-cp311-manylinux_2_27_aarch64")
    _wheel(tmp_path, "lgpio-0.2.2.0", "cp311-cp311-linux_aarch64")
    assert _checks().built(tmp_path) == 1
    assert capsys.readouterr().out.strip() == "built from source: lgpio-0.2.2.0"


def test_a_venv_without_site_packages_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _checks().built(tmp_path / "nowhere") == 1
    assert "no site-packages" in capsys.readouterr().out
