"""OPC UA users: config users with scrypt hashes, checked off the event loop, with a failure lockout.

asyncua 2.1 asks the user manager synchronously, inside its ActivateSession handling, so a password
check there would run on the event loop (~50 ms of scrypt per attempt, the Modbus server waiting).
`install_activate_hook` adds one await before that call: the token's RSA decryption and the check run
in the login thread, and the verdict waits in a context variable for `StationUserManager.get_user`
and asyncua's own `decrypt_user_token` (so the password is decrypted once, off the loop), in the
same task.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextvars import ContextVar
from dataclasses import dataclass
from importlib.metadata import version
from typing import Any, Literal

from asyncua import ua
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.user_managers import UserManager
from asyncua.ua.ua_binary import struct_from_binary

from edge.fieldbus.base import FieldbusError
from edge.fieldbus.config import OpcUaSection
from edge.fieldbus.opcua_build import nid
from edge.fieldbus.opcua_logins import LoginPolicy, LoginThrottle
from edge.fieldbus.passwords import dummy_hash, verify_password
from edge.log import get_logger

log = get_logger("fieldbus.opcua")

Role = Literal["viewer", "operator", "admin"]

#: The asyncua releases whose ActivateSession path `install_activate_hook` was read against.
ASYNCUA_CHECKED = ("2.1.",)


@dataclass
class StationUser(User):
    """An asyncua user carrying our role."""

    station_role: Role = "viewer"


@dataclass(frozen=True)
class _Verdict:
    username: str
    password: str
    accepted: bool
    token_password: bytes | None = None  # the token as it came, encrypted: asyncua decrypts it again


_verdict: ContextVar[_Verdict | None] = ContextVar("opcua_login_verdict", default=None)


class StationUserManager(UserManager):
    """Users from config; anonymous only when configured; nobody is admin by name alone."""

    def __init__(
        self,
        cfg: OpcUaSection,
        channel_trusted: Callable[[bytes], bool],
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._users = {u.name: u for u in cfg.users}
        self._anonymous = cfg.anonymous == "read"
        self._channel_trusted = channel_trusted
        self._clock = clock
        # Unknown users are checked against this, at the cost of the most common real hash.
        cost = Counter(u.password_hash.rsplit("$", 2)[0] for u in cfg.users).most_common(1)
        like = next(
            (u.password_hash for u in cfg.users if cost and u.password_hash.startswith(cost[0][0])), None
        )
        self._dummy = dummy_hash(like)
        policy = LoginPolicy(cfg.login_max_failures, cfg.login_lockout_s, cfg.login_lockout_max_s)
        self.throttle = LoginThrottle(policy)
        # One thread, at a lower priority: a storm of logins uses one core at most, and yields it to the
        # event loop (Modbus, the cycle) whenever both want the same core.
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="opcua-login", initializer=_lower_priority
        )

    def close(self) -> None:
        """Stop the login thread (checks still queued are dropped)."""
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def check(self, username: str, password: str, peer: str) -> bool:
        """Whether ``username`` may log in from ``peer``: the lockout first, then scrypt in the
        login thread, against a dummy hash of the same cost when the user is unknown."""
        _, accepted = await self.check_token(username, lambda: password, peer)
        return accepted

    async def check_token(self, username: str, decrypt: Callable[[], str], peer: str) -> tuple[str, bool]:
        """`check` for a password still encrypted: the lockout first (the user name is in clear), then
        ``decrypt`` and scrypt together in the login thread; the password and the verdict."""
        if self._refused_locked(username, peer):
            return "", False
        entry = self._users.get(username)
        encoded = entry.password_hash if entry is not None else self._dummy

        def decrypt_and_verify() -> tuple[str, bool]:
            password = decrypt()
            return password, verify_password(password, encoded)

        loop = asyncio.get_running_loop()
        password, matched = await loop.run_in_executor(self._executor, decrypt_and_verify)
        return password, self._record(username, peer, matched and entry is not None)

    def _check_here(self, username: str, password: str, peer: str) -> bool:
        """`check` on the calling thread, for a `get_user` that no ActivateSession prepared."""
        if self._refused_locked(username, peer):
            return False
        entry = self._users.get(username)
        matched = verify_password(password, entry.password_hash if entry is not None else self._dummy)
        return self._record(username, peer, matched and entry is not None)

    def _refused_locked(self, username: str, peer: str) -> bool:
        lock = self.throttle.locked(username, peer, self._clock())
        if lock is None:
            return False
        log.warning(
            "opcua_login_locked",
            user=username,
            peer=peer,
            locked=lock.kind,
            retry_in_s=round(lock.remaining_s, 1),
        )
        return True

    def _record(self, username: str, peer: str, accepted: bool) -> bool:
        if accepted:
            self.throttle.succeeded(username, peer)
            return True
        log.warning("opcua_login_refused", user=username, peer=peer, why="unknown user or wrong password")
        for lock in self.throttle.failed(username, peer, self._clock()):
            log.warning(
                "opcua_login_locked", user=username, peer=peer, locked=lock.kind, for_s=lock.remaining_s
            )
        return False

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        # ``certificate`` is the secure channel's client certificate.  asyncua validates only the one a
        # client volunteers in CreateSession, so the channel's is checked here too.
        if certificate and not self._channel_trusted(bytes(certificate)):
            log.warning(
                "opcua_login_refused", user=username or "(anonymous)", why="channel certificate untrusted"
            )
            return None
        if username is None:
            if self._anonymous:  # X509 identity tokens are not offered, so no user name means anonymous
                return StationUser(role=UserRole.Anonymous, name=None, station_role="viewer")
            log.warning("opcua_login_refused", user="(anonymous)", why="anonymous access is off")
            return None
        verdict = _verdict.get()
        if verdict is not None and verdict.username == username and verdict.password == password:
            accepted = verdict.accepted
        else:  # not through ActivateSession (or asyncua changed): the same check, on this thread
            log.warning("opcua_login_checked_in_place", user=username)
            accepted = self._check_here(username, password or "", "(unknown)")
        if not accepted:
            return None
        entry = self._users[username]
        log.info("opcua_login", user=username, role=entry.role)
        # Never asyncua's Admin role: it skips the node access levels, so it could write measurements.
        return StationUser(role=UserRole.User, name=username, station_role=entry.role)


def _lower_priority() -> None:
    """Nice the calling thread by 10 (Linux nice values are per thread; elsewhere, nothing)."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)


_ACTIVATE = nid(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)


def install_activate_hook() -> None:
    """Await `StationUserManager.check` before asyncua's synchronous ActivateSession (idempotent).

    The one patch of asyncua here: ``UaProcessor._process_message`` is wrapped.  For an
    ActivateSession carrying a user name, on a server whose user manager is a `StationUserManager`,
    the wrapper decrypts the token as asyncua does, awaits the check and leaves the verdict for
    ``get_user``; every other request, and every other server, goes straight through.  Read against
    asyncua 2.1 (`ASYNCUA_CHECKED`); tests/fieldbus/test_opcua_logins.py fails if that code changes.
    """
    from asyncua.server.uaprocessor import UaProcessor

    installed = version("asyncua")
    if not installed.startswith(ASYNCUA_CHECKED):
        raise FieldbusError(
            f"asyncua {installed} is installed, but the OPC UA login path was checked against "
            f"{', '.join(v + 'x' for v in ASYNCUA_CHECKED)} only: install that, or re-check "
            "edge/fieldbus/opcua_users.py against the new release"
        )
    original = UaProcessor._process_message
    if getattr(original, "edge_login_hook", False):
        return

    async def _process_message(self: Any, typeid: Any, requesthdr: Any, seqhdr: Any, body: Any) -> Any:
        manager = self.iserver.user_manager
        if typeid != _ACTIVATE or not isinstance(manager, StationUserManager):
            return await original(self, typeid, requesthdr, seqhdr, body)
        token = _verdict.set(await _prepare(self, manager, requesthdr, body))
        try:
            return await original(self, typeid, requesthdr, seqhdr, body)
        finally:
            _verdict.reset(token)

    _process_message.edge_login_hook = True  # type: ignore[attr-defined]
    _process_message.edge_original = original  # type: ignore[attr-defined]
    setattr(UaProcessor, "_process_message", _process_message)  # noqa: B010 (a method, replaced on purpose)
    _install_decrypt_memo()


def _install_decrypt_memo() -> None:
    """asyncua's ``InternalServer.decrypt_user_token`` answers from the verdict when the token is the
    one `_prepare` decrypted in the login thread (the RSA private-key step, ~1-2 ms holding the GIL,
    runs once and off the loop); any other token is decrypted as before."""
    from asyncua.server.internal_server import InternalServer

    original = InternalServer.decrypt_user_token

    def decrypt_user_token(self: Any, isession: Any, token: Any) -> Any:
        verdict = _verdict.get()
        if (
            verdict is not None
            and verdict.token_password is not None
            and token.UserName == verdict.username
            and bytes(token.Password or b"") == verdict.token_password
        ):
            return verdict.username, verdict.password
        return original(self, isession, token)

    decrypt_user_token.edge_original = original  # type: ignore[attr-defined]
    setattr(InternalServer, "decrypt_user_token", decrypt_user_token)  # noqa: B010 (replaced on purpose)


async def _prepare(
    processor: Any, manager: StationUserManager, requesthdr: Any, body: Any
) -> _Verdict | None:
    """The verdict on an ActivateSession's user name and password, or None if it carries none
    (asyncua then refuses or admits the request as it would have)."""
    try:
        params = struct_from_binary(ua.ActivateSessionParameters, body.copy())
        token = params.UserIdentityToken
        if not isinstance(token, ua.UserNameIdentityToken) or token.UserName is None:
            return None
        session = processor.session or processor.iserver.lookup_external_session(
            requesthdr.AuthenticationToken
        )
        if session is None:
            return None
    except Exception:  # asyncua refuses a token it cannot read, with its own status code
        return None
    certificate = processor._connection.security_policy.peer_certificate
    if certificate and not manager._channel_trusted(bytes(certificate)):
        return None  # get_user refuses it first, without a password check
    peer = str(processor.name[0]) if processor.name else "(unknown)"
    decrypt = _decrypted_password(processor.iserver, session, token)
    try:
        password, accepted = await manager.check_token(token.UserName, decrypt, peer)
    except _Unreadable:
        return None  # asyncua decrypts it again, and refuses it with its own status code
    return _Verdict(token.UserName, password, accepted, bytes(token.Password or b""))


class _Unreadable(Exception):
    """A user token asyncua could not decrypt."""


def _decrypted_password(iserver: Any, session: Any, token: Any) -> Callable[[], str]:
    """The token's password, decrypted by asyncua's own code (run in the login thread)."""

    def decrypt() -> str:
        original = type(iserver).decrypt_user_token
        original = getattr(original, "edge_original", original)
        try:
            _, password = original(iserver, session, token)
        except Exception as exc:
            raise _Unreadable from exc
        return str(password or "")

    return decrypt
