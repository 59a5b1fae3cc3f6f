"""`edge status | home | jog | capture | unit-mode | reset`: the technician's commands to the controller."""

from __future__ import annotations

import asyncio
import enum
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from edge.errors import EdgeError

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
    "reset": 10.0,
    "set_unit_mode": 10.0,
}


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _call(config: Path | None, sock: Path | None, timeout_s: float | None, method: str, **params: Any) -> Any:
    from edge.config import load_config
    from edge.maintenance.config import resolve_config_path
    from edge.maintenance.control import ControlClient, socket_path_for

    try:
        if sock is None:
            cfg = load_config(resolve_config_path(config))
            sock = socket_path_for(cfg.control.socket_path, cfg.station.state_dir)
        client = ControlClient(sock, timeout_s or DEFAULT_TIMEOUT_S[method])
        return asyncio.run(client.call(method, **params))
    except EdgeError as exc:
        raise _fail(str(exc)) from None


def _flatten(doc: Any, prefix: str = "") -> list[tuple[str, str]]:
    if isinstance(doc, dict):
        out: list[tuple[str, str]] = []
        for k, v in doc.items():
            out.extend(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return [(prefix, json.dumps(doc) if isinstance(doc, list | dict) else str(doc))]


def status(
    config: ConfigOpt = None,
    sock: SocketOpt = None,
    timeout: TimeoutOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the status as JSON.")] = False,
) -> None:
    """State, interlocks, last result and counters of the running controller."""
    doc = _call(config, sock, timeout, "status")
    if as_json:
        typer.echo(json.dumps(doc))
        return
    rows = _flatten(doc)
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        typer.echo(f"{k.ljust(width)}  {v}")


def home(config: ConfigOpt = None, sock: SocketOpt = None, timeout: TimeoutOpt = None) -> None:
    """Home the rail (Maintenance mode, interlocks permitting)."""
    _call(config, sock, timeout, "home")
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
    written = _call(config, sock, timeout, "capture", out_dir=str(out.expanduser().resolve()))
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


def reset(config: ConfigOpt = None, sock: SocketOpt = None, timeout: TimeoutOpt = None) -> None:
    """Reset the controller after a fault has been cleared."""
    _call(config, sock, timeout, "reset")
    typer.echo("reset")


def register(app: typer.Typer, capture_app: typer.Typer) -> None:
    """Add the maintenance commands to the top-level app."""
    app.command("status")(status)
    app.command("home")(home)
    app.command("jog")(jog)
    capture_app.callback(invoke_without_command=True)(capture)
    app.command("unit-mode")(unit_mode)
    app.command("reset")(reset)
