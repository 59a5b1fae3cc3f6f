"""Salted scrypt password hashes for OPC UA users: ``scrypt$n$r$p$salt_b64$hash_b64``."""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets

from edge.errors import ConfigError

DEFAULT_N = 2**14
DEFAULT_R = 8
DEFAULT_P = 1
_DKLEN = 32


def hash_password(password: str, *, n: int = DEFAULT_N, r: int = DEFAULT_R, p: int = DEFAULT_P) -> str:
    """A new salted hash of ``password`` for the config file."""
    if not password:
        raise ConfigError("password must not be empty")
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=_DKLEN)
    return f"scrypt${n}${r}${p}${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"


def dummy_hash(like: str | None = None) -> str:
    """A hash no password matches, with the parameters of ``like`` (default: this module's).

    Checking an unknown user's password against it costs what checking a real one costs, so the
    answer's timing does not tell which user names exist."""
    n, r, p = DEFAULT_N, DEFAULT_R, DEFAULT_P
    if like is not None:
        try:
            _, n_s, r_s, p_s, _, _ = like.split("$")
            n, r, p = int(n_s), int(r_s), int(p_s)
        except ValueError:
            pass  # a malformed hash never matches anyway; the defaults are as good as any
    salt, digest = secrets.token_bytes(16), secrets.token_bytes(_DKLEN)
    return f"scrypt${n}${r}${p}${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"


def verify_password(password: str, encoded: str) -> bool:
    """Whether ``password`` matches ``encoded`` (constant-time compare; a malformed hash never matches)."""
    try:
        scheme, n_s, r_s, p_s, salt_b64, digest_b64 = encoded.split("$")
        if scheme != "scrypt":
            return False
        salt = base64.b64decode(salt_b64, validate=True)
        expected = base64.b64decode(digest_b64, validate=True)
        n, r, p = int(n_s), int(r_s), int(p_s)
        got = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=len(expected))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, expected)
