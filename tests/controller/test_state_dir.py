"""A state directory the station cannot write in (issue 18, item 10): one line naming the directory
and what is wrong, exit code 2 under ``edge run --sim``, no traceback.

As root, chmod does not stop writes, so the real cases use a read-only bind mount (skipped, saying
why, where this process may not mount); the others inject the OSError (EROFS, EACCES) at the first
write, `check_state_dir`'s probe.
"""

from __future__ import annotations

import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.controller.assembly import PROBE_NAME, check_state_dir, probe_write
from edge.errors import EdgeError


def _refusing(bad: Path, code: int) -> object:
    def probe(directory: Path) -> None:
        if directory == bad:
            raise OSError(code, os.strerror(code), str(directory / PROBE_NAME))
        probe_write(directory)

    return probe


def test_a_writable_state_dir_is_created_and_left_clean(tmp_path: Path) -> None:
    state = tmp_path / "new" / "state"
    check_state_dir(state)
    assert state.is_dir() and list(state.iterdir()) == []


def test_a_read_only_state_dir_is_named_with_the_reason(tmp_path: Path) -> None:
    with pytest.raises(EdgeError) as err:
        check_state_dir(tmp_path, probe=_refusing(tmp_path, errno.EROFS))  # type: ignore[arg-type]
    assert (
        str(err.value) == f"station.state_dir {str(tmp_path)!r}: cannot write in it (Read-only file system)"
    )


def test_a_read_only_directory_inside_it_is_named_before_the_opcua_server_trips_on_it(tmp_path: Path) -> None:
    (tmp_path / "opcua").mkdir()
    with pytest.raises(EdgeError) as err:
        check_state_dir(tmp_path, probe=_refusing(tmp_path / "opcua", errno.EACCES))  # type: ignore[arg-type]
    assert (
        str(err.value)
        == f"station.state_dir {str(tmp_path)!r}: cannot write in opcua/ in it (Permission denied)"
    )


def test_a_state_dir_that_is_a_file_is_named(tmp_path: Path) -> None:
    target = tmp_path / "state"
    target.write_text("not a directory")
    with pytest.raises(EdgeError) as err:
        check_state_dir(target)
    assert str(err.value) == f"station.state_dir {str(target)!r}: cannot create it (File exists)"


@pytest.fixture
def read_only(tmp_path: Path) -> Iterator[Path]:
    """``tmp_path/ro``: a read-only bind mount of ``tmp_path/src``, which holds a state dir ``old``."""
    src, ro = tmp_path / "src", tmp_path / "ro"
    (src / "old" / "opcua").mkdir(parents=True)
    (src / "old" / "opcua" / "server_key.pem").write_text("key")
    ro.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root; the injected-EROFS tests cover the logic")
    done = subprocess.run(["mount", "--bind", str(src), str(ro)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot bind-mount here: {done.stderr.decode().strip() or done.returncode}")
    try:
        remount = subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], capture_output=True)
        if remount.returncode != 0:
            pytest.skip(f"cannot remount read-only here: {remount.stderr.decode().strip()}")
        yield ro
    finally:
        subprocess.run(["umount", str(ro)], check=False)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("name", "what"), [("old", "cannot write in it"), ("new", "cannot create it")], ids=["existing", "new"]
)
def test_edge_run_sim_on_a_read_only_state_dir_says_so_in_one_line(
    read_only: Path, name: str, what: str
) -> None:
    state = read_only / name
    res = CliRunner().invoke(
        app,
        [
            "run",
            "--sim",
            "--bags",
            "1",
            "--time-scale",
            "0",
            "--state-dir",
            str(state),
            "--modbus-port",
            "0",
            "--opcua-port",
            "0",
        ],
    )
    assert res.exit_code == 2, res.output
    assert res.output.strip().splitlines()[-1] == (
        f"error: station.state_dir {str(state)!r}: {what} (Read-only file system)"
    )
    assert "Traceback" not in res.output and "server_key.pem" not in res.output
