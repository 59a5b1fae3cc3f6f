"""`edge fleet watch`, `edge fleet export`, `edge fleet status`: the fleet's primary host."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, TextIO

import typer

from edge.errors import EdgeError

if TYPE_CHECKING:
    from rich.table import Table

    from edge.fleet.bags import FleetBag
    from edge.fleet.config import BrokerSettings
    from edge.fleet.host import NodeRow
    from edge.fleet.record import FleetRecord
    from edge.fleet.watch import FleetWatch

fleet_app = typer.Typer(
    help="The fleet's primary host: watch the stations over Sparkplug B (MQTT), export their bags.",
    no_args_is_help=True,
)

DbOpt = Annotated[Path, typer.Option("--db", help="The fleet record (SQLite).")]
View = Literal["live", "plain", "json"]

#: Seconds between the plain lines when stdout is not a terminal.
PLAIN_EVERY_S = 10.0

COLUMNS = (
    "group",
    "node",
    "online",
    "state",
    "mode",
    "last bag",
    "bags",
    "bags/min",
    "historical",
    "gaps",
    "faults",
)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


# -- watch ------------------------------------------------------------------------------------------


def watch(
    broker: Annotated[
        str, typer.Option("--broker", help="Broker URL: mqtt://host[:port] or mqtts://host[:port].")
    ],
    ca: Annotated[
        Path | None,
        typer.Option("--ca", help="CA certificate (PEM) the broker is verified against (mqtts://)."),
    ] = None,
    username: Annotated[str | None, typer.Option("--username", help="Broker user name.")] = None,
    password_file: Annotated[
        Path | None, typer.Option("--password-file", help="File holding the broker password (one line).")
    ] = None,
    host_id: Annotated[
        str, typer.Option("--host-id", help="Primary host id: its STATE topic and MQTT client id.")
    ] = "edge-fleet",
    db: DbOpt = Path("fleet.sqlite"),
    once_idle: Annotated[
        float | None,
        typer.Option("--once-idle", help="Exit after S seconds with no message (scripts, tests)."),
    ] = None,
    json_lines: Annotated[
        bool, typer.Option("--json-lines", help="Print one JSON line per recorded bag instead of the table.")
    ] = False,
) -> None:
    """Be the fleet's primary host: record every station's bags, show the stations live."""
    from edge.fleet.record import FleetRecord
    from edge.log import configure_logging

    try:
        settings = _broker_settings(broker, ca, username, password_file, host_id)
        if once_idle is not None and not once_idle > 0:
            raise EdgeError(f"--once-idle {once_idle} must be more than 0 s")
        record = FleetRecord(db)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    view: View = "json" if json_lines else ("live" if sys.stdout.isatty() else "plain")
    configure_logging("info")
    try:
        asyncio.run(_watch(settings, host_id, record, view, once_idle))
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    finally:
        record.close()


def _broker_settings(
    url: str, ca: Path | None, username: str | None, password_file: Path | None, host_id: str
) -> BrokerSettings:
    """The broker to watch, from the options; an `EdgeError` that names the option at fault."""
    from edge.fleet.config import check_id, parse_broker

    try:
        check_id(host_id, "--host-id")
    except ValueError as exc:
        raise EdgeError(str(exc)) from None
    password = None
    if password_file is not None:
        if username is None:
            raise EdgeError("--password-file is given without --username")
        try:
            password = password_file.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else "not a text file"
            raise EdgeError(f"--password-file {str(password_file)!r}: {why}") from None
    settings = parse_broker(
        url, ca_file=None if ca is None else str(ca), username=username, password=password, what="--broker"
    )
    settings.ssl_context()  # a CA file that does not load is an error now, not at every reconnect
    return settings


async def _watch(
    settings: BrokerSettings, host_id: str, record: FleetRecord, view: View, once_idle: float | None
) -> None:
    from edge.fleet.watch import FleetWatch

    def print_bag(bag: FleetBag, new: bool) -> None:
        if new:
            typer.echo(json.dumps(bag.as_json()))

    fleet = FleetWatch(settings, host_id, record, on_bag=print_bag if view == "json" else None)
    loop = asyncio.get_running_loop()
    signals = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, fleet.stop)
            signals.append(sig)
    shown = asyncio.create_task(_show(fleet, view))
    try:
        await fleet.run(idle_timeout_s=once_idle)
    finally:
        shown.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await shown
        for sig in signals:
            loop.remove_signal_handler(sig)
    if view == "plain":
        _print_plain(fleet)


async def _show(fleet: FleetWatch, view: View) -> None:
    if view == "json":
        return
    if view == "plain":
        while True:
            await asyncio.sleep(PLAIN_EVERY_S)
            _print_plain(fleet)
    from rich.live import Live

    with Live(_table(fleet), refresh_per_second=2, screen=False) as live:
        while True:
            await asyncio.sleep(0.5)
            live.update(_table(fleet))


def _print_plain(fleet: FleetWatch) -> None:
    c = fleet.counters
    typer.echo(
        f"{fleet.broker.url} {'connected' if c.connected else 'not connected'}: {c.messages} messages, "
        f"{c.bags_new} new bags, {c.duplicates} duplicates, {c.rebirths_requested} rebirths requested, "
        f"{c.reconnects} reconnects"
    )
    for cells in table_rows(fleet.host.snapshot(_now_ms())):
        typer.echo("  " + "  ".join(f"{name}={cell}" for name, cell in zip(COLUMNS, cells, strict=True)))


def _table(fleet: FleetWatch) -> Table:
    from rich.table import Table

    c = fleet.counters
    caption = (
        f"{fleet.broker.url} as {fleet.host_id}: {'connected' if c.connected else '[red]not connected[/]'} · "
        f"{c.messages} messages · {c.bags_new} new bags · {c.duplicates} duplicates · "
        f"{c.rebirths_requested} rebirths · {c.reconnects} reconnects"
    )
    table = Table(title="Fleet", caption=caption)
    for name in COLUMNS:
        table.add_column(
            name, justify="right" if name in ("bags", "bags/min", "historical", "gaps") else "left"
        )
    for cells in table_rows(fleet.host.snapshot(_now_ms())):
        table.add_row(*cells)
    return table


def _now_ms() -> int:
    from edge.fleet.watch import wall_ms

    return wall_ms()


def table_rows(rows: list[NodeRow]) -> list[list[str]]:
    """The live table's cells (`COLUMNS`), one list per node."""
    out = []
    for r in rows:
        last = "—"
        if r.last_bag is not None:
            b = r.last_bag
            last = f"{b.sequence} {b.status}"
            if b.length_mm is not None and b.width_mm is not None and b.height_mm is not None:
                last += f" {b.length_mm:.0f}×{b.width_mm:.0f}×{b.height_mm:.0f}"
        faults = str(r.faults)
        if r.fault_code:  # latched now: its code and text
            faults += f" ({r.fault_code} {r.fault_text})" if r.fault_text else f" ({r.fault_code})"
        out.append(
            [
                r.group_id,
                r.edge_node_id,
                "yes" if r.online else "no",
                r.state or "—",
                r.mode or "—",
                last,
                str(r.bags),
                f"{r.bags_per_min:.1f}",
                str(r.historical),
                str(r.gaps),
                faults,
            ]
        )
    return out


# -- export and status ------------------------------------------------------------------------------


def export(
    as_csv: Annotated[bool, typer.Option("--csv", help="CSV with a header row (the default).")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per bag per line.")] = False,
    db: DbOpt = Path("fleet.sqlite"),
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Write here, not to stdout.")] = None,
    group: Annotated[str | None, typer.Option("--group", help="Only this group's bags.")] = None,
    node: Annotated[str | None, typer.Option("--node", help="Only this edge node's bags.")] = None,
) -> None:
    """Export the recorded bags, by group, node, journal and sequence."""
    from edge.fleet.record import FleetRecord

    if as_csv and as_json:
        raise _fail("--csv and --json are exclusive")
    try:
        with FleetRecord(db, create=False) as record, _output(output) as out:
            if as_json:
                for bag in record.bags(group, node):
                    out.write(json.dumps(bag.as_json()) + "\n")
            else:
                record.export_csv(out, group, node)
    except EdgeError as exc:
        raise _fail(str(exc)) from None


@contextlib.contextmanager
def _output(path: Path | None) -> Iterator[TextIO]:
    if path is None:
        yield sys.stdout
        return
    try:
        stream = path.open("w", encoding="utf-8", newline="")
    except OSError as exc:
        raise EdgeError(f"--output {str(path)!r}: {exc.strerror}") from None
    with stream:
        yield stream


def status(
    db: DbOpt = Path("fleet.sqlite"),
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per node per line.")] = False,
) -> None:
    """What the fleet record holds, per node: bags by status, journals, first and last bag."""
    from dataclasses import asdict

    from edge.fleet.bags import iso_ms
    from edge.fleet.record import FleetRecord

    try:
        with FleetRecord(db, create=False) as record:
            summary = record.summary()
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if as_json:
        for s in summary:
            typer.echo(json.dumps(asdict(s)))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Fleet record {db}")
    for name in (
        "group",
        "node",
        "bags",
        "ok",
        "rejected",
        "failed",
        "historical",
        "journals",
        "first",
        "last",
    ):
        table.add_column(name)
    for s in summary:
        table.add_row(
            s.group_id,
            s.edge_node_id,
            *(str(v) for v in (s.bags, s.ok, s.rejected, s.failed, s.historical, s.journals)),
            iso_ms(s.first_finished_ms),
            iso_ms(s.last_finished_ms),
        )
    Console(width=None if sys.stdout.isatty() else 160).print(table)


def bench_fleet(
    stations: Annotated[int, typer.Option("--stations", help="Simulated stations (edge nodes).", min=1)] = 10,
    bags: Annotated[int, typer.Option("--bags", help="Bags per station.", min=1)] = 20,
    rate: Annotated[float, typer.Option("--rate", help="Bags per second per station.")] = 1.0,
    backlog: Annotated[
        int,
        typer.Option("--backlog", help="Results each station holds before its link starts (drained).", min=0),
    ] = 0,
    broker: Annotated[
        str | None,
        typer.Option("--broker", help="Use this broker (default: a Mosquitto started for the run)."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """N stations' edge nodes, one broker, one primary host: result-to-host latency, messages per
    second, CPU per station, lost and duplicated."""
    from edge.fleet.bench import bench_fleet as run_bench
    from edge.log import configure_logging

    configure_logging("error", "json")
    if not rate > 0:
        raise _fail(f"--rate {rate}: must be > 0")
    try:
        out = run_bench(stations=stations, bags=bags, rate_hz=rate, backlog=backlog, broker_url=broker)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    typer.echo(json.dumps(out) if as_json else "\n".join(f"{k}: {v}" for k, v in out.items()))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add `edge fleet ...` and `edge bench fleet`."""
    bench_app.command("fleet")(bench_fleet)
    fleet_app.command("watch")(watch)
    fleet_app.command("export")(export)
    fleet_app.command("status")(status)
    app.add_typer(fleet_app, name="fleet")
