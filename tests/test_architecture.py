"""The package's shape: subsystems take their own config sections, and no modules import each other.

Read from the source with `ast`, so a lazy import inside a function (the usual way to dodge a
circle) counts like one at the top of the module.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import edge

EDGE = Path(edge.__file__).parent

#: The rooms; each one's CLI and bench are doors (CLI commands) and may know `StationConfig`.
SUBSYSTEMS = ("vision", "fieldbus", "gpio", "motion", "safety", "calibration", "maintenance", "fleet")
DOORS = ("cli.py", "bench.py", "bench_real.py", "bench_pipeline.py")

#: Circles another change of issue 14 removes; that change deletes its entry here.
KNOWN_CYCLES: dict[frozenset[str], str] = {}  # none: a cycle a change cannot avoid is listed here, with why


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the edge module it imports (the longest dotted prefix that is one)
    names: tuple[str, ...]  # the names taken from it (``from m import a, b``); empty for ``import m``
    line: int


def _modules() -> dict[str, Path]:
    out = {}
    for path in EDGE.rglob("*.py"):
        parts = list(path.relative_to(EDGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _known(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> Iterator[Import]:
    """Every import of an edge module anywhere in ``path``: top level, functions, TYPE_CHECKING."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (target := _known(alias.name)) is not None and alias.name.startswith("edge"):
                    yield Import(module, target, (), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, *([base] if base else [])])
            if not base.startswith("edge"):
                continue
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                if submodule in MODULES:  # ``from edge.vision import config``: the module itself
                    yield Import(module, submodule, (), node.lineno)
                elif (target := _known(base)) is not None:
                    yield Import(module, target, (alias.name,), node.lineno)


IMPORTS = [imp for module, path in MODULES.items() for imp in _imports(module, path)]


def _is_subsystem(module: str) -> bool:
    parts = module.split(".")
    return len(parts) > 2 and parts[1] in SUBSYSTEMS and f"{parts[-1]}.py" not in DOORS


def test_no_subsystem_imports_the_station_config() -> None:
    offenders = [
        f"{imp.module} (line {imp.line})"
        for imp in IMPORTS
        if _is_subsystem(imp.module)
        and imp.target == "edge.config"
        and ("StationConfig" in imp.names or not imp.names)
    ]
    assert offenders == [], (
        "a subsystem takes the sections it reads, not StationConfig (build a settings bundle in "
        f"edge/config.py): {', '.join(offenders)}"
    )


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for imp in IMPORTS:
        if imp.target != imp.module:
            graph[imp.module].add(imp.target)
    cycles = _cycles(graph)
    new = [
        " ↔ ".join(sorted(c))
        + ": "
        + "; ".join(
            sorted(
                {
                    f"{imp.module} imports {imp.target} (line {imp.line})"
                    for imp in IMPORTS
                    if imp.module in c and imp.target in c and imp.target != imp.module
                }
            )
        )
        for c in cycles
        if c not in KNOWN_CYCLES
    ]
    assert new == [], "import cycles in edge/:\n" + "\n".join(new)
    gone = [" ↔ ".join(sorted(c)) for c in KNOWN_CYCLES if c not in cycles]
    assert gone == [], f"no longer a cycle, delete it from KNOWN_CYCLES: {', '.join(gone)}"


def test_no_asyncio_wait_for() -> None:
    """Python 3.11's `asyncio.wait_for` returns normally when its awaitable finishes as the caller is
    cancelled, so the cancellation is lost: a demo's Sparkplug task once waited for ever that way.
    `asyncio.timeout` keeps the cancellation; the package uses it everywhere."""
    found = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Attribute)
                and node.attr == "wait_for"
                and isinstance(node.value, ast.Name)
                and node.value.id == "asyncio"
            ):
                found.append(f"{module}:{node.lineno}")
    assert found == [], f"asyncio.wait_for in {found}; use `async with asyncio.timeout(...)`"
