"""`edge calibrate plane|scale|rig`: read captures (with a progress bar), solve, save the file and its PNG."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.progress import track

from edge.errors import EdgeError
from edge.results import ResultStatus

if TYPE_CHECKING:
    from edge.config import StationConfig

T = TypeVar("T")

calibrate_app = typer.Typer(
    help="Calibrate the station: belt plane, scale, rig geometry.", no_args_is_help=True
)

CapturesArg = Annotated[list[Path], typer.Argument(help="Capture directories (edge-capture/1).")]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="Station config (default: $EDGE_CONFIG, else /etc/edge/edge.toml)."),
]
StateOpt = Annotated[
    Path | None, typer.Option("--state-dir", help="State directory (default: station.state_dir).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as one JSON object.")]


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _progress(items: Iterable[T], description: str) -> Iterator[T]:
    # On stderr, so `--json` output stays one clean object.
    yield from track(list(items), description=description, console=Console(stderr=True), transient=True)


def _setup(config: Path | None, state_dir: Path | None) -> tuple[StationConfig, Path]:
    from edge.config import load_config
    from edge.log import configure_logging
    from edge.maintenance.config import resolve_config_path

    cfg = load_config(resolve_config_path(config))
    configure_logging("warning", "json")
    return cfg, state_dir if state_dir is not None else Path(cfg.station.state_dir)


RESTART_HINT = (
    "the running station applies it only after a restart: sudo systemctl restart edge "
    "(`edge status` shows a calibration newer on disk until then)"
)


def _emit(as_json: bool, doc: dict[str, Any], lines: list[str]) -> None:
    """Print a calibration's outcome; a saved one also says that the station needs a restart (the
    controller folds calibration into its config at start only: see docs/calibration.md)."""
    if as_json:
        typer.echo(json.dumps({**doc, "restart_needed": True}))
    else:
        for line in [*lines, RESTART_HINT]:
            typer.echo(line)


@calibrate_app.command("plane")
def calibrate_plane(
    captures: CapturesArg, config: ConfigOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False
) -> None:
    """Empty-belt captures → the belt plane (for vision.belt_plane = "calibrated") and its residuals."""
    import numpy as np

    from edge.calibration.plane import belt_views, solve_plane
    from edge.calibration.report import plane_report
    from edge.calibration.store import save_calibration
    from edge.vision.capture import read_capture

    try:
        cfg, sd = _setup(config, state_dir)
        rng = np.random.default_rng(cfg.vision.seed)
        views = []
        for c in _progress(captures, "reading empty-belt captures"):
            views.extend(belt_views(read_capture(c), cfg.rig, cfg.vision, rng))
        cal = solve_plane(views, cfg.vision, rng)
        doc = {**cal.as_json(), "captures": [str(c) for c in captures]}
        path = save_calibration(sd, "plane", doc)
        png = plane_report(path.with_suffix(".png"), views, cal)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    ca, cb, cc, cd = cal.coeffs
    _emit(
        as_json,
        {**doc, "file": str(path), "report": str(png)},
        [
            f"belt plane: {ca:+.6f} x {cb:+.6f} y {cc:+.6f} z {cd:+.6f} = 0 (m)",
            f"residuals: rms {cal.rms_mm:.2f} mm, p95 {cal.p95_mm:.2f} mm, max {cal.max_mm:.2f} mm "
            f"over {cal.points} points",
            f"tilt about X {cal.tilt_about_x_deg:+.3f} deg, about Y {cal.tilt_about_y_deg:+.3f} deg",
            f"saved {path}",
            f"report {png}",
            'use it with [vision] belt_plane = "calibrated"',
        ],
    )


@calibrate_app.command("scale")
def calibrate_scale(
    captures: CapturesArg,
    reference: Annotated[
        str, typer.Option("--reference", help="The reference object measured by hand, LxWxH mm.")
    ],
    config: ConfigOpt = None,
    state_dir: StateOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Captures of a reference object → per-axis correction factors, errors before and after."""
    from edge.calibration.report import scale_report
    from edge.calibration.scale import AXES, parse_reference, solve_scale
    from edge.calibration.store import save_calibration
    from edge.config import measure_settings
    from edge.vision.capture import read_capture
    from edge.vision.config import ScaleSection
    from edge.vision.pipeline import measure_capture
    from edge.vision.roi import make_roi

    try:
        ref = parse_reference(reference)
        cfg, sd = _setup(config, state_dir)
        # Calibrate against the uncorrected pipeline, whatever scale is configured now.
        raw = cfg.model_copy(
            update={"vision": cfg.vision.model_copy(update={"scale": ScaleSection.model_validate({})})}
        )
        roi = make_roi(raw.vision)
        measured: list[tuple[str, float, float, float]] = []
        skipped: list[str] = []
        for c in _progress(captures, "measuring the reference"):
            m = measure_capture(read_capture(c), measure_settings(raw), roi)
            if m.status is ResultStatus.OK and m.dims is not None:
                measured.append((str(c), m.dims.length_mm, m.dims.width_mm, m.dims.height_mm))
            else:
                skipped.append(f"{c}: {m.status} ({m.reason.slug}: {m.message})")
        cal = solve_scale(measured, ref)
        doc = {**cal.as_json(), "skipped": skipped}
        path = save_calibration(sd, "scale", doc)
        png = scale_report(path.with_suffix(".png"), cal)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    lines = [
        f"reference {ref.length_mm:g} × {ref.width_mm:g} × {ref.height_mm:g} mm, {len(measured)} capture(s)"
    ]
    lines += [
        f"{a:6s} ×{cal.factors[a]:.5f}  RMSE {cal.before[a]['rmse_mm']:.2f} → "
        f"{cal.after[a]['rmse_mm']:.2f} mm, "
        f"bias {cal.before[a]['bias_mm']:+.2f} → {cal.after[a]['bias_mm']:+.2f} mm"
        for a in AXES
    ]
    lines += [f"skipped {s}" for s in skipped] + [f"saved {path}", f"report {png}"]
    _emit(as_json, {**doc, "file": str(path), "report": str(png)}, lines)


@calibrate_app.command("rig")
def calibrate_rig(
    captures: CapturesArg, config: ConfigOpt = None, state_dir: StateOpt = None, as_json: JsonOpt = False
) -> None:
    """Captures of a reference box → rail radius, axis height and per-angle offsets, with residuals."""
    import numpy as np

    from edge.calibration.report import rig_report
    from edge.calibration.rig import observe_capture, solve_rig
    from edge.calibration.store import save_calibration
    from edge.vision.capture import read_capture

    try:
        cfg, sd = _setup(config, state_dir)
        rng = np.random.default_rng(cfg.vision.seed)
        obs = [
            observe_capture(read_capture(c), cfg.rig, cfg.vision, rng)
            for c in _progress(captures, "registering views")
        ]
        cal = solve_rig(obs)
        doc = {
            **cal.as_json(),
            "captures_used": [str(c) for c in captures],
            "configured": {"radius_m": cfg.rig.radius_m, "axis_height_m": cfg.rig.axis_height_m},
        }
        path = save_calibration(sd, "rig", doc)
        png = rig_report(path.with_suffix(".png"), cal, cfg.rig.radius_m, cfg.rig.axis_height_m)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    res = cal.residuals
    lines = [
        f"rail radius {cal.radius_m * 1000:.1f} mm (configured {cfg.rig.radius_m * 1000:.1f}), "
        f"axis height {cal.axis_height_m * 1000:.1f} mm (configured {cfg.rig.axis_height_m * 1000:.1f})"
    ]
    lines += [
        f"angle {k:>4} deg: offset {v:+.3f} deg (sd {cal.offset_spread_deg[k]:.3f})"
        for k, v in cal.angle_offsets_deg.items()
    ]
    lines += [
        f"residuals: belt distance rms {res['belt_distance_rms_mm']:.2f} mm "
        f"(max {res['belt_distance_max_mm']:.2f}), "
        f"reference top Y rms {res['top_y_rms_mm']:.2f} mm (max {res['top_y_max_mm']:.2f}), "
        f"camera twist ≤ {res['camera_tilt_x_max_deg']:.3f} deg",
        f"saved {path}",
        f"report {png}",
    ]
    _emit(as_json, {**doc, "file": str(path), "report": str(png)}, lines)


def bench_calibration(
    as_json: JsonOpt = False,
    part: Annotated[str, typer.Option("--part", help="rig, scale or all.")] = "all",
    trials: Annotated[int, typer.Option("--trials", help="Random rigs to calibrate.", min=1, max=100)] = 5,
    seed: Annotated[int, typer.Option("--seed")] = 7,
    scale_captures: Annotated[
        int,
        typer.Option("--scale-captures", help="Captures to fit the scale on, and as many to check.", min=1),
    ] = 4,
) -> None:
    """Calibrations on simulated rigs with known errors: recovered vs injected, measurements before/after."""
    from edge.calibration.bench import bench_rig, bench_scale, format_rig
    from edge.log import configure_logging

    if part not in ("rig", "scale", "all"):
        raise _fail(f"--part {part!r}: expected rig, scale or all")
    configure_logging("error", "json")
    out: dict[str, Any] = {}
    try:
        if part in ("rig", "all"):
            out["rig"] = bench_rig(
                trials, seed, progress=lambda it: _progress(it, "calibrating simulated rigs")
            )
        if part in ("scale", "all"):
            out["scale"] = bench_scale(
                seed=seed + 4,
                fit=scale_captures,
                check=scale_captures,
                progress=lambda it: _progress(it, "scale captures"),
            )
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if as_json:
        typer.echo(json.dumps(out))
        return
    if "rig" in out:
        for line in format_rig(out["rig"]):
            typer.echo(line)
    for case in out.get("scale", {}).get("cases", []):
        typer.echo(
            f"scale, camera depth {case['depth_scale_error_pct']:+.1f} %: factors "
            + " ".join(f"{k} {v:.4f}" for k, v in case["factors"].items())
        )
        for a, before in case["check_before"].items():
            after = case["check_after"][a]
            typer.echo(
                f"  {a:6s} held-out bias {before['bias_mm']:+.2f} → {after['bias_mm']:+.2f} mm, "
                f"RMSE {before['rmse_mm']:.2f} → {after['rmse_mm']:.2f} mm, "
                f"accuracy {before['accuracy_pct']:.2f} → {after['accuracy_pct']:.2f} %"
            )


def register(app: typer.Typer, bench_app: typer.Typer | None = None) -> None:
    """Add `edge calibrate ...` to the top-level app and `edge bench calibration` to its bench group."""
    app.add_typer(calibrate_app, name="calibrate")
    if bench_app is not None:
        bench_app.command("calibration")(bench_calibration)
