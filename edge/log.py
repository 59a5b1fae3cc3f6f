"""One place that configures logging: structlog's JSON lines off a TTY, its console renderer on one.

The libraries' standard-library loggers (asyncua, pymodbus, aiomqtt) go through the same renderer
(`structlog.stdlib.ProcessorFormatter` on the root logger), so the JSON stream is all JSON and the
console one format; their levels are floored (`LIBRARY_LEVELS`: asyncua says much at info).  Under
systemd each line starts with its sd-daemon(3) priority (``<4>`` for a warning), which journald
reads (`SyslogLevelPrefix=`, on by default), so ``journalctl -p warning`` means something.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable, MutableMapping
from typing import Any, Literal, TextIO

import structlog

LogFormat = Literal["auto", "json", "console"]
JournalPriority = Literal["auto", "on", "off"]

#: The sd-daemon(3) priority prefix for each level (syslog's numbers: 3 err, 4 warning, 6 info...).
SD_PRIORITY: dict[str, int] = {"critical": 2, "error": 3, "warning": 4, "info": 6, "debug": 7}

#: The least level a library's standard-library logger shows, whatever the station's level.
LIBRARY_LEVELS: dict[str, str] = {
    "asyncua": "warning",  # at info: every session, subscription and address-space load
    "pymodbus": "warning",
    "aiomqtt": "warning",
    "paho": "warning",
}


class _CurrentStderr:
    """``sys.stderr`` as it is when a line is written, not when logging was configured.

    Whatever swaps stderr (a test runner's capture, a CLI runner that closes its stream afterwards)
    then never leaves the loggers writing to a closed file."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()

    def fileno(self) -> int:
        return sys.stderr.fileno()


def under_journald(stream: Any, environ: MutableMapping[str, str] | None = None) -> bool:
    """Whether ``stream`` is the journal's stream: systemd sets ``JOURNAL_STREAM=device:inode`` of
    the socket it connected to stderr (systemd.exec(5)); a redirected stderr no longer matches."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    dev, _, ino = value.partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


def sd_priority(level: str) -> int:
    """The sd-daemon(3) priority of a log level name (unknown names: info)."""
    return SD_PRIORITY.get(level.lower(), SD_PRIORITY["info"])


class SdPriorityPrefix:
    """Wraps a renderer: each line it renders starts with ``<N>``, the level's sd-daemon(3) priority
    (every line, so a multi-line traceback keeps its priority in the journal)."""

    def __init__(self, renderer: Any) -> None:
        self._renderer = renderer

    def __call__(self, logger: Any, method_name: str, event_dict: MutableMapping[str, Any]) -> str:
        prefix = f"<{sd_priority(str(event_dict.get('level', method_name)))}>"
        text = str(self._renderer(logger, method_name, event_dict))
        return "\n".join(prefix + line for line in text.split("\n"))


def _component_from_record(_: Any, __: str, event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    """A library's line names its logger where ours name their component (``asyncua.server...``)."""
    record = event_dict.get("_record")
    if record is not None:
        event_dict.setdefault("component", record.name)
    return event_dict


class _StdlibBridge(logging.StreamHandler[Any]):
    """The root logger's handler that renders library lines as ours; marked, to be replaced alone."""


def _shared_processors() -> list[Any]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]


def _bridge_stdlib(out: Any, renderer: Any, level: int) -> None:
    """Route the standard library's records (the libraries') through ``renderer`` to ``out``."""
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _StdlibBridge)]:
        root.removeHandler(h)
    handler = _StdlibBridge(out)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.format_exc_info,
                renderer,
            ],
            foreign_pre_chain=[_component_from_record, *_shared_processors()],
        )
    )
    root.addHandler(handler)
    root.setLevel(level)
    names = logging.getLevelNamesMapping()
    for name, floor in LIBRARY_LEVELS.items():
        logging.getLogger(name).setLevel(max(level, names[floor.upper()]))


def configure_logging(
    level: str = "info",
    fmt: LogFormat = "auto",
    stream: TextIO | None = None,
    journal: JournalPriority = "auto",
) -> None:
    """Configure structlog and the standard library once for the process; safe to call again (the
    last call wins).

    Without ``stream`` the lines go to whatever ``sys.stderr`` is at the time of writing.
    ``journal``: prefix each line with its sd-daemon(3) priority: ``on``, ``off``, or ``auto`` (when
    the stream is the journal's, `under_journald`)."""
    out: Any = stream if stream is not None else _CurrentStderr()
    if stream is None:  # a child process writing to the same stderr can copy these
        _SETTINGS.update(level=level, fmt=fmt, journal=journal)
    use_console = fmt == "console" or (fmt == "auto" and hasattr(out, "isatty") and out.isatty())
    renderer: Any = structlog.dev.ConsoleRenderer() if use_console else structlog.processors.JSONRenderer()
    if journal == "on" or (journal == "auto" and under_journald(out)):
        renderer = SdPriorityPrefix(renderer)
    numeric = logging.getLevelNamesMapping()[level.upper()]
    structlog.configure(
        processors=[
            *_shared_processors(),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )
    _bridge_stdlib(out, renderer, numeric)


_SETTINGS: dict[str, Any] = {}


def logging_settings() -> dict[str, Any]:
    """`configure_logging`'s arguments as last called for stderr (empty if it never was): a child
    process that inherits stderr passes them to its own `configure_logging`."""
    return dict(_SETTINGS)


def get_logger(name: str) -> structlog.stdlib.BoundLogger:
    """A logger bound to a component name."""
    logger: structlog.stdlib.BoundLogger = structlog.get_logger(component=name)
    return logger


class RepeatLimiter:
    """Rate-limits a log line that can repeat in a loop (a poll that keeps failing, a reconnect).

    The first occurrence of an event (per ``key``) is logged at once; later ones at most once every
    ``every_s``, carrying ``repeated=k``: how many were held back since the last line.  `clear`
    after a recovery, so the next failure is logged at once again."""

    def __init__(self, every_s: float = 10.0, now: Callable[[], float] = time.monotonic) -> None:
        if not every_s > 0:
            raise ValueError(f"every_s must be > 0, got {every_s!r}")
        self.every_s = every_s
        self._now = now
        self._seen: dict[tuple[str, str], list[float]] = {}  # (event, key) -> [last logged, held back]

    def log(self, logger: Any, level: str, event: str, *, key: str = "", **fields: Any) -> bool:
        """Log ``event`` at ``level`` on ``logger`` unless it was logged less than ``every_s`` ago;
        returns whether it was written."""
        now = self._now()
        seen = self._seen.get((event, key))
        if seen is not None and now - seen[0] < self.every_s:
            seen[1] += 1
            return False
        if seen is not None and seen[1]:
            fields["repeated"] = int(seen[1])
        self._seen[(event, key)] = [now, 0]
        getattr(logger, level)(event, **fields)
        return True

    def held_back(self, event: str, key: str = "") -> int:
        """Occurrences of ``event`` not logged since its last line."""
        seen = self._seen.get((event, key))
        return int(seen[1]) if seen is not None else 0

    def clear(self, event: str, key: str = "") -> int:
        """Forget ``event`` (it recovered); returns how many occurrences were still held back."""
        seen = self._seen.pop((event, key), None)
        return int(seen[1]) if seen is not None else 0
