"""Who gets the Modbus server's connection slots, and who may write: pure rules, no sockets.

Idle sockets must not lock the PLC out (issue 18).  So when the slots are full a newcomer takes the
slot of the connection that never sent a frame (the oldest such first), else of the one silent the
longest; and one slot is kept for the write clients (`[modbus] write_clients`, the PLC), so read-only
clients (SCADA taps, a laptop) can never hold every slot.  A read-only newcomer never evicts a write
client that has spoken.  Writes (FC 5, 6, 15, 16, 23) from a client outside ``write_clients`` are
refused with exception 01, as a gateway answers a function it does not pass on.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass

#: The function codes that write (coils or registers): refused to read-only clients.
WRITE_FUNCTIONS = frozenset({0x05, 0x06, 0x0F, 0x10, 0x17})

Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def networks(entries: Sequence[str]) -> list[Network]:
    return [ipaddress.ip_network(n, strict=False) for n in entries]


def peer_in(host: str, nets: Sequence[Network]) -> bool:
    """Whether a peer address (IPv4, IPv6, or IPv4-mapped IPv6) lies in one of ``nets``."""
    try:
        ip = ipaddress.ip_address(host.split("%")[0])
    except ValueError:  # no usable peer address: nothing to match a list against
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return any(ip in net for net in nets)


@dataclass
class Slot:
    """One open connection as the slot rules see it (times on the server's monotonic clock)."""

    peer: str
    can_write: bool
    connected_s: float
    last_frame_s: float | None = None  # None: it has not sent a frame yet

    def idle_s(self, now_s: float) -> float:
        return now_s - (self.last_frame_s if self.last_frame_s is not None else self.connected_s)


@dataclass(frozen=True)
class Admit:
    """Let the newcomer in; ``evict`` first (None: a slot is free) for the reason ``why``."""

    evict: Slot | None = None
    why: str = ""


@dataclass(frozen=True)
class Refuse:
    why: str


def make_room(
    slots: Sequence[Slot], *, can_write: bool, max_connections: int, now_s: float
) -> Admit | Refuse:
    """Decide a newcomer's admission (see the module docstring)."""
    read_only = [s for s in slots if not s.can_write]
    # One slot stays for the PLC: read-only clients hold at most max_connections - 1.
    ro_limit = max_connections - 1 if max_connections > 1 else max_connections
    full = len(slots) >= max_connections
    ro_full = not can_write and len(read_only) >= ro_limit
    if not (full or ro_full):
        return Admit()
    if can_write:
        candidates = list(slots)
    elif ro_full:
        candidates = read_only
    else:  # the slots are full of write clients: only a silent one may go
        candidates = [s for s in slots if s.last_frame_s is None]
    if not candidates:
        return Refuse(f"max_connections {max_connections}, every slot held by a write client that spoke")
    never = [s for s in candidates if s.last_frame_s is None]
    if never:
        victim = min(never, key=lambda s: s.connected_s)
        return Admit(victim, f"never sent a frame in {victim.idle_s(now_s):.1f} s")
    victim = max(candidates, key=lambda s: s.idle_s(now_s))
    return Admit(victim, f"longest idle ({victim.idle_s(now_s):.1f} s)")
