"""A login storm, run as its own process: ``python -m tests.fieldbus.storm_client URL USER CLIENTS TRIES``.

Each of CLIENTS asyncua clients tries TRIES wrong passwords for USER, one after another, and the
process prints one JSON line: how many were refused, how many got in, how many failed otherwise.
"""

from __future__ import annotations

import asyncio
import json
import sys

from asyncua import Client, ua


async def _one_client(url: str, user: str, tries: int, counts: dict[str, int]) -> None:
    for i in range(tries):
        c = Client(url, timeout=10)
        c.set_user(user)
        c.set_password(f"wrong-{i}")
        try:
            await c.connect()
        except ua.uaerrors.BadUserAccessDenied:
            counts["refused"] += 1
            continue
        except Exception as exc:  # counted and reported: the storm goes on
            counts["other"] += 1
            counts.setdefault(type(exc).__name__, 0)
            counts[type(exc).__name__] += 1
            continue
        counts["accepted"] += 1
        await c.disconnect()


async def _main(url: str, user: str, clients: int, tries: int) -> None:
    counts = {"refused": 0, "accepted": 0, "other": 0}
    await asyncio.gather(*(_one_client(url, user, tries, counts) for _ in range(clients)))
    print(json.dumps(counts))


if __name__ == "__main__":
    url, user, clients, tries = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    asyncio.run(_main(url, user, clients, tries))
