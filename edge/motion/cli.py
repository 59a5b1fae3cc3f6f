"""Motion commands: `edge motion demo` runs the simulated rig through the capture angles."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated

import typer

from edge.errors import EdgeError


def register(app: typer.Typer) -> None:
    """Add the `motion` command group to the top-level app."""
    motion_app = typer.Typer(help="Camera rig motion.", no_args_is_help=True)
    app.add_typer(motion_app, name="motion")

    @motion_app.command("demo")
    def demo(
        config: Annotated[Path | None, typer.Option("--config", "-c", help="TOML config file.")] = None,
        time_scale: Annotated[
            float,
            typer.Option(
                help="Real seconds per simulated second: 0 = as fast as possible, 1 = real time "
                "(the demo's own; the config's motion.sim.time_scale is for the station)."
            ),
        ] = 0.0,
    ) -> None:
        """Home the simulated rig and visit every capture angle, with the interlocks in force."""
        from edge.config import load_config
        from edge.log import configure_logging

        try:
            cfg = load_config(config)
            configure_logging(cfg.logging.level, cfg.logging.format)
            if cfg.motion.driver != "sim":
                raise EdgeError(
                    f"motion demo runs the simulated rig only; the config says driver = {cfg.motion.driver!r}"
                )
            if time_scale < 0 or time_scale != time_scale:
                raise EdgeError(f"--time-scale {time_scale}: must be a number >= 0")
            for line in asyncio.run(_demo(cfg, time_scale)):
                typer.echo(line)
        except EdgeError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


async def _demo(cfg: object, time_scale: float) -> list[str]:
    from edge.clock import VirtualClock
    from edge.config import StationConfig
    from edge.motion.drivers import open_rig
    from edge.safety import build_supervisor
    from edge.safety.signals import SignalTable
    from edge.safety.sim import SimulatedPlantIO

    assert isinstance(cfg, StationConfig)
    clock = VirtualClock(time_scale=time_scale)
    signals = SignalTable()
    supervisor = build_supervisor(cfg.safety, clock=clock, signals=signals)
    rig = await open_rig(cfg.motion, clock=clock, gate=supervisor)
    supervisor.attach(rig)

    plant = SimulatedPlantIO(
        cfg.safety, signals, clock=clock
    )  # e-stop healthy, guard closed, conveyor stopped
    plant.publish()

    lines: list[str] = []
    tasks = [asyncio.create_task(plant.run()), asyncio.create_task(supervisor.run())]
    try:
        await clock.sleep(0.05)
        t0 = clock.now()
        await rig.rail.home()
        lines.append(
            f"homed          rail at {rig.rail.position_deg:8.3f} deg   t = {clock.now() - t0:6.2f} s"
        )
        for nominal in cfg.rig.angles_deg:
            target = nominal + cfg.rig.offset_for(nominal)
            await rig.rail.move_to(target)
            lines.append(
                f"in position    rail at {rig.rail.position_deg:8.3f} deg   t = {clock.now() - t0:6.2f} s"
                f"   (target {target:g} deg, settled)"
            )
        await rig.rail.move_to(cfg.motion.rail.park_deg)
        lines.append(
            f"parked         rail at {rig.rail.position_deg:8.3f} deg   t = {clock.now() - t0:6.2f} s"
        )
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await rig.aclose()
        supervisor.close()
    return lines
