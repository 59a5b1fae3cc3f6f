"""Third-party JavaScript clients for the interoperability tests, installed from the npm registry."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest


def npm_install(tmp_path_factory: pytest.TempPathFactory, package: str, folder: str) -> Path:
    """``package`` (pinned, ``name@version``) installed into a new temporary ``folder``; that folder.

    Skips the test, saying why, where Node.js or npm is missing or npm cannot install it (no
    registry at hand)."""
    if shutil.which("node") is None:
        pytest.skip("Node.js is not installed")
    npm = shutil.which("npm")
    if npm is None:
        pytest.skip(f"npm is not installed, so {package} cannot be")
    where = tmp_path_factory.mktemp(folder)
    try:
        subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--silent", "--prefix", str(where), package],
            check=True, capture_output=True, timeout=180,
        )  # fmt: skip
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"npm could not install {package}: {exc}")
    return where
