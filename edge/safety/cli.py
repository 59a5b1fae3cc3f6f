"""Safety commands: `edge safety codes` lists every fault code the station can latch."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the `safety` command group to the top-level app."""
    safety_app = typer.Typer(
        help="Interlocks (software permissives, not a safety function).", no_args_is_help=True
    )
    app.add_typer(safety_app, name="safety")

    @safety_app.command("codes")
    def codes() -> None:
        """Print the fault codes (the numbers the PLC and SCADA read) with their meaning."""
        from edge.faults import FaultCode

        for code in FaultCode:
            if code is not FaultCode.NONE:
                typer.echo(f"{int(code):4d}  {code.name:<22} {code.text}")
