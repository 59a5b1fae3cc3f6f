"""A login storm, run as its own process:
``python -m edge.fieldbus.login_storm URL USER CLIENTS TRIES [none|secure]``.

Each of CLIENTS asyncua clients tries TRIES wrong passwords for USER, one after another, each on a new
connection (``secure``: Basic256Sha256 SignAndEncrypt with a certificate made here), and the process
prints one JSON line: how many were refused, how many got in, how many failed otherwise.
"""

from __future__ import annotations

import asyncio
import json
import sys
import tempfile
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

CLIENT_URI = "urn:edge-bench:login-storm"


async def _one_client(
    url: str, user: str, tries: int, counts: dict[str, int], cert: tuple[Path, Path] | None
) -> None:
    for i in range(tries):
        c = Client(url, timeout=10)
        c.set_user(user)
        c.set_password(f"wrong-{i}")
        try:
            if cert is not None:
                c.application_uri = CLIENT_URI
                key, der = cert
                mode = ua.MessageSecurityMode.SignAndEncrypt
                await c.set_security(SecurityPolicyBasic256Sha256, str(der), str(key), mode=mode)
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


async def _main(url: str, user: str, clients: int, tries: int, secure: bool) -> None:
    counts = {"refused": 0, "accepted": 0, "other": 0}
    with tempfile.TemporaryDirectory() as d:
        cert = None
        if secure:
            cert = Path(d) / "key.pem", Path(d) / "cert.der"
            await setup_self_signed_certificate(
                *cert, CLIENT_URI, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "storm"}
            )
        await asyncio.gather(*(_one_client(url, user, tries, counts, cert) for _ in range(clients)))
    print(json.dumps(counts))


if __name__ == "__main__":
    url, user, clients, tries = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    asyncio.run(_main(url, user, clients, tries, secure=sys.argv[5:] == ["secure"]))
