"""`edge run`, `edge history`, `edge bench modbus`, `edge bench soak`."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from edge.errors import EdgeError
from edge.results import Evidence, Quality, ReasonCode

if TYPE_CHECKING:
    from edge.controller.record import Record


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def run(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
    sim: Annotated[
        bool, typer.Option("--sim", help="Run the complete simulated station (no hardware).")
    ] = False,
    bags: Annotated[int | None, typer.Option("--bags", help="Stop after N bags and print the table.")] = None,
    time_scale: Annotated[
        float | None, typer.Option("--time-scale", help="Simulated time: 1 real time, 0 as fast as possible.")
    ] = None,
    faults: Annotated[
        str | None,
        typer.Option(
            "--faults", help="NAME@BAG[,...]: plc-disconnect, estop, camera-timeout, stall, bad-frame."
        ),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated bags and faults.")] = 0,
    modbus_port: Annotated[
        int | None, typer.Option("--modbus-port", help="Modbus TCP port (sim: 5020).")
    ] = None,
    opcua_port: Annotated[int | None, typer.Option("--opcua-port", help="OPC UA port (sim: 4840).")] = None,
    state_dir: Annotated[
        Path | None, typer.Option("--state-dir", help="Journal, certificates (default: config).")
    ] = None,
    fleet: Annotated[
        bool,
        typer.Option(
            "--fleet",
            help="Sim: also run a Mosquitto and the fleet's primary host, \\[sparkplug] on "
            "(needs mosquitto).",
        ),
    ] = False,
    external_plc: Annotated[
        bool,
        typer.Option(
            "--external-plc",
            help="Sim: no built-in PLC; a real PLC (or a test acting as one) drives the simulated "
            "station over Modbus, in real time. \\[modbus] bind_host and write_clients apply.",
        ),
    ] = False,
) -> None:
    """Run the station: wait for bags, measure them, publish to the PLC and SCADA."""
    from edge.controller.heap import configure_heap

    configure_heap()  # before any thread starts: a flat resident size over months of running
    from edge.config import load_config
    from edge.controller.fault_plan import parse_faults
    from edge.log import configure_logging

    try:
        cfg = load_config(config)
        plan = parse_faults(faults, bags)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if not sim:
        _check_hardware_options(
            bags=bags, time_scale=time_scale, faults=faults, seed=seed, fleet=fleet, external_plc=external_plc
        )
        _check_ports(modbus_port, opcua_port)
        configure_logging(cfg.logging.level, cfg.logging.format, journal=cfg.logging.journal_priority)
        raise typer.Exit(_run_hardware(cfg, modbus_port, opcua_port, state_dir))
    _check_sim_options(bags=bags, time_scale=time_scale, seed=seed)
    _check_ports(modbus_port, opcua_port)
    tty = sys.stderr.isatty()
    configure_logging(
        "warning" if tty else cfg.logging.level, cfg.logging.format, journal=cfg.logging.journal_priority
    )
    summary = _run_sim(
        cfg, bags, plan, seed, time_scale, modbus_port, opcua_port, state_dir,
        progress=tty, fleet=fleet, external_plc=external_plc,
    )  # fmt: skip
    if bags is not None:
        print_table(summary)
    code = 0 if summary.journal_counts.get("pending", 0) == 0 else 1
    raise typer.Exit(code)


def _check_hardware_options(
    *,
    bags: int | None,
    time_scale: float | None,
    faults: str | None,
    seed: int,
    fleet: bool,
    external_plc: bool = False,
) -> None:
    """The simulator's options have no meaning on the hardware path: refuse them by name."""
    for name, given in (
        ("--bags", bags is not None),
        ("--time-scale", time_scale is not None),
        ("--faults", faults is not None),
        ("--seed", seed != 0),
        ("--fleet", fleet),
        ("--external-plc", external_plc),
    ):
        if given:
            raise _fail(f"{name} is for the simulated station; add --sim, or leave it out")


def _check_sim_options(*, bags: int | None, time_scale: float | None, seed: int) -> None:
    if bags is not None and bags < 1:
        raise _fail(f"--bags {bags}: must be at least 1")
    if time_scale is not None and not 0 <= time_scale <= 100:
        raise _fail(f"--time-scale {time_scale}: must be between 0 and 100")
    if seed < 0:
        raise _fail(f"--seed {seed}: must be >= 0")


def _check_ports(modbus_port: int | None, opcua_port: int | None) -> None:
    for name, port in (("--modbus-port", modbus_port), ("--opcua-port", opcua_port)):
        if port is not None and not 0 <= port <= 65535:
            raise _fail(f"{name} {port}: not a TCP port (0..65535)")


def _run_hardware(cfg: Any, modbus_port: int | None, opcua_port: int | None, state_dir: Path | None) -> int:
    """The station on its configured hardware until SIGTERM/SIGINT; the exit code for systemd."""
    from edge.controller.hardware import HardwareStation, hardware_config

    async def main() -> None:
        await HardwareStation(
            hardware_config(cfg, modbus_port=modbus_port, opcua_port=opcua_port, state_dir=state_dir)
        ).run()

    try:
        asyncio.run(main())
    except EdgeError as exc:
        typer.echo(f"error: {exc}", err=True)
        return 1  # systemd: Restart=on-failure
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 130
    return 0


def _run_sim(
    cfg: Any,
    bags: int | None,
    plan: Any,
    seed: int,
    time_scale: float | None,
    modbus_port: int | None,
    opcua_port: int | None,
    state_dir: Path | None,
    *,
    progress: bool,
    fleet: bool = False,
    external_plc: bool = False,
) -> Any:
    """The simulated station; with ``fleet``, beside a Mosquitto and the fleet host (`edge.fleet.demo`)."""
    from edge.controller.progress import run_with_progress
    from edge.controller.sim_station import SimulatedStation

    async def main() -> Any:
        async with contextlib.AsyncExitStack() as stack:
            run_cfg, demo = cfg, None
            if fleet:
                from edge.fleet.demo import demo_fleet

                root = Path(state_dir if state_dir is not None else cfg.station.state_dir)
                demo = await stack.enter_async_context(demo_fleet(root))
                if demo is None:
                    typer.echo(
                        "fleet: skipped (mosquitto is not installed: sudo apt-get install mosquitto)",
                        err=True,
                    )
                else:
                    run_cfg = cfg.model_copy(update={"sparkplug": demo.section(cfg.sparkplug)})
            sim = SimulatedStation(
                run_cfg, bags=bags, faults=plan, seed=seed, time_scale=time_scale,
                modbus_port=modbus_port, opcua_port=opcua_port, state_dir=state_dir,
                external_plc=external_plc,
            )  # fmt: skip
            summary = await run_with_progress(sim, bags, progress)
            if demo is not None:
                node = run_cfg.sparkplug.edge_node_id or run_cfg.station.name
                got = await demo.settle(node, len(summary.rows))
                typer.echo(
                    f"fleet: the primary host recorded {got} new results for this run's {len(summary.rows)} "
                    f"from {run_cfg.sparkplug.group_id}/{node} over Sparkplug B ({demo.broker.url}); "
                    f"edge fleet export --db {demo.record_path}"
                )
            return summary

    try:
        return asyncio.run(main())
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        raise typer.Exit(130) from None


#: How the tables abbreviate an `Evidence` (the JSON and CSV carry the full slug).
EVIDENCE_ABBREVIATIONS: dict[Evidence, str] = {
    Evidence.NONE: "none",
    Evidence.SEEN_FACE: "face",
    Evidence.FREE_SPACE: "free",
    Evidence.MODEL: "model",
}


def dimension_cells(values_mm: tuple[float | None, ...], quality: Quality | None) -> list[str]:
    """L, W, H as the tables show them: ``412.3 ±2.1`` (value, then 1-sigma uncertainty, each only
    when known; a low_confidence rejection shows the uncertainty alone)."""
    sigmas = [None] * len(values_mm) if quality is None else [q.uncertainty_mm for _, q in quality]
    cells = []
    for v, sigma in zip(values_mm, sigmas, strict=True):
        parts = ([] if v is None else [f"{v:.1f}"]) + ([] if sigma is None else [f"±{sigma:.1f}"])
        cells.append(" ".join(parts))
    return cells


def evidence_cell(quality: Quality | None) -> str:
    """What L, W and H rest on, abbreviated: ``face/face/model``; empty when not known."""
    if quality is None:
        return ""
    return "/".join(EVIDENCE_ABBREVIATIONS[q.evidence] for _, q in quality)


def print_table(summary: Any) -> None:
    """True vs measured sizes, uncertainty, accuracy and cycle time, as `edge run --bags N` ends."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title="Simulated station: true vs measured (mm)")
    cols = ("bag", "seq", "status", "true L×W×H", "measured L×W×H", "error L/W/H", "±1σ L/W/H", "evidence")
    for col in (*cols, "cycle s", "fault"):
        t.add_column(col, justify="left" if col in ("status", "evidence", "fault") else "right")
    acc: dict[str, list[float]] = {"L": [], "W": [], "H": []}
    sigma: dict[str, list[float]] = {"L": [], "W": [], "H": []}
    cycles = []
    low_confidence = 0
    for r in summary.rows:
        true = "—" if r.true_mm is None else "×".join(f"{v:.1f}" for v in r.true_mm)
        meas = "—" if r.measured_mm is None else "×".join(f"{v:.1f}" for v in r.measured_mm)
        err = "—"
        if r.true_mm is not None and r.measured_mm is not None:
            diffs = [m - tv for m, tv in zip(r.measured_mm, r.true_mm, strict=True)]
            err = "/".join(f"{d:+.1f}" for d in diffs)
            for k, m, tv in zip("LWH", r.measured_mm, r.true_mm, strict=True):
                acc[k].append(100.0 * (1.0 - abs(m - tv) / tv))
        sig = "—"
        if r.quality is not None:
            sig = "±" + "/".join(f"{q.uncertainty_mm:.1f}" for _, q in r.quality)
            if r.status == "ok":
                for k, (_, q) in zip("LWH", r.quality, strict=True):
                    sigma[k].append(q.uncertainty_mm)
        low_confidence += r.reason == ReasonCode.LOW_CONFIDENCE.slug
        status = r.status if r.status == "ok" else f"{r.status} ({r.reason})"
        cycles.append(r.cycle_s)
        t.add_row(
            str(r.bag),
            str(r.sequence),
            status,
            true,
            meas,
            err,
            sig,
            evidence_cell(r.quality) or "—",
            f"{r.cycle_s:.1f}",
            ",".join(r.faults),
        )
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(t)
    parts = []
    for k, vals in acc.items():
        if vals:
            parts.append(f"{k} {sum(vals) / len(vals):.2f} %")
    sigmas = [f"{k} {sum(v) / len(v):.1f}" for k, v in sigma.items() if v]
    c = summary.journal_counts
    console.print(
        f"mean accuracy (ok bags): {', '.join(parts) or 'n/a'}; "
        f"mean ±1σ (ok bags): {' / '.join(sigmas) + ' mm' if sigmas else 'n/a'}; "
        f"rejected as low_confidence: {low_confidence} of {len(summary.rows)} bags; "
        f"mean cycle time {sum(cycles) / max(1, len(cycles)):.1f} s (station clock); "
        f"journal: {c.get('ok', 0)} ok, {c.get('rejected', 0)} rejected, {c.get('failed', 0)} failed, "
        f"{c.get('pending', 0)} pending, {c.get('unacked', 0)} unacknowledged; state dir {summary.state_dir}"
    )


def parse_since(text: str) -> datetime:
    """An ISO 8601 time (naive = UTC) or a relative age like 30m, 2h, 7d."""
    t = text.strip()
    units = {"s": 1, "m": 60, "h": 3600, "d": 86400}
    if t and t[-1] in units and t[:-1].replace(".", "", 1).isdigit():
        return datetime.now(UTC) - timedelta(seconds=float(t[:-1]) * units[t[-1]])
    try:
        dt = datetime.fromisoformat(t)
    except ValueError:
        raise EdgeError(
            f"--since {text!r}: not a time "
            "(use ISO 8601 like 2026-12-13T08:00:00Z, or an age like 30m, 2h, 7d)"
        ) from None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


EVIDENCE_LETTERS: dict[Evidence, str] = {
    Evidence.NONE: "-",
    Evidence.SEEN_FACE: "F",
    Evidence.FREE_SPACE: "f",
    Evidence.MODEL: "M",
}
HISTORY_WIDTH = 80
_HISTORY_ROW = "{:>5} {:<8} {:<22} {:<14} {:<11} {:<5} {:>4} {:<3}"


def _history_result(status: str, reason: str | None) -> str:
    short = {"failed": "fail", "rejected": "rej"}.get(status, status)
    return short if not reason or reason == "none" else f"{short} {reason}"[:22]


def history_lines(path: Path, records: list[Record]) -> list[str]:
    """`edge history`'s table in at most 80 columns: the day once, then each bag's time, result,
    size rounded to the mm, 1-sigma uncertainties, evidence letters, cycle time and acknowledge."""
    out = [f"journal {path} ({len(records)} records)"]
    head = _HISTORY_ROW.format("seq", "UTC", "result", "L×W×H mm", "±1σ mm", "evid", "s", "ack")
    out.append(head.rstrip())
    day = None
    for r in records:
        j = r.as_json()
        if r.arrived_at[:10] != day:
            day = r.arrived_at[:10]
            out.append(f"{'':>5} {day}")
        dims = (r.length_mm, r.width_mm, r.height_mm)
        size = "×".join(f"{v:.0f}" for v in dims) if all(v is not None for v in dims) else ""
        sigma = "" if r.quality is None else "/".join(f"{q.uncertainty_mm:.1f}" for _, q in r.quality)
        ev = "" if r.quality is None else "/".join(EVIDENCE_LETTERS[q.evidence] for _, q in r.quality)
        row = _HISTORY_ROW.format(
            r.sequence,
            r.arrived_at[11:19],
            _history_result(j["status"], r.reason),
            size,
            sigma[:11],
            ev,
            f"{(r.cycle_time_ms or 0) / 1000:.1f}",
            "yes" if r.acked else "no",
        )
        out.append(row.rstrip())
    if records:
        out.append("evidence: F seen face, f free space, M model, - none; all fields: --json, --csv")
    return out


def history(
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per record per line.")] = False,
    as_csv: Annotated[bool, typer.Option("--csv", help="CSV with a header row, for a spreadsheet.")] = False,
    since: Annotated[
        str | None, typer.Option("--since", help="ISO 8601 time, or an age: 30m, 2h, 7d.")
    ] = None,
    state_dir: Annotated[
        Path | None, typer.Option("--state-dir", help="Where the journal is (default: config).")
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
) -> None:
    """Print the result journal (80 columns; --json and --csv hold every field)."""
    from edge.config import load_config
    from edge.controller.journal import HISTORY_KEYS, JournalDb

    if as_json and as_csv:
        raise _fail("--json and --csv are exclusive")
    try:
        cfg = load_config(config)
        when = parse_since(since) if since is not None else None
        root = state_dir if state_dir is not None else Path(cfg.station.state_dir)
        path = root / cfg.journal.file
        if not path.is_file():
            raise EdgeError(f"{path}: no journal here (is --state-dir right?)")
        db = JournalDb(path)
        try:
            records = db.history(when)
        finally:
            db.close()
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if as_json:
        for r in records:
            typer.echo(json.dumps(r.as_json()))
        return
    if as_csv:
        w = csv.DictWriter(sys.stdout, fieldnames=list(HISTORY_KEYS), lineterminator="\n")
        w.writeheader()
        for r in records:
            w.writerow(r.as_row())
        return
    for line in history_lines(path, records):
        typer.echo(line)


def bench_modbus(
    bags: Annotated[int, typer.Option("--bags", help="Bags measured while the reader polls.")] = 5,
    interval_ms: Annotated[float, typer.Option("--interval-ms", help="Reader poll period.")] = 10.0,
    worker: Annotated[
        str, typer.Option("--worker", help="Measurement worker: process or thread.")
    ] = "process",
    time_scale: Annotated[float, typer.Option("--time-scale", help="Simulated time scale.")] = 0.0,
    sparkplug: Annotated[
        bool,
        typer.Option(
            "--sparkplug", help="With the Sparkplug edge node on, to a Mosquitto started for the run."
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    config: Annotated[Path | None, typer.Option("--config", "-c")] = None,
) -> None:
    """Modbus read latency from a second process while bags are measured, and software time per bag."""
    from edge.controller.heap import configure_heap

    configure_heap()  # as `edge run` does
    from edge.config import load_config
    from edge.controller.bench import bench_modbus as run_bench
    from edge.log import configure_logging
    from edge.machine import machine_info

    if worker not in ("process", "thread"):
        raise _fail(f"--worker {worker!r}: must be process or thread")
    machine = machine_info()  # before the run: its load average says whether the machine was quiet
    try:
        cfg = load_config(config)
        configure_logging("error", "json")
        out = run_bench(
            cfg, bags=bags, interval_ms=interval_ms, worker=worker, time_scale=time_scale, sparkplug=sparkplug
        )
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    out["machine"] = machine
    typer.echo(json.dumps(out) if as_json else "\n".join(f"{k}: {v}" for k, v in out.items()))


def bench_soak(
    bags: Annotated[
        int | None, typer.Option("--bags", help="Bags (default 500; with --storms, per phase: 6).")
    ] = None,
    fault_rate: Annotated[
        float, typer.Option("--fault-rate", help="Share of bags that get a random fault.")
    ] = 0.1,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    storms: Annotated[
        str | None,
        typer.Option(
            "--storms",
            help="Instead: the station as its own process with a PLC outside it, through storms: "
            "all, or some of kill,disk,triggers,logins (real time, ~2 min a phase).",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    config: Annotated[Path | None, typer.Option("--config", "-c")] = None,
) -> None:
    """Soak: many bags with random faults at time scale 0; lost, duplicated, unacknowledged, memory;
    one seed gives the same results (results_digest) however busy the machine.  With --storms:
    kill -9, a full disk, trigger and login storms, each with its Modbus p99."""
    if storms is not None:
        _bench_storms(storms, 6 if bags is None else bags, config, as_json)
        return
    bags = 500 if bags is None else bags
    from edge.controller.heap import configure_heap

    configure_heap()  # as `edge run` does
    from edge.config import load_config
    from edge.controller.bench import bench_soak as run_soak
    from edge.log import configure_logging
    from edge.machine import machine_info

    machine = machine_info()
    try:
        cfg = load_config(config)
        configure_logging("error", "json")
        out = run_soak(cfg, bags=bags, fault_rate=fault_rate, seed=seed)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    out["machine"] = machine
    typer.echo(json.dumps(out) if as_json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    raise typer.Exit(0 if out["passed"] else 1)


def _bench_storms(storms: str, bags: int, config: Path | None, as_json: bool) -> None:
    from edge.controller.bench_storms import PHASES, bench_storms
    from edge.log import configure_logging
    from edge.machine import machine_info

    phases = PHASES if storms.strip() == "all" else tuple(p.strip() for p in storms.split(",") if p.strip())
    machine = machine_info()
    try:
        configure_logging("error", "json")
        out = bench_storms(config, bags=bags, phases=phases)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    out["machine"] = machine
    if as_json:
        typer.echo(json.dumps(out))
    else:
        for name, figures in out["phases"].items():
            typer.echo(f"{name}: " + ", ".join(f"{k} {v}" for k, v in figures.items()))
        typer.echo(f"passed: {out['passed']} ({out['wall_s']} s; work dir {out['work_dir']})")
    raise typer.Exit(0 if out["passed"] else 1)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add the controller's commands to the top-level app and its `bench` group."""
    app.command("run")(run)
    app.command("history")(history)
    bench_app.command("modbus")(bench_modbus)
    bench_app.command("soak")(bench_soak)
