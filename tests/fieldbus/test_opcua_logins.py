"""OPC UA logins: checked off the event loop, locked out after failures, at equal cost for unknown users,
and Modbus answering within 10 ms (p99) through a storm of wrong passwords."""

from __future__ import annotations

import asyncio
import gc
import inspect
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
import structlog
from asyncua import Client, ua
from pydantic import ValidationError

import edge.fieldbus.opcua_users as users_mod
from edge.controller.bench import plc_reader
from edge.controller.heap import freeze_startup_heap
from edge.fieldbus.base import FieldbusError
from edge.fieldbus.config import ModbusSection, OpcUaSection, OpcUaUser
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.opcua_logins import Lock, LoginPolicy, LoginThrottle
from edge.fieldbus.opcua_server import OpcUaServer
from edge.fieldbus.opcua_users import ASYNCUA_CHECKED, StationUserManager, install_activate_hook
from edge.fieldbus.passwords import dummy_hash, hash_password, verify_password
from edge.fieldbus.process import ProcessEndpoint
from edge.fieldbus.threaded import ThreadedEndpoint
from tests.fieldbus.opcua_helpers import STATION, free_port

pytestmark = pytest.mark.anyio

REPO = Path(__file__).resolve().parents[2]
CHEAP = [OpcUaUser(name="op", password_hash=hash_password("op-pw", n=2**10), role="operator")]


class Clock:
    """Virtual time for the lockout."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


# --- the lockout rule, with no I/O -----------------------------------------------------------------


def test_lockout_after_max_failures_refuses_even_the_right_password_until_it_expires() -> None:
    t = LoginThrottle(LoginPolicy(max_failures=3, lockout_s=30.0, max_lockout_s=900.0))
    assert t.failed("op", "10.0.0.9", 0.0) == []
    assert t.failed("op", "10.0.0.9", 1.0) == []
    started = t.failed("op", "10.0.0.9", 2.0)
    assert started == [Lock("peer", "10.0.0.9", 30.0), Lock("user", "op", 30.0)]
    assert t.locked("op", "10.0.0.9", 31.9) == Lock("peer", "10.0.0.9", pytest.approx(0.1))
    assert t.locked("op", "10.0.0.7", 31.9) == Lock("user", "op", pytest.approx(0.1)), (
        "the user, from anywhere"
    )
    assert t.locked("viewer", "10.0.0.9", 31.9) is not None, "the peer, for any user"
    assert t.locked("viewer", "10.0.0.7", 31.9) is None
    assert t.locked("op", "10.0.0.9", 32.0) is None, "expired"


def test_each_further_lockout_doubles_up_to_the_cap() -> None:
    t = LoginThrottle(LoginPolicy(max_failures=2, lockout_s=10.0, max_lockout_s=35.0))
    durations = []
    now = 0.0
    for _ in range(4):
        t.failed("op", "p", now)
        lock = t.failed("op", "p", now)
        durations.append(lock[0].remaining_s)
        now += 100.0
    assert durations == [10.0, 20.0, 35.0, 35.0]


def test_a_success_clears_the_user_and_the_peer() -> None:
    t = LoginThrottle(LoginPolicy(max_failures=3, lockout_s=10.0, max_lockout_s=100.0))
    for _ in range(3):
        t.failed("op", "p", 0.0)
    t.succeeded("op", "p")  # e.g. after the lock expired
    assert len(t) == 0
    assert t.failed("op", "p", 50.0) == []
    assert t.failed("op", "p", 50.0) == []
    assert t.failed("op", "p", 50.0)[0].remaining_s == 10.0, "back to the first lockout's length"


def test_unknown_names_are_bounded_oldest_dropped_first() -> None:
    t = LoginThrottle(LoginPolicy(max_failures=100), max_tracked=10)
    for i in range(50):
        t.failed(f"name-{i}", "p", 0.0)
    assert len(t) == 10
    t.failed("again", "p", 0.0)
    assert len(t) == 10 and t._records.get(("peer", "p")) is not None, "the busy peer is kept"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_failures": 0}, "max_failures must be at least 1, got 0"),
        ({"lockout_s": 0.0}, "need 0 < lockout_s <= max_lockout_s, got 0.0 and 900.0"),
        (
            {"lockout_s": 60.0, "max_lockout_s": 30.0},
            "need 0 < lockout_s <= max_lockout_s, got 60.0 and 30.0",
        ),
    ],
)
def test_a_bad_policy_is_named(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        LoginPolicy(**kwargs)


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"login_max_failures": 0}, "login_max_failures"),
        ({"login_lockout_s": -1}, "login_lockout_s"),
        (
            {"login_lockout_s": 60, "login_lockout_max_s": 30},
            "login_lockout_max_s (30 s) must not be smaller than login_lockout_s (60 s)",
        ),
    ],
)
def test_config_refuses_bad_login_keys_by_name(keys: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError) as err:
        OpcUaSection.model_validate(keys)
    assert message in str(err.value)


def test_config_defaults_lock_after_five_failures_for_30_s_up_to_15_min() -> None:
    cfg = OpcUaSection.model_validate({})
    assert (cfg.login_max_failures, cfg.login_lockout_s, cfg.login_lockout_max_s) == (5, 30.0, 900.0)


# --- equal cost for unknown users ------------------------------------------------------------------


def test_the_dummy_hash_has_its_models_parameters_and_matches_nothing() -> None:
    real = hash_password("pw", n=2**10, r=4, p=2)
    dummy = dummy_hash(real)
    assert dummy.split("$")[:4] == ["scrypt", "1024", "4", "2"]
    assert not verify_password("pw", dummy) and not verify_password("", dummy)
    assert dummy_hash().split("$")[:4] == ["scrypt", str(2**14), "8", "1"]
    assert dummy_hash("not a hash").split("$")[:4] == ["scrypt", str(2**14), "8", "1"]


async def test_an_unknown_user_is_checked_against_a_hash_of_the_same_cost(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    checked: list[str] = []

    def noting(password: str, encoded: str) -> bool:
        checked.append(encoded)
        return verify_password(password, encoded)

    monkeypatch.setattr(users_mod, "verify_password", noting)
    um = StationUserManager(OpcUaSection(users=CHEAP), lambda der: True)
    try:
        assert not await um.check("op", "wrong", "p")
        assert not await um.check("nobody", "wrong", "p")
    finally:
        um.close()
    real, dummy = checked
    assert real == CHEAP[0].password_hash
    assert dummy.split("$")[:4] == real.split("$")[:4] and dummy != real


async def test_an_unknown_user_answers_as_slowly_as_a_wrong_password() -> None:
    """With the production scrypt cost (the user names could otherwise be found by timing)."""
    users = [OpcUaUser(name="op", password_hash=hash_password("op-pw"), role="operator")]
    um = StationUserManager(OpcUaSection(users=users, login_max_failures=100), lambda der: True)

    async def median_s(user: str) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            assert not await um.check(user, "wrong", "p")
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    try:
        known, unknown = await median_s("op"), await median_s("nobody")
    finally:
        um.close()
    assert 0.6 < unknown / known < 1.6, (
        f"wrong password {known * 1e3:.1f} ms, unknown user {unknown * 1e3:.1f} ms"
    )


# --- the asyncua hook -----------------------------------------------------------------------------


def test_asyncua_still_has_the_activate_session_path_the_hook_relies_on() -> None:
    """Fails loudly when asyncua changes underneath: re-read opcua_users.py against the new release."""
    from importlib.metadata import version

    from asyncua.common.utils import Buffer
    from asyncua.server.internal_server import InternalServer
    from asyncua.server.internal_session import InternalSession
    from asyncua.server.uaprocessor import UaProcessor

    assert version("asyncua").startswith(ASYNCUA_CHECKED)
    install_activate_hook()
    install_activate_hook()  # idempotent: wrapped once
    hooked = UaProcessor._process_message
    assert hooked.edge_login_hook is True
    original = inspect.getsource(hooked.edge_original)
    assert "edge_original" not in dir(hooked.edge_original), "wrapped only once"
    # The request is handled in this coroutine, with no await between here and get_user ...
    branch = original.split("ActivateSessionRequest_Encoding_DefaultBinary):", 1)[1].split("elif typeid", 1)[
        0
    ]
    assert (
        "self.session.activate_session(params, self._connection.security_policy.peer_certificate)" in branch
    )
    assert "await" not in branch
    # ... which the session calls synchronously, with the token asyncua decrypted as the hook does.
    activate = inspect.getsource(InternalSession.activate_session)
    assert not inspect.iscoroutinefunction(InternalSession.activate_session)
    assert "self.iserver.decrypt_user_token(self, id_token)" in activate
    assert "self.iserver.user_manager.get_user(" in activate
    assert list(inspect.signature(InternalServer.decrypt_user_token).parameters) == [
        "self",
        "isession",
        "token",
    ]
    assert "copy" in vars(Buffer)


def test_an_unchecked_asyncua_release_is_refused_with_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(users_mod, "version", lambda name: "2.2.0")
    with pytest.raises(
        FieldbusError, match=r"asyncua 2\.2\.0 is installed, but the OPC UA login path was checked"
    ):
        install_activate_hook()


# --- over loopback ----------------------------------------------------------------------------------


@asynccontextmanager
async def _serving(
    tmp_path: Path,
    clock: Clock | None = None,
    *,
    own_thread: bool = False,
    own_process: bool = False,
    **keys: Any,
) -> AsyncIterator[Any]:
    """The server on this loop, on a loop and thread of its own (``own_thread``), or in a process of
    its own (``own_process``, as the station runs it by default: `edge.fieldbus.process`)."""
    keys.setdefault("users", CHEAP)
    sim = bool(keys.pop("sim", False))
    cfg = OpcUaSection(port=free_port(), allow_none_policy=True, **keys)
    if own_process:
        kwargs = {"cfg": cfg, "station_name": STATION, "state_dir": tmp_path, "sim": sim}
        endpoint: Any = ProcessEndpoint("edge.fieldbus.opcua_server:OpcUaServer", kwargs, name="opcua")
        served: Any = endpoint
    else:
        served = OpcUaServer(cfg, STATION, tmp_path, sim=sim, clock=clock or time.monotonic)
        endpoint = ThreadedEndpoint(served) if own_thread else served
    await endpoint.start(lambda e: None)
    try:
        yield served
    finally:
        await endpoint.aclose()


async def _login(url: str, user: str, password: str) -> bool:
    c = Client(url, timeout=5)
    c.set_user(user)
    c.set_password(password)
    try:
        async with c:
            return True
    except ua.uaerrors.BadUserAccessDenied:
        return False


async def test_the_password_check_runs_in_the_login_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    threads: list[str] = []

    def noting(password: str, encoded: str) -> bool:
        threads.append(threading.current_thread().name)
        return verify_password(password, encoded)

    monkeypatch.setattr(users_mod, "verify_password", noting)
    async with _serving(tmp_path) as server:
        with structlog.testing.capture_logs() as logs:
            assert not await _login(server.endpoint_url, "op", "wrong")
            assert await _login(server.endpoint_url, "op", "op-pw")
    assert len(threads) == 2 and all(t.startswith("opcua-login") for t in threads), threads
    assert threading.current_thread().name not in threads
    assert not [e for e in logs if e["event"] == "opcua_login_checked_in_place"]


async def test_the_password_is_decrypted_once_and_in_the_login_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The RSA private-key step holds the GIL for 1-2 ms: asyncua would run it twice, on the loop."""
    from asyncua.crypto import uacrypto

    threads: list[str] = []
    for name in ("decrypt_rsa_oaep", "decrypt_rsa15", "decrypt_rsa_oaep_sha256"):
        original = getattr(uacrypto, name)

        def noting(*args: Any, _original: Any = original) -> Any:
            threads.append(threading.current_thread().name)
            return _original(*args)

        monkeypatch.setattr(uacrypto, name, noting)
    async with _serving(tmp_path) as server:
        assert not await _login(server.endpoint_url, "op", "wrong")
        assert await _login(server.endpoint_url, "op", "op-pw")
    assert len(threads) == 2 and all(t.startswith("opcua-login") for t in threads), threads


async def test_after_the_failures_even_the_right_password_is_refused_and_logged(tmp_path: Path) -> None:
    clock = Clock()
    async with _serving(tmp_path, clock, login_max_failures=3, login_lockout_s=30.0) as server:
        url = server.endpoint_url
        with structlog.testing.capture_logs() as logs:
            for i in range(3):
                assert not await _login(url, "op", f"wrong-{i}")
            assert not await _login(url, "op", "op-pw"), "locked: the right password is refused too"
            clock.now_s += 29.0
            assert not await _login(url, "op", "op-pw")
            clock.now_s += 1.0
            assert await _login(url, "op", "op-pw"), "the lock expired"
    locked = [e for e in logs if e["event"] == "opcua_login_locked"]
    assert {(e["user"], e["peer"], e["locked"]) for e in locked} == {
        ("op", "127.0.0.1", "peer"),
        ("op", "127.0.0.1", "user"),
    }
    started = [e for e in locked if "for_s" in e]
    assert [e["for_s"] for e in started] == [30.0, 30.0]
    refusals = [e for e in locked if "retry_in_s" in e]
    assert [e["retry_in_s"] for e in refusals] == [30.0, 1.0]
    assert logs[-1]["event"] == "opcua_login" and logs[-1]["user"] == "op"


async def test_a_successful_login_resets_the_count(tmp_path: Path) -> None:
    async with _serving(tmp_path, Clock(), login_max_failures=3) as server:
        url = server.endpoint_url
        for _ in range(3):
            assert not await _login(url, "op", "wrong")
            assert not await _login(url, "op", "wrong")
            assert await _login(url, "op", "op-pw"), "two failures, then the right one: accepted"


async def test_a_peer_trying_many_names_is_locked_for_every_name(tmp_path: Path) -> None:
    async with _serving(tmp_path, Clock(), login_max_failures=3) as server:
        url = server.endpoint_url
        for name in ("alice", "bob", "carol"):
            assert not await _login(url, name, "guess")
        with structlog.testing.capture_logs() as logs:
            assert not await _login(url, "op", "op-pw")
    assert [(e["event"], e["user"], e["locked"]) for e in logs if e["event"] == "opcua_login_locked"] == [
        ("opcua_login_locked", "op", "peer")
    ]


async def test_anonymous_logins_go_straight_through_the_hook(tmp_path: Path) -> None:
    async with _serving(tmp_path, anonymous="read") as server:
        with structlog.testing.capture_logs() as logs:
            async with Client(server.endpoint_url, timeout=5) as c:
                assert await c.nodes.server.read_browse_name() is not None
    assert not [e for e in logs if e["event"].startswith("opcua_login")], "no password check, no lockout"
    async with _serving(tmp_path, anonymous="none") as server:
        with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):  # asyncua's own refusal, as before
            async with Client(server.endpoint_url, timeout=5):
                pass


# --- Modbus through a login storm ----------------------------------------------------------------


def _p(values_ms: list[float], q: float) -> float:
    ordered = sorted(values_ms)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


@pytest.mark.timeout(180)
# The OPC UA server in a process of its own, as `[opcua] isolation = "process"` runs it. On a loop
# and thread of its own (2026-12-22) it shared the interpreter lock with the Modbus loop: quiet runs
# gave None 4.03 / 2.23 / 2.18 ms and Basic256Sha256 4.54 / 4.13 / 4.00, but inside a clean clone's
# full suite 10.43 and 14.59 ms, so the test was not a gate until the server had its own process.
@pytest.mark.parametrize("channel", ["none", "secure"])
async def test_modbus_p99_stays_within_10_ms_through_a_login_storm(tmp_path: Path, channel: str) -> None:
    """Modbus in this process and OPC UA in its own (`isolation = "process"`); production scrypt
    cost; one process sends 3 x 20 wrong passwords with the lockout set high, so every one is
    hashed, and another polls the Modbus server every 5 ms as the PLC does (`edge bench modbus`'s
    reader)."""
    users = [OpcUaUser(name="op", password_hash=hash_password("op-pw"), role="operator")]
    modbus = ModbusServer(ModbusSection(port=0))
    await modbus.start(lambda e: None)
    ctx = multiprocessing.get_context("spawn")
    stop, queue = ctx.Event(), ctx.Queue()
    reader = ctx.Process(target=plc_reader, args=(modbus.port, 0.005, stop, queue), daemon=True)
    try:
        sim: dict[str, Any] = {"auto_trust_clients": True, "sim": True} if channel == "secure" else {}
        async with _serving(tmp_path, users=users, login_max_failures=100, own_process=True, **sim) as opcua:
            reader.start()
            freeze_startup_heap()  # as the station does once started (this process's heap is the suite's)
            env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
            # The attacker is another machine on the network: here it gets only the CPU left over.
            storm = await asyncio.create_subprocess_exec(
                "nice", "-n", "19", sys.executable, "-m", "edge.fieldbus.login_storm",
                opcua.endpoint_url, "op", "3", "20", channel,
                stdout=subprocess.PIPE, cwd=REPO, env=env,
            )  # fmt: skip
            await asyncio.sleep(1.0)  # the reader's interpreter starting, and its first reads
            t_storm = time.time()
            out, _ = await storm.communicate()
            t_end = time.time()
            stop.set()
            samples, errors = await asyncio.to_thread(queue.get, timeout=30)
    finally:
        gc.unfreeze()
        stop.set()
        reader.join(timeout=10)
        await modbus.aclose()
    counts = json.loads(out.decode().strip().splitlines()[-1]) if out else {}
    latencies_ms = [ms for t, ms in samples if t_storm <= t <= t_end]
    assert errors == 0 and len(latencies_ms) > 100, (errors, len(latencies_ms))
    p50, p99, worst = _p(latencies_ms, 0.5), _p(latencies_ms, 0.99), max(latencies_ms)
    figures = (
        f"{len(latencies_ms)} reads over {t_end - t_storm:.1f} s: "
        f"p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {worst:.2f} ms"
    )
    print(f"login storm ({channel}) {counts}; Modbus {figures}")
    assert counts.get("refused") == 60 and counts.get("accepted") == 0, counts
    assert p99 <= 10.0, figures
