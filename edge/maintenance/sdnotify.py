"""systemd's notify protocol (sd_notify) without libsystemd: READY=1, WATCHDOG=1, STOPPING=1.

Under ``Type=notify`` systemd passes a datagram socket in ``$NOTIFY_SOCKET``; outside systemd (a
laptop, the tests) the variable is unset and every call is a no-op, so the controller always calls
these unconditionally.  Sends never block (the controller's event loop calls them): a full queue
drops the line.  A failed send is logged, never raised: if the watchdog cannot be petted,
systemd restarting the service is the right outcome, and the controller should not die first.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Awaitable, Callable, Mapping

import structlog

log = structlog.get_logger(component="maintenance.sdnotify")


class SdNotifier:
    """Sends state lines to systemd's notify socket (``@name`` = the abstract namespace)."""

    def __init__(self, address: str | None = None, env: Mapping[str, str] | None = None) -> None:
        environ = os.environ if env is None else env
        self.address = address if address is not None else environ.get("NOTIFY_SOCKET") or None
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *states: str) -> bool:
        """Send ``KEY=value`` lines; True when systemd got them, False when disabled or the send failed."""
        if self.address is None:
            return False
        addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                # Never block the event loop: a notify socket whose queue is full drops the line.
                sock.setblocking(False)
                sock.sendto("\n".join(states).encode("utf-8"), addr)
        except OSError as exc:
            if not self._warned:  # once: a broken socket would otherwise log at the watchdog's rate
                log.warning("sd_notify failed", address=self.address, error=str(exc))
                self._warned = True
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """How often to pet the watchdog (half of ``WatchdogSec``), or None when systemd does not watch us."""
    environ = os.environ if env is None else env
    usec = environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = environ.get("WATCHDOG_PID")
    if pid and pid != str(os.getpid()):
        return None  # meant for another process (e.g. our parent)
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


async def watchdog_loop(
    notifier: SdNotifier,
    interval_s: float,
    healthy: Callable[[], bool],
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
) -> None:
    """Pet the watchdog every ``interval_s`` while ``healthy()`` says so; run as a task, cancel to stop.

    Because this runs on the controller's event loop, a blocked loop stops the petting as well, and
    systemd restarts a station that has hung, not only one that has crashed.
    """
    was_healthy = True
    while True:
        ok = healthy()
        if ok:
            notifier.watchdog()
        if ok != was_healthy:
            log.warning("watchdog petting " + ("resumed" if ok else "withheld: controller unhealthy"))
            was_healthy = ok
        await sleep(interval_s)
