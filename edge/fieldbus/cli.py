"""Fieldbus commands: `edge registers`, `edge opcua hash-password`, `edge opcua trust`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer

from edge.errors import EdgeError

opcua_app = typer.Typer(help="OPC UA users and client certificates.", no_args_is_help=True)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def registers(
    as_json: Annotated[bool, typer.Option("--json", help="The map as JSON rows.")] = False,
    as_csv: Annotated[
        bool, typer.Option("--csv", help="The map as a Kepware tag CSV (see docs/register-map.md).")
    ] = False,
    doc: Annotated[bool, typer.Option("--doc", help="The whole docs/register-map.md.")] = False,
    word_order: Annotated[
        str | None, typer.Option("--word-order", help="ABCD or CDAB (default: from config, else ABCD).")
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
) -> None:
    """Print the Modbus register map and its code tables (Markdown unless --json, --csv or --doc)."""
    from edge.config import load_config
    from edge.fieldbus.register_doc import code_tables, render_csv, render_doc, render_json, render_markdown

    if sum((as_json, as_csv, doc)) > 1:
        raise _fail("--json, --csv and --doc are alternatives; pick one")
    try:
        order = word_order or load_config(config).modbus.word_order
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if order not in ("ABCD", "CDAB"):
        raise _fail(f"--word-order {order!r} is not ABCD or CDAB")
    wo: Literal["ABCD", "CDAB"] = "ABCD" if order == "ABCD" else "CDAB"
    if doc:
        if wo != "ABCD":
            raise _fail("--doc documents the default ABCD word order; drop --word-order")
        typer.echo(render_doc(), nl=False)
    elif as_json:
        typer.echo(render_json(wo), nl=False)
    elif as_csv:
        # Kepware sets the word order on the device, not per tag: the CSV is the same for both.
        typer.echo(render_csv(), nl=False)
    else:
        typer.echo(render_markdown(wo) + "\n" + code_tables(), nl=False)


@opcua_app.command("hash-password")
def hash_password_cmd(
    stdin: Annotated[bool, typer.Option("--stdin", help="Read the password from standard input.")] = False,
) -> None:
    r"""Print a salted scrypt hash for an `[\[opcua.users]]` entry's password_hash."""
    from edge.fieldbus.passwords import hash_password

    if stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = typer.prompt("Password", hide_input=True, confirmation_prompt=True)
    try:
        typer.echo(hash_password(password))
    except EdgeError as exc:
        raise _fail(str(exc)) from None


@opcua_app.command("trust")
def trust_cmd(
    certificate: Annotated[Path, typer.Argument(help="Client certificate (DER or PEM) to trust.")],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
) -> None:
    """Copy a client certificate into the trust folder; the server reads it at the next session."""
    from cryptography import x509

    from edge.config import load_config
    from edge.fieldbus.opcua_trust import trust_client_certificate

    try:
        cfg = load_config(config)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    try:
        data = certificate.read_bytes()
    except OSError as exc:
        raise _fail(f"{certificate}: cannot read certificate ({exc.strerror})") from None
    try:
        if data.lstrip().startswith(b"-----"):
            x509.load_pem_x509_certificate(data)
        else:
            x509.load_der_x509_certificate(data)
    except ValueError:
        raise _fail(f"{certificate}: not an X.509 certificate in DER or PEM form") from None
    dest = trust_client_certificate(certificate, Path(cfg.station.state_dir) / cfg.opcua.trust_dir)
    typer.echo(f"trusted: {dest}")


fieldbus_app = typer.Typer(help="Run and inspect the plant connections.", no_args_is_help=True)


@fieldbus_app.command("serve")
def serve(
    sim: Annotated[
        bool, typer.Option("--sim", help="Simulated station: loopback, mock pins, auto-trust.")
    ] = False,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
    modbus_port: Annotated[int | None, typer.Option(help="Override \\[modbus] port.")] = None,
    opcua_port: Annotated[int | None, typer.Option(help="Override \\[opcua] port.")] = None,
    seconds: Annotated[
        float | None, typer.Option(help="Stop after this long (default: until Ctrl-C).")
    ] = None,
) -> None:
    """Serve Modbus, OPC UA and GPIO as configured and print every event that comes in.

    For commissioning: the PLC integrator checks addresses, commands, acks and heartbeats before the
    controller is wired in.  Results appear once the station controller publishes them.
    """
    import asyncio
    import contextlib
    from dataclasses import replace

    from edge.config import fieldbus_settings, load_config
    from edge.fieldbus.factory import build_hub, sim_config

    try:
        cfg = load_config(config)
        settings = fieldbus_settings(cfg)
        if sim:
            settings = sim_config(settings)
        if modbus_port is not None:
            settings = replace(settings, modbus=settings.modbus.model_copy(update={"port": modbus_port}))
        if opcua_port is not None:
            settings = replace(settings, opcua=settings.opcua.model_copy(update={"port": opcua_port}))
    except EdgeError as exc:
        raise _fail(str(exc)) from None

    from edge.log import configure_logging

    configure_logging(cfg.logging.level, cfg.logging.format)

    async def run() -> None:
        hub = build_hub(settings, sim=sim)
        async with hub:
            for ep in hub.endpoints:
                typer.echo(f"started: {ep!r}")

            async def pump() -> None:
                async for event in hub.events():
                    typer.echo(f"event: {event!r}")

            with contextlib.suppress(TimeoutError):  # --seconds ran out
                async with asyncio.timeout(seconds):
                    await pump()

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        typer.echo("stopped")
    except EdgeError as exc:
        raise _fail(str(exc)) from None


def register(app: typer.Typer) -> None:
    """Add the fieldbus commands to the top-level app."""
    app.command("registers")(registers)
    app.add_typer(opcua_app, name="opcua")
    app.add_typer(fieldbus_app, name="fieldbus")
