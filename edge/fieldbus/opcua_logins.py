"""OPC UA login failure lockout: who may try again, and when (pure: no I/O, the clock is passed in).

Failures are counted per user name and per peer host.  After ``max_failures`` in a row either key is
locked for ``lockout_s``; each further lockout of the same key doubles the time, up to
``max_lockout_s``.  A locked key is refused without checking the password, the right one included.
A successful login clears the user's and the peer's records.  Unknown user names are counted like
known ones (so a lockout does not tell them apart), and the table is bounded: the record touched
longest ago is dropped first.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

KeyKind = Literal["user", "peer"]


@dataclass(frozen=True)
class LoginPolicy:
    """How many failures lock a key, and for how long."""

    max_failures: int = 5
    lockout_s: float = 30.0
    max_lockout_s: float = 900.0

    def __post_init__(self) -> None:
        if self.max_failures < 1:
            raise ValueError(f"max_failures must be at least 1, got {self.max_failures}")
        if self.lockout_s <= 0 or self.max_lockout_s < self.lockout_s:
            raise ValueError(
                f"need 0 < lockout_s <= max_lockout_s, got {self.lockout_s} and {self.max_lockout_s}"
            )


@dataclass
class _Record:
    failures: int = 0  # since the last lockout (or success)
    lockouts: int = 0  # lockouts so far: the next one lasts lockout_s * 2**lockouts
    locked_until: float = 0.0


@dataclass(frozen=True)
class Lock:
    """A refusal: which key is locked and for how many more seconds."""

    kind: KeyKind
    key: str
    remaining_s: float


class LoginThrottle:
    """Failure records per user and per peer, with the lockout rule above."""

    def __init__(self, policy: LoginPolicy, *, max_tracked: int = 4096) -> None:
        self.policy = policy
        self._max_tracked = max_tracked
        self._records: OrderedDict[tuple[KeyKind, str], _Record] = OrderedDict()

    def __len__(self) -> int:
        return len(self._records)

    def locked(self, user: str, peer: str, now_s: float) -> Lock | None:
        """The lock that refuses this attempt now, if any (the peer's is reported first)."""
        for kind, key in self._keys(user, peer):
            rec = self._records.get((kind, key))
            if rec is not None and rec.locked_until > now_s:
                return Lock(kind, key, rec.locked_until - now_s)
        return None

    def failed(self, user: str, peer: str, now_s: float) -> list[Lock]:
        """Count a wrong password (or unknown user); the locks this failure starts."""
        started = []
        for kind, key in self._keys(user, peer):
            rec = self._touch(kind, key)
            rec.failures += 1
            if rec.failures >= self.policy.max_failures:
                duration = min(self.policy.lockout_s * 2**rec.lockouts, self.policy.max_lockout_s)
                rec.locked_until = now_s + duration
                rec.lockouts += 1
                rec.failures = 0
                started.append(Lock(kind, key, duration))
        return started

    def succeeded(self, user: str, peer: str) -> None:
        """A right password: forget the user's and the peer's failures and lockouts."""
        self._records.pop(("user", user), None)
        self._records.pop(("peer", peer), None)

    @staticmethod
    def _keys(user: str, peer: str) -> tuple[tuple[KeyKind, str], ...]:
        return (("peer", peer), ("user", user))

    def _touch(self, kind: KeyKind, key: str) -> _Record:
        rec = self._records.pop((kind, key), None) or _Record()
        self._records[(kind, key)] = rec  # most recently touched last
        while len(self._records) > self._max_tracked:
            self._records.popitem(last=False)
        return rec
