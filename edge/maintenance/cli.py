"""`edge status | home | jog | capture | unit-mode` and the PackML commands (`edge clear | reset |
start | stop | hold | unhold | suspend | unsuspend | abort`): the technician's commands to the
controller.  A refusal prints the controller's message and its hint (what to do next), and exits 2."""

from __future__ import annotations

import asyncio
import enum
import json
import sys
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from edge.errors import EdgeError

if TYPE_CHECKING:
    from edge.maintenance.control import ControlClient

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="Station config (default: $EDGE_CONFIG, else /etc/edge/edge.toml)."),
]
SocketOpt = Annotated[
    Path | None, typer.Option("--socket", help="Control socket (default: from the config).")
]
TimeoutOpt = Annotated[
    float | None, typer.Option("--timeout", help="Seconds to wait for the controller.", min=0.1)
]

# How long each request may take by default: moves and captures wait for the rail.
DEFAULT_TIMEOUT_S = {
    "status": 5.0,
    "home": 120.0,
    "jog": 60.0,
    "capture": 180.0,
    "command": 150.0,  # Reset homes the rig (up to 120 s); Stop lets the bag under way finish
    "set_unit_mode": 10.0,
}


def _fail(message: str, hint: str | None = None) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    if hint:
        typer.echo(f"hint: {hint}", err=True)
    return typer.Exit(2)


def _socket(config: Path | None, sock: Path | None) -> Path:
    from edge.config import load_config
    from edge.maintenance.config import resolve_config_path
    from edge.maintenance.control import socket_path_for

    if sock is not None:
        return sock
    cfg = load_config(resolve_config_path(config))
    return socket_path_for(cfg.control.socket_path, cfg.station.state_dir)


def _call(
    config: Path | None,
    sock: Path | None,
    timeout_s: float | None,
    method: str,
    progress: str | None = None,
    **params: Any,
) -> Any:
    """The controller's answer to ``method``; with ``progress``, show the job's progress meanwhile."""
    from edge.maintenance.control import ControlClient

    try:
        path = _socket(config, sock)
        client = ControlClient(path, timeout_s or DEFAULT_TIMEOUT_S[method])
        if progress is None:
            return asyncio.run(client.call(method, **params))
        return asyncio.run(_with_progress(progress, client.call(method, **params), ControlClient(path, 5.0)))
    except EdgeError as exc:
        raise _fail(str(exc), getattr(exc, "hint", None)) from None


async def _with_progress(what: str, request: Coroutine[Any, Any, Any], poller: ControlClient) -> Any:
    """``request``'s result, with the status polled on ``poller`` shown on stderr meanwhile."""
    from edge.maintenance.progress import ProgressPrinter, with_progress

    async def poll() -> dict[str, Any]:
        doc = await poller.call("status")
        return doc if isinstance(doc, dict) else {}

    printer = ProgressPrinter(sys.stderr, tty=sys.stderr.isatty())
    return await with_progress(what, request, poll, printer, now=time.monotonic)


def status(
    config: ConfigOpt = None,
    sock: SocketOpt = None,
    timeout: TimeoutOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the status as JSON.")] = False,
) -> None:
    """The running station for a person: state, PLC link, version, uptime, permissives, fault,
    calibration, last bag (--json: the whole document, for a program)."""
    from edge.maintenance.status_view import render_status

    doc = _call(config, sock, timeout, "status")
    if as_json:
        typer.echo(json.dumps(doc))
        return
    for line in render_status(doc):
        typer.echo(line)


def home(config: ConfigOpt = None, sock: SocketOpt = None, timeout: TimeoutOpt = None) -> None:
    """Home the rail (Maintenance mode, interlocks permitting); shows its progress."""
    _call(config, sock, timeout, "home", progress="home")
    typer.echo("homed")


def jog(
    angle: Annotated[float, typer.Option("--angle", help="Rail angle to move to, deg.", min=-90.0, max=90.0)],
    config: ConfigOpt = None,
    sock: SocketOpt = None,
    timeout: TimeoutOpt = None,
) -> None:
    """Move the rail to an angle (Maintenance mode, interlocks permitting)."""
    _call(config, sock, timeout, "jog", angle_deg=angle)
    typer.echo(f"at {angle:g} deg")


def capture(
    ctx: typer.Context,
    out: Annotated[
        Path | None, typer.Option("--out", help="Directory for the capture (edge-capture/1).")
    ] = None,
    config: ConfigOpt = None,
    sock: SocketOpt = None,
    timeout: TimeoutOpt = None,
) -> None:
    """Record a capture at the configured angles into a directory the controller may write
    (`edge capture --out DIR`), or import a recording (`edge capture import --help`)."""
    if ctx.invoked_subcommand is not None:
        return
    if out is None:
        raise _fail("edge capture needs --out DIR (or a subcommand: edge capture import --help)")
    # The controller runs elsewhere (another working directory): send it an absolute path.
    written = _call(
        config, sock, timeout, "capture", progress="capture", out_dir=str(out.expanduser().resolve())
    )
    typer.echo(f"captured {written}")


class ModeName(enum.StrEnum):
    """The PackML unit modes this station uses (`edge.packml.UnitMode`)."""

    production = "production"
    maintenance = "maintenance"
    manual = "manual"


def unit_mode(
    mode: Annotated[
        ModeName, typer.Argument(help="production, maintenance or manual.", case_sensitive=False)
    ],
    config: ConfigOpt = None,
    sock: SocketOpt = None,
    timeout: TimeoutOpt = None,
) -> None:
    """Ask the controller to change the unit mode (it may refuse, e.g. while a cycle runs)."""
    # Sent as PackTags spells it, e.g. "Maintenance"; the controller maps it to UnitMode.
    _call(config, sock, timeout, "set_unit_mode", mode=mode.value.capitalize())
    typer.echo(f"unit mode {mode.value}")


PACKML_HELP = {
    "clear": "PackML Clear (9): in Aborted, reset the latched fault (refused while its cause holds); "
    "ends in Stopped.",
    "reset": "PackML Reset (1): in Stopped or Complete, reset the interlock latch and home the rig; "
    "ends in Idle.",
    "start": "PackML Start (2): in Idle, start taking bags; ends in Execute.",
    "stop": "PackML Stop (3): stop the rig and let the bag under way finish; ends in Stopped.",
    "hold": "PackML Hold (4): in Execute, finish the bag under way and hold; ends in Held.",
    "unhold": "PackML Unhold (5): in Held, go back to Execute.",
    "suspend": "PackML Suspend (6): in Execute, finish the bag under way and wait; ends in Suspended.",
    "unsuspend": "PackML Unsuspend (7): in Suspended, go back to Execute.",
    "abort": "PackML Abort (8): stop and de-energise the rig at once, from any state; ends in Aborted.",
}


def _packml_command(name: str) -> Callable[..., None]:
    def send(config: ConfigOpt = None, sock: SocketOpt = None, timeout: TimeoutOpt = None) -> None:
        done = _call(config, sock, timeout, "command", command=name)
        typer.echo(f"{name}: {done['from']} -> {done['state']}")

    send.__doc__ = PACKML_HELP[name] + " Sent as the PLC sends it, with the same rules."
    send.__name__ = name
    return send


def register(app: typer.Typer, capture_app: typer.Typer) -> None:
    """Add the maintenance commands to the top-level app."""
    app.command("status")(status)
    app.command("home")(home)
    app.command("jog")(jog)
    capture_app.callback(invoke_without_command=True)(capture)
    app.command("unit-mode")(unit_mode)
    for name in PACKML_HELP:
        app.command(name)(_packml_command(name))
