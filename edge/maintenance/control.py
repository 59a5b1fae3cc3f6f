"""The local control channel: JSON lines over a Unix socket, from the `edge` CLI to the running controller.

Only users of the configured group may connect: the socket file is created with mode 0660 (bound
under a tight umask, so it is never briefly open to others) and handed to that group.  One request
per line, one reply per line::

    → {"id": 1, "method": "jog", "params": {"angle_deg": 30}}
    ← {"id": 1, "ok": true, "result": null}
    ← {"id": 1, "ok": false, "error": {"code": "refused", "message": "jog needs unit mode Maintenance
       (the station is in Production)", "hint": "in Idle (unit mode Production): run `edge unit-mode
       maintenance`, then `edge jog`"}}

A bad request (garbage, an unknown method, wrong parameter types, an oversized line) gets an error
reply and never takes the server down; the controller's own refusals (`EdgeError`) come back as
``refused`` with its message, whole (the client adds no prefix), and its ``hint`` attribute if it
has one: what to do next.  The controller implements `ControlHandler`.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import json
import math
import os
import socket
import stat
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import structlog

from edge.errors import EdgeError
from edge.maintenance.config import ControlSection

log = structlog.get_logger(component="maintenance.control")

DEFAULT_MAX_LINE = 65536
SOCKET_MODE = 0o660


class ControlHandler(Protocol):
    """What the controller offers the technician.  Raise `EdgeError` to refuse with a message."""

    async def status(self) -> dict[str, Any]: ...

    async def home(self) -> None: ...

    async def jog(self, angle_deg: float) -> None: ...

    async def capture(self, out_dir: str) -> str: ...

    async def command(self, command: str) -> dict[str, Any]: ...

    async def set_unit_mode(self, mode: str) -> None: ...


class ControlError(EdgeError, RuntimeError):
    """The control channel failed, or the controller answered with an error."""

    def __init__(self, message: str, code: str = "error", hint: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.hint = hint


class ControllerNotRunning(ControlError, ConnectionError):
    """Nobody is listening on the control socket."""


# --- requests -------------------------------------------------------------------------------------

ParamSpec = dict[str, type]
METHODS: dict[str, ParamSpec] = {
    "status": {},
    "home": {},
    "jog": {"angle_deg": float},
    "capture": {"out_dir": str},
    "command": {"command": str},
    "set_unit_mode": {"mode": str},
}


class BadRequest(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Request:
    id: Any
    method: str
    params: dict[str, Any]


def parse_request(line: bytes) -> Request:
    """Decode and check one request line; `BadRequest` says what is wrong with it."""
    try:
        doc = json.loads(line.decode("utf-8"))
    except UnicodeDecodeError:
        raise BadRequest("bad_request", "request is not UTF-8") from None
    except json.JSONDecodeError as exc:
        raise BadRequest("bad_request", f"request is not JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(doc, dict):
        raise BadRequest("bad_request", "request must be a JSON object")
    method = doc.get("method")
    if not isinstance(method, str):
        raise BadRequest("bad_request", "request needs a string 'method'")
    if method not in METHODS:
        raise BadRequest("unknown_method", f"unknown method {method!r} (known: {', '.join(METHODS)})")
    params = doc.get("params", {})
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise BadRequest("bad_params", f"{method}: 'params' must be an object")
    spec = METHODS[method]
    extra = sorted(set(params) - set(spec))
    if extra:
        raise BadRequest("bad_params", f"{method}: unexpected parameter {', '.join(map(repr, extra))}")
    out: dict[str, Any] = {}
    for name, kind in spec.items():
        if name not in params:
            raise BadRequest("bad_params", f"{method}: missing parameter {name!r}")
        value = params[name]
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise BadRequest("bad_params", f"{method}: {name} must be a finite number, got {value!r}")
            out[name] = float(value)
        elif kind is str:
            if not isinstance(value, str) or not value:
                raise BadRequest("bad_params", f"{method}: {name} must be a non-empty string, got {value!r}")
            out[name] = value
    return Request(doc.get("id"), method, out)


def _reply(
    req_id: Any, result: Any = None, error: tuple[str, str] | None = None, hint: str | None = None
) -> bytes:
    doc: dict[str, Any] = {"id": req_id, "ok": error is None}
    if error is None:
        doc["result"] = result
    else:
        doc["error"] = {"code": error[0], "message": error[1]}
        if hint:
            doc["error"]["hint"] = hint
    return (json.dumps(doc, default=str) + "\n").encode("utf-8")


# --- server ---------------------------------------------------------------------------------------


def _group_id(name: str) -> int:
    try:
        return grp.getgrnam(name).gr_gid
    except KeyError:
        raise ControlError(f"control socket group {name!r} does not exist on this system") from None


def _bind_socket(path: Path, group: str | None) -> socket.socket:
    """A listening Unix socket at ``path``, mode 0660, owned by ``group``; a stale file is replaced."""
    gid = _group_id(group) if group is not None else None
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise ControlError(f"{path}: exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink()  # left behind by a controller that died
        else:
            raise ControlError(f"{path}: another controller is already listening here")
        finally:
            probe.close()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ControlError(f"{path.parent}: cannot create the socket directory ({exc.strerror})") from None
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    # The umask is process-wide, but this runs on the event loop thread before anything else binds.
    old = os.umask(0o177)
    try:
        sock.bind(str(path))
    except OSError as exc:
        sock.close()
        raise ControlError(f"{path}: cannot create the control socket ({exc.strerror})") from None
    finally:
        os.umask(old)
    try:
        if gid is not None:
            os.chown(path, -1, gid)
        os.chmod(path, SOCKET_MODE)
    except OSError as exc:
        sock.close()
        path.unlink(missing_ok=True)
        raise ControlError(f"{path}: cannot give the socket to group {group!r} ({exc.strerror})") from None
    sock.listen(8)
    sock.setblocking(False)
    return sock


class ControlServer:
    """Serves `ControlHandler` on a Unix socket until closed."""

    def __init__(
        self,
        handler: ControlHandler,
        socket_path: str | Path,
        *,
        group: str | None = None,
        max_line_bytes: int = DEFAULT_MAX_LINE,
    ) -> None:
        self.handler = handler
        self.path = Path(socket_path)
        self.group = group
        self.max_line_bytes = max_line_bytes
        self._server: asyncio.Server | None = None

    @classmethod
    def from_config(cls, handler: ControlHandler, c: ControlSection, state_dir: str) -> ControlServer:
        """The server the `[control]` section describes (socket, group, request size); the socket
        defaults to one in ``state_dir`` (`station.state_dir`)."""
        return cls(
            handler,
            socket_path_for(c.socket_path, state_dir),
            group=c.group,
            max_line_bytes=c.max_request_bytes,
        )

    def __repr__(self) -> str:
        return f"ControlServer({str(self.path)!r}, {'serving' if self._server else 'closed'})"

    async def start(self) -> None:
        sock = _bind_socket(self.path, self.group)
        self._server = await asyncio.start_unix_server(self._serve, sock=sock, limit=self.max_line_bytes)
        log.info("control channel listening", path=str(self.path), group=self.group)

    async def aclose(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None
            self.path.unlink(missing_ok=True)
            log.info("control channel closed", path=str(self.path))

    async def __aenter__(self) -> ControlServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readline()
                except ValueError:  # longer than the stream limit: the connection is out of step
                    writer.write(
                        _reply(None, error=("too_large", f"request longer than {self.max_line_bytes} bytes"))
                    )
                    await writer.drain()
                    break
                if not line:
                    break
                if not line.strip():
                    continue
                writer.write(await self._answer(line))
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _answer(self, line: bytes) -> bytes:
        try:
            req = parse_request(line)
        except BadRequest as exc:
            log.warning("bad control request", code=exc.code, message=exc.message)
            return _reply(None, error=(exc.code, exc.message))
        call: Callable[..., Awaitable[Any]] = getattr(self.handler, req.method)
        try:
            result = await call(**req.params)
        except EdgeError as exc:
            log.info("control request refused", method=req.method, message=str(exc))
            hint = getattr(exc, "hint", None)
            return _reply(req.id, error=("refused", str(exc)), hint=hint if isinstance(hint, str) else None)
        except Exception as exc:  # a controller bug must not take the channel down with it
            log.exception("control request failed", method=req.method)
            return _reply(req.id, error=("internal", f"{req.method} failed: {type(exc).__name__}: {exc}"))
        return _reply(req.id, result=result)


# --- client ---------------------------------------------------------------------------------------


class ControlClient:
    """Calls the controller over its control socket; one connection per call."""

    def __init__(self, socket_path: str | Path, timeout_s: float = 5.0) -> None:
        self.path = Path(socket_path)
        self.timeout_s = timeout_s
        self._next_id = 1

    async def call(self, method: str, timeout_s: float | None = None, **params: Any) -> Any:
        """The result of ``method``, or `ControlError` with the controller's message."""
        limit = self.timeout_s if timeout_s is None else timeout_s
        try:
            async with asyncio.timeout(limit):
                reader, writer = await asyncio.open_unix_connection(str(self.path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise ControllerNotRunning(
                f"controller not running at {self.path}",
                "not_running",
                "`systemctl status edge`; the CLI finds the socket from --config, else $EDGE_CONFIG, "
                "else /etc/edge/edge.toml",
            ) from None
        except PermissionError:
            raise ControlError(
                f"permission denied on {self.path}: your user must be in the control socket's group",
                "permission",
                "`sudo usermod -a -G <[control] group> $USER`, then log in again",
            ) from None
        except TimeoutError:
            raise ControlError(
                f"no answer from the controller at {self.path} within {limit:g} s",
                "timeout",
                "`systemctl status edge`; a controller that hangs is restarted by its watchdog",
            ) from None
        except OSError as exc:
            raise ControlError(
                f"cannot reach the controller at {self.path} ({exc.strerror})", "unreachable"
            ) from None
        req_id = self._next_id
        self._next_id += 1
        try:
            writer.write(
                (json.dumps({"id": req_id, "method": method, "params": params}) + "\n").encode("utf-8")
            )
            await writer.drain()
            async with asyncio.timeout(limit):
                line = await reader.readline()
        except TimeoutError:
            raise ControlError(
                f"{method}: no reply from the controller within {limit:g} s",
                "timeout",
                f"`edge status` shows whether it is still at it; give a slow {method} more with --timeout",
            ) from None
        except (ConnectionError, ValueError) as exc:
            raise ControlError(
                f"{method}: connection to the controller failed ({exc})", "unreachable"
            ) from None
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
        if not line:
            raise ControlError(
                f"{method}: the controller closed the connection without a reply", "unreachable"
            )
        try:
            doc = json.loads(line)
        except json.JSONDecodeError:
            raise ControlError(
                f"{method}: the controller sent a reply that is not JSON", "bad_reply"
            ) from None
        if not isinstance(doc, dict) or "ok" not in doc:
            raise ControlError(f"{method}: the controller sent a malformed reply", "bad_reply")
        if not doc["ok"]:
            # The message is the controller's, whole: it names the request already.
            raw = doc.get("error")
            err: dict[str, Any] = raw if isinstance(raw, dict) else {}
            code, message = str(err.get("code", "error")), str(err.get("message", f"{method} failed"))
            hint = err.get("hint")
            raise ControlError(message, code, hint if isinstance(hint, str) else None)
        return doc.get("result")


def socket_path_for(control_socket: str | None, state_dir: str) -> Path:
    """The configured control socket, or ``<state_dir>/control.sock``."""
    return Path(control_socket) if control_socket else Path(state_dir) / "control.sock"
