"""`edge journal init`: start a new result journal on purpose, after the old one was lost, so that its
sequence numbers continue instead of starting again at 1 (`edge.controller.sequence_mark`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from edge.errors import EdgeError

journal_app = typer.Typer(help="The result journal.", no_args_is_help=True)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def init_journal(path: Path, continue_from: int = 0) -> tuple[int, Path | None]:
    """A new journal at ``path`` whose next sequence is above its mark and ``continue_from``; the lost
    one's files are kept beside it.  Returns (the next sequence, where the lost file went).  A journal
    that is still there and whole is never replaced."""
    from edge.controller.journal import JournalDb
    from edge.controller.record import JournalError
    from edge.controller.sequence_mark import check_not_lost, set_aside

    try:
        check_not_lost(path)
    except JournalError:
        pass  # lost: what init is for
    else:
        if path.exists():
            db = JournalDb(path)  # whole: say so, and change nothing (beyond moving up to a later mark)
            try:
                last, n = (
                    db.last_sequence(),
                    sum(db.counts()[k] for k in ("ok", "rejected", "failed", "pending")),
                )
            finally:
                db.close()
            raise JournalError(
                f"{path}: a journal is here, with {n} records up to sequence {last}; nothing to do "
                "(init starts a new journal only where one was lost)"
            )
    kept = set_aside(path)
    db = JournalDb(path, new=True, continue_from=continue_from)
    try:
        return db.last_sequence() + 1, kept
    finally:
        db.close()


@journal_app.command("init")
def init_cmd(
    continue_from: Annotated[
        int,
        typer.Option(
            "--continue-from",
            min=0,
            help="The last sequence the PLC saw, if higher than the journal's mark (or there is no mark).",
        ),
    ] = 0,
    state_dir: Annotated[
        Path | None, typer.Option("--state-dir", help="Where the journal is (default: config).")
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Station TOML config.")] = None,
) -> None:
    """Start a new journal where the old one was lost (emptied or deleted), continuing its sequence."""
    from edge.config import load_config

    try:
        cfg = load_config(config)
        root = state_dir if state_dir is not None else Path(cfg.station.state_dir)
        path = root / cfg.journal.file
        nxt, kept = init_journal(path, continue_from)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    except OSError as exc:
        raise _fail(f"{path}: cannot start a new journal ({exc.strerror or exc})") from None
    if kept is not None:
        typer.echo(f"kept the lost journal as {kept}")
    typer.echo(f"new journal {path}: the next bag gets sequence {nxt}")


def register(app: typer.Typer) -> None:
    app.add_typer(journal_app, name="journal")
