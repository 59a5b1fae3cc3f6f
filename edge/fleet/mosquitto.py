"""A real Mosquitto broker, started the way a user would, for the tests, the demo and the benchmarks.

`Mosquitto` writes a ``mosquitto.conf`` into its work directory (one loopback listener, persistence,
a log file, optionally TLS and a password file) and runs ``mosquitto -c`` on it as a child process.
Debian's package (``apt-get install mosquitto``, see deploy/testlibs.sh) is what it is written
against: mosquitto 2.0.11 on Debian 12.

`make_test_ca` makes a throw-away CA and a server certificate for ``mqtts://`` on 127.0.0.1.
"""

from __future__ import annotations

import atexit
import base64
import datetime as dt
import hashlib
import ipaddress
import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
import weakref
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from edge.errors import EdgeError
from edge.fleet.config import BrokerSettings
from edge.log import get_logger

log = get_logger("fleet.mosquitto")

#: Where Debian puts the broker (``/usr/sbin`` is not on a normal user's PATH).
SYSTEM_DIRS: tuple[str, ...] = ("/usr/sbin", "/usr/local/sbin", "/usr/bin", "/usr/local/bin")
#: A persistent host session that is offline keeps this many messages queued (mosquitto's default is 1000).
MAX_QUEUED_MESSAGES = 100_000
#: Mosquitto 2's password hash: PBKDF2-SHA512, 101 rounds, 12-byte salt (what ``mosquitto_passwd`` writes).
PBKDF2_ITERATIONS = 101
_SALT_BYTES = 12
_START_TIMEOUT_S = 10.0
_STOP_TIMEOUT_S = 10.0
_LOG_TAIL_LINES = 8
#: Said at every start as root (deliberate here: see ``user root`` in the conf); left out of errors.
_ROOT_WARNING = "should not be run as root"


class BrokerError(EdgeError, RuntimeError):
    """A Mosquitto broker could not be configured, started or stopped."""


class BrokerNotInstalled(BrokerError):
    """The ``mosquitto`` binary is not installed."""


def _find(name: str) -> str | None:
    path = os.environ.get("PATH", "")
    return shutil.which(name, path=os.pathsep.join([p for p in (path, *SYSTEM_DIRS) if p]))


def find_mosquitto() -> Path:
    """The ``mosquitto`` binary (PATH, then /usr/sbin and friends); `BrokerNotInstalled` if none."""
    found = _find("mosquitto")
    if found is None:
        raise BrokerNotInstalled(
            "mosquitto: the MQTT broker is not installed (not on PATH nor in "
            f"{', '.join(SYSTEM_DIRS)}); run  sudo apt-get install -y mosquitto"
        )
    return Path(found)


def find_mosquitto_passwd() -> Path | None:
    """``mosquitto_passwd`` if installed (Debian ships it with the broker), else None."""
    found = _find("mosquitto_passwd")
    return None if found is None else Path(found)


def hash_password(password: str, *, salt: bytes | None = None, iterations: int = PBKDF2_ITERATIONS) -> str:
    """``password`` as mosquitto 2 stores it: ``$7$<iterations>$<base64 salt>$<base64 PBKDF2-SHA512>``."""
    salt = secrets.token_bytes(_SALT_BYTES) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha512", password.encode("utf-8"), salt, iterations, 64)
    return f"$7${iterations}${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"


def _check_credentials(passwords: dict[str, str]) -> None:
    for user, password in passwords.items():
        if not user or ":" in user or any(c in user for c in "\r\n"):
            raise BrokerError(f"broker user name {user!r}: must be non-empty, with no ':' or line breaks")
        if not password or any(c in password for c in "\r\n"):
            raise BrokerError(f"broker password of {user!r}: must be non-empty, with no line breaks")


def write_password_file(path: Path, passwords: dict[str, str], *, tool: Path | None = None) -> None:
    """Write mosquitto's password file (mode 0600): with ``mosquitto_passwd -b`` when ``tool`` is given,
    else the same ``$7$`` lines written here (what that tool writes for mosquitto 2)."""
    _check_credentials(passwords)
    path.unlink(missing_ok=True)
    if tool is None:
        lines = "".join(f"{user}:{hash_password(password)}\n" for user, password in passwords.items())
        path.touch(mode=0o600)
        path.write_text(lines, encoding="utf-8")
        return
    path.touch(mode=0o600)
    for user, password in passwords.items():
        result = subprocess.run(
            [str(tool), "-b", str(path), user, password], capture_output=True, text=True, check=False
        )
        if result.returncode != 0:
            why = (result.stderr or result.stdout).strip() or f"exit status {result.returncode}"
            raise BrokerError(f"{tool}: could not add user {user!r} to {path}: {why}")
    path.chmod(0o600)


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for a TLS listener: the CA clients verify against, and the server's certificate and key."""

    ca_cert: Path
    cert: Path
    key: Path
    ca_key: Path | None = None


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.TraditionalOpenSSL,
                serialization.NoEncryption(),
            )
        )


def _builder(
    subject: x509.Name, issuer: x509.Name, key: ec.EllipticCurvePrivateKey, now: dt.datetime
) -> x509.CertificateBuilder:
    """A certificate of ``key``'s public key, valid for a day either side of ``now``; no extensions yet."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=1))
        .not_valid_after(now + dt.timedelta(days=1))
    )


def _ca_certificate(key: ec.EllipticCurvePrivateKey, name: x509.Name, now: dt.datetime) -> x509.Certificate:
    """The self-signed test CA: it signs certificates, none of which may sign others."""
    return (
        _builder(name, name, key, now)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )


def make_test_ca(directory: Path, hostnames: Iterable[str] = ("localhost", "127.0.0.1")) -> TlsFiles:
    """A throw-away CA and a server certificate signed by it, for ``hostnames`` (DNS names or IP
    addresses, all in the SubjectAlternativeName), valid for a day either side of now.  ECDSA P-256,
    keys written 0600.  Files: ca.pem, ca.key, server.pem, server.key in ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    names: list[x509.GeneralName] = []
    for host in hostnames:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    if not names:
        raise BrokerError("make_test_ca: no host names for the server certificate")
    now = dt.datetime.now(dt.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "edge test CA")])
    ca_cert = _ca_certificate(ca_key, ca_name, now)
    key = ec.generate_private_key(ec.SECP256R1())
    first = next(iter(hostnames))
    cert = (
        _builder(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, first)]), ca_name, key, now)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    files = TlsFiles(
        ca_cert=directory / "ca.pem",
        cert=directory / "server.pem",
        key=directory / "server.key",
        ca_key=directory / "ca.key",
    )
    files.ca_cert.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    files.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(files.key, key)
    _write_key(directory / "ca.key", ca_key)
    return files


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


#: Brokers still running when the interpreter exits are stopped (a test run cut short leaves none).
_LIVE: weakref.WeakSet[Mosquitto] = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:
    for broker in list(_LIVE):
        broker.kill()


class Mosquitto:
    """One Mosquitto broker process on a loopback port, configured from ``workdir/mosquitto.conf``.

    ``with Mosquitto(tmp) as broker:`` starts it and stops it; ``broker.broker_settings()`` is what
    `edge.fleet.mqtt.open_client` takes.  The port stays the same across `restart`."""

    HOST = "127.0.0.1"

    def __init__(
        self,
        workdir: Path,
        *,
        port: int | None = None,
        tls: TlsFiles | None = None,
        passwords: dict[str, str] | None = None,
        persistence: bool = True,
        autosave_interval_s: int = 1,
    ) -> None:
        self.workdir = Path(workdir).resolve()
        self.port = free_port(self.HOST) if port is None else port
        self.tls = tls
        self.passwords: dict[str, str] = dict(passwords or {})
        self.persistence = persistence
        self.autosave_interval_s = autosave_interval_s
        self.binary = find_mosquitto()
        self.conf_path = self.workdir / "mosquitto.conf"
        self.log_path = self.workdir / "mosquitto.log"
        self.output_path = self.workdir / "mosquitto.out"  # stdout/stderr: what comes before the log opens
        self.password_path = self.workdir / "passwords"
        self._process: subprocess.Popen[bytes] | None = None
        if not 0 < self.port < 65536:
            raise BrokerError(f"mosquitto port {self.port}: not a TCP port (1..65535)")
        tls_paths = [tls.ca_cert, tls.cert, tls.key] if tls is not None else []
        for path in [self.workdir, *tls_paths]:
            if any(c.isspace() for c in str(path)):
                raise BrokerError(
                    f"mosquitto path {str(path)!r}: mosquitto.conf cannot name paths with spaces"
                )
        if tls is not None:
            for what, path in (("CA certificate", tls.ca_cert), ("certificate", tls.cert), ("key", tls.key)):
                if not Path(path).is_file():
                    raise BrokerError(f"mosquitto TLS {what} {path}: no such file")
        try:
            self.workdir.mkdir(parents=True, exist_ok=True)
            if self.passwords:
                write_password_file(self.password_path, self.passwords, tool=find_mosquitto_passwd())
            self.conf_path.write_text(self._config(), encoding="utf-8")
        except OSError as exc:
            raise BrokerError(f"mosquitto work directory {self.workdir}: {exc.strerror or exc}") from None

    def _config(self) -> str:
        lines = ["# Written by edge.fleet.mosquitto; rewritten each time a Mosquitto object is made."]
        if os.geteuid() == 0:
            # As root mosquitto 2 switches to the 'mosquitto' user, who cannot read this directory.
            lines.append("user root")
        lines += [
            f"listener {self.port} {self.HOST}",
            f"allow_anonymous {'false' if self.passwords else 'true'}",
        ]
        if self.passwords:
            lines.append(f"password_file {self.password_path}")
        if self.tls is not None:
            lines += [
                f"cafile {Path(self.tls.ca_cert).resolve()}",
                f"certfile {Path(self.tls.cert).resolve()}",
                f"keyfile {Path(self.tls.key).resolve()}",
                "tls_version tlsv1.2",
            ]
        if self.persistence:
            lines += [
                "persistence true",
                f"persistence_location {self.workdir}/",
                "persistence_file mosquitto.db",
                f"autosave_interval {self.autosave_interval_s}",
            ]
        else:
            lines.append("persistence false")
        lines += [
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
            "log_timestamp_format %Y-%m-%dT%H:%M:%S",
            "connection_messages true",
            # An offline persistent session (the primary host) queues this many QoS 1 messages before
            # mosquitto drops any; max_inflight_messages stays at its default (20).
            f"max_queued_messages {MAX_QUEUED_MESSAGES}",
            "set_tcp_nodelay true",
        ]
        return "\n".join(lines) + "\n"

    @property
    def url(self) -> str:
        """``mqtt://127.0.0.1:<port>`` or ``mqtts://...`` (no credentials)."""
        return f"{'mqtts' if self.tls is not None else 'mqtt'}://{self.HOST}:{self.port}"

    @property
    def running(self) -> bool:
        """True while the broker process is alive."""
        return self._process is not None and self._process.poll() is None

    @property
    def pid(self) -> int | None:
        """The broker's process id while it runs."""
        return self._process.pid if self.running and self._process is not None else None

    def broker_settings(self, username: str | None = None, password: str | None = None) -> BrokerSettings:
        """Settings for `edge.fleet.mqtt.open_client`: this broker, its CA for TLS, and the login."""
        return BrokerSettings(
            host=self.HOST,
            port=self.port,
            tls=self.tls is not None,
            ca_file=str(self.tls.ca_cert) if self.tls is not None else None,
            username=username,
            password=password,
        )

    def log_tail(self, lines: int = _LOG_TAIL_LINES, since: int = 0) -> str:
        """The last lines of the broker's log (from byte ``since``) and of its stdout/stderr."""
        out: list[str] = []
        for path, start in ((self.log_path, since), (self.output_path, 0)):
            try:
                with path.open("rb") as f:
                    f.seek(start)
                    text = f.read().decode("utf-8", "replace")
            except OSError:
                continue
            kept = [line for line in text.splitlines() if line.strip() and _ROOT_WARNING not in line]
            out += kept[-lines:]
        return " | ".join(out) if out else "(nothing logged)"

    def start(self) -> None:
        """Start the broker and return once it listens; a `BrokerError` with its last log lines if it
        exits or does not come up within 10 s."""
        if self.running:
            return
        log_offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        if _accepts(self.HOST, self.port):
            raise BrokerError(
                f"mosquitto port {self.HOST}:{self.port}: something is already listening there "
                "(another broker?); pick another port or leave port=None for a free one"
            )
        with self.output_path.open("wb") as output:
            try:
                self._process = subprocess.Popen(
                    [str(self.binary), "-c", str(self.conf_path)],
                    stdin=subprocess.DEVNULL,
                    stdout=output,
                    stderr=subprocess.STDOUT,
                    cwd=self.workdir,
                )
            except OSError as exc:
                raise BrokerError(f"{self.binary}: cannot run it ({exc.strerror or exc})") from None
        process = self._process
        deadline = time.monotonic() + _START_TIMEOUT_S
        while True:
            code = process.poll()
            if code is not None:
                self._process = None
                raise BrokerError(
                    f"mosquitto on port {self.port} exited at start (status {code}): "
                    f"{self.log_tail(since=log_offset)}"
                )
            if self._says_running(log_offset) and _accepts(self.HOST, self.port):
                break
            if time.monotonic() > deadline:
                self.kill()
                raise BrokerError(
                    f"mosquitto on port {self.port} did not come up within {_START_TIMEOUT_S:.0f} s: "
                    f"{self.log_tail(since=log_offset)}"
                )
            time.sleep(0.01)
        _LIVE.add(self)
        log.info("broker started", url=self.url, pid=process.pid, workdir=str(self.workdir))

    def _says_running(self, offset: int) -> bool:
        try:
            with self.log_path.open("rb") as f:
                f.seek(offset)
                return b" running" in f.read()
        except OSError:
            return False

    def stop(self) -> None:
        """SIGTERM and wait: the broker saves its persistence file on the way out.  Killed after 10 s."""
        process = self._process
        if process is None:
            return
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("broker did not stop on SIGTERM; killing it", url=self.url, pid=process.pid)
                process.kill()
                process.wait()
        self._process = None
        _LIVE.discard(self)
        log.info("broker stopped", url=self.url, status=process.returncode)

    def kill(self) -> None:
        """SIGKILL and wait: a crash; whatever was not yet autosaved is lost."""
        process = self._process
        if process is None:
            return
        if process.poll() is None:
            process.kill()
            process.wait()
        self._process = None
        _LIVE.discard(self)
        log.info("broker killed", url=self.url)

    def restart(self) -> None:
        """Stop (if running) and start again on the same port with the same config."""
        self.stop()
        self.start()

    def __enter__(self) -> Mosquitto:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def __repr__(self) -> str:
        state = f"running pid {self.pid}" if self.running else "stopped"
        auth = f", users {sorted(self.passwords)}" if self.passwords else ""
        return f"<Mosquitto {self.url} {state}{auth} in {self.workdir}>"


__all__ = [
    "BrokerError",
    "BrokerNotInstalled",
    "Mosquitto",
    "TlsFiles",
    "find_mosquitto",
    "find_mosquitto_passwd",
    "free_port",
    "hash_password",
    "make_test_ca",
    "write_password_file",
]
