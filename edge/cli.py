"""The `edge` command: the technician's door into the station.

Each subsystem registers its commands in its own module (``edge/<pkg>/cli.py``) and is added here,
so the CLI's top level stays a list of rooms.  Errors the station raises on purpose (`EdgeError`)
are printed as one clear message with exit status 2; a traceback means a bug.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from edge import __version__
from edge.errors import EdgeError

app = typer.Typer(
    name="edge",
    help="Grain-bag dimensioning station: capture, measure, publish to the PLC and SCADA.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect and validate configuration.", no_args_is_help=True)
app.add_typer(config_app, name="config")
bench_app = typer.Typer(help="Benchmarks: accuracy, speed, detector.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
capture_app = typer.Typer(help="Record a capture from the running controller, or import a recording.")
app.add_typer(capture_app, name="capture")


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print an error for a person and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


@app.callback(invoke_without_command=True)
def _root(
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
) -> None:
    if version:
        typer.echo(f"edge {__version__}")
        raise typer.Exit(0)
    from edge.log import configure_logging

    # Until a command sets its own level: warnings and errors only, on stderr. Unconfigured,
    # structlog prints to stdout, where a log line would corrupt a command's --json output.
    configure_logging("warning")


@config_app.command("check")
def config_check(file: Annotated[Path, typer.Argument(help="TOML config file to validate.")]) -> None:
    """Validate a config file; print every bad key with its value, unit and allowed range."""
    from edge.config import load_config

    try:
        load_config(file)
    except EdgeError as exc:
        raise fail(str(exc)) from None
    typer.echo(f"{file}: OK")


@config_app.command("example")
def config_example() -> None:
    """Print every config key with its default, unit and allowed range (deploy/edge.example.toml)."""
    from edge.config import example_toml

    typer.echo(example_toml(), nl=False)


def _register_subcommands() -> None:
    # Imported here so `edge --help` stays fast and each room owns its own commands.
    from edge.calibration import cli as calibration_cli
    from edge.controller import cli as controller_cli
    from edge.controller import journal_cli
    from edge.fieldbus import cli as fieldbus_cli
    from edge.fleet import cli as fleet_cli
    from edge.maintenance import cli as maintenance_cli
    from edge.motion import cli as motion_cli
    from edge.safety import cli as safety_cli
    from edge.vision import cli as vision_cli
    from edge.vision.detector import cli as detector_cli

    vision_cli.register(app, bench_app, capture_app)
    detector_cli.register(app, bench_app)
    fieldbus_cli.register(app)
    motion_cli.register(app)
    safety_cli.register(app)
    calibration_cli.register(app, bench_app)
    maintenance_cli.register(app, capture_app)
    controller_cli.register(app, bench_app)
    journal_cli.register(app)
    fleet_cli.register(app, bench_app)


_register_subcommands()


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except EdgeError as exc:  # a subsystem error that escaped its command: still no traceback
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
