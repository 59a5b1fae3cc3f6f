"""Vision commands: `edge sim-scene`, `edge measure`, `edge bench accuracy|pipeline`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import track
from rich.table import Table

from edge.errors import EdgeError

if TYPE_CHECKING:
    from edge.vision.recordings.importer import ImportResult


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _parse_angles(text: str) -> tuple[float, ...]:
    try:
        angles = tuple(float(a) for a in text.split(",") if a.strip())
    except ValueError:
        raise _fail(f"--angles {text!r}: expected comma-separated degrees, e.g. -60,0,60") from None
    if not angles or any(not -90.0 <= a <= 90.0 for a in angles) or len(set(angles)) != len(angles):
        raise _fail(f"--angles {text!r}: need distinct angles within -90..90 deg")
    return angles


_LengthOpt = Annotated[float | None, typer.Option("--length", help="Bag length, mm.", min=50, max=2000)]
_HeightOpt = Annotated[float | None, typer.Option("--height", help="Bag height, mm.", min=20, max=1000)]
_YawOpt = Annotated[
    float | None, typer.Option("--yaw", help="Yaw of the length axis from X, deg.", min=-180, max=180)
]
_OffsetXOpt = Annotated[
    float | None, typer.Option("--offset-x", help="Offset along X, mm.", min=-1000, max=1000)
]
_OffsetYOpt = Annotated[
    float | None, typer.Option("--offset-y", help="Offset along Y, mm.", min=-1000, max=1000)
]
_RadiusOpt = Annotated[float | None, typer.Option("--radius", help="Rail radius, m.", min=0.25, max=3.0)]
_AxisHeightOpt = Annotated[
    float | None, typer.Option("--axis-height", help="Rail axis height, m.", min=-0.5, max=2.0)
]
_AnglesOpt = Annotated[str, typer.Option("--angles", help="Shooting layout, comma-separated degrees.")]
_CountOpt = Annotated[
    int, typer.Option("--count", help="Random bags besides the paper's 21.", min=0, max=1000)
]
_BandsOpt = Annotated[
    int,
    typer.Option(
        "--bands", help="Bags per rail-radius band (0.5-0.75, 0.75-1.0, 1.0-1.2 m).", min=0, max=500
    ),
]
_CutOpt = Annotated[int, typer.Option("--cut", help="Cut-off bags that must be rejected.", min=0, max=200)]
_RealOpt = Annotated[
    Path | None,
    typer.Option("--real", help="Directory of real clouds with clouds.json (default: the repository's)."),
]


def sim_scene(
    out: Annotated[Path, typer.Option("--out", help="Directory to write the capture into.")],
    length: _LengthOpt = None,
    width: Annotated[float | None, typer.Option("--width", help="Bag width, mm.", min=50, max=2000)] = None,
    height: _HeightOpt = None,
    yaw: _YawOpt = None,
    offset_x: _OffsetXOpt = None,
    offset_y: _OffsetYOpt = None,
    radius: _RadiusOpt = None,
    axis_height: _AxisHeightOpt = None,
    seed: Annotated[int, typer.Option("--seed", help="Random seed (scene and sensor noise).")] = 0,
    cut: Annotated[bool, typer.Option("--cut", help="Put the bag partly out of the top view.")] = False,
) -> None:
    """Render a realistic simulated capture (edge-capture/1) with its truth.json."""
    import numpy as np

    from edge.vision.sim import random_bag, random_scene, scene_truth, shape_for, write_scene

    rng = np.random.default_rng(seed)
    sizes = (length, width, height)
    if any(s is not None for s in sizes) and not all(s is not None for s in sizes):
        raise _fail("--length, --width and --height go together (or leave all three out for a random bag)")
    if cut:
        placed = [n for n, v in (("--length", length), ("--yaw", yaw), ("--offset-x", offset_x),
                                 ("--offset-y", offset_y)) if v is not None]  # fmt: skip
        if placed:
            raise _fail(f"--cut places a random bag off the station; leave out {', '.join(placed)}")
        spec = random_scene(rng, cut=True)
    else:
        bag = shape_for(length, width, height, rng) if length and width and height else random_bag(rng)
        bag = replace(
            bag,
            yaw_deg=float(rng.uniform(-90, 90)) if yaw is None else yaw,
            offset_x_mm=float(rng.uniform(-50, 50)) if offset_x is None else offset_x,
            offset_y_mm=float(rng.uniform(-30, 30)) if offset_y is None else offset_y,
        )
        spec = random_scene(rng, cut=False, bag=bag)
    if radius is not None:
        spec = replace(spec, radius_m=radius)
    if axis_height is not None:
        spec = replace(spec, axis_height_m=axis_height)
    try:
        d = write_scene(out, spec, seed)
    except (OSError, EdgeError) as exc:
        raise _fail(f"{out}: cannot write the capture ({exc})") from None
    t = scene_truth(spec)
    typer.echo(
        f"{d}: L {t['length_mm']:.1f} × W {t['width_mm']:.1f} × H {t['height_mm']:.1f} mm, "
        f"yaw {t['yaw_deg']:+.1f} deg, rail R {spec.radius_m:.3f} m, axis {spec.axis_height_m:.3f} m"
    )


def _print_measurements(rows: list[dict[str, Any]]) -> None:
    """`edge measure`'s table: one row per capture, its sizes or why not."""
    table = Table(title="edge measure")
    for col in ("capture", "status", "L mm", "W mm", "H mm", "V l", "yaw°", "reason", "ms"):
        table.add_column(col)
    for r in rows:
        ok = r["status"] == "ok"
        table.add_row(
            r["capture"],
            r["status"],
            *(
                [
                    f"{r['length_mm']:.1f}",
                    f"{r['width_mm']:.1f}",
                    f"{r['height_mm']:.1f}",
                    f"{r['volume_l']:.2f}",
                    f"{r['yaw_deg']:+.1f}",
                    "",
                ]
                if ok
                else ["", "", "", "", "", f"{r['reason']['code']}: {r['reason']['message']}"]
            ),
            f"{r['timings_ms'].get('total', 0):.0f}",
        )
    Console().print(table)


def measure(
    captures: Annotated[list[Path], typer.Argument(help="Capture directories (edge-capture/1).")],
    config: Annotated[Path | None, typer.Option("--config", help="Station config (TOML).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per capture per line.")] = False,
    mesh: Annotated[
        Path | None, typer.Option("--mesh", help="Write the α-shape mesh (PLY) of the first ok capture.")
    ] = None,
    snapshot: Annotated[
        Path | None, typer.Option("--snapshot", help="Write a check-at-a-glance PNG (first capture).")
    ] = None,
) -> None:
    """Measure captures: length, width, height, volume and yaw, or why not (exit status 2 if a
    capture cannot be read or an output cannot be written)."""
    from edge.config import apply_calibration, load_config, measure_settings
    from edge.log import configure_logging
    from edge.results import ReasonCode, ResultStatus
    from edge.vision.capture import CaptureManifest, open_capture
    from edge.vision.measurement import Measurement
    from edge.vision.pipeline import measure_manifest
    from edge.vision.roi import make_roi
    from edge.vision.snapshot import write_mesh, write_snapshot

    try:
        cfg = apply_calibration(load_config(config))
        configure_logging(cfg.logging.level if cfg.logging.level != "info" else "warning", "json")
        roi = make_roi(cfg.vision)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    settings = measure_settings(cfg)
    rows: list[dict[str, Any]] = []
    mesh_done = snap_done = False
    unreadable = 0  # captures that could not be read, or outputs not written: exit status 2
    for c in captures:
        manifest: CaptureManifest | None = None
        try:
            manifest = open_capture(c)  # checked against its limits; its frames decoded one at a time
            m = measure_manifest(manifest, settings, roi)
        except EdgeError as exc:
            typer.echo(f"error: {exc}", err=True)
            unreadable += 1
            manifest = None
            m = Measurement(str(c), ResultStatus.FAILED, reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        m.capture = str(c)
        out = m.as_json()
        try:
            if snapshot is not None and not snap_done and manifest is not None:
                write_snapshot(snapshot, manifest.load(), m, roi, cfg.rig)
                snap_done = True
            if mesh is not None and not mesh_done and m.status is ResultStatus.OK:
                out["mesh"] = write_mesh(mesh, m, cfg.vision.alpha)
                mesh_done = True
        except EdgeError as exc:
            typer.echo(f"error: {exc}", err=True)
            unreadable += 1
        rows.append(out)
        if as_json:
            typer.echo(json.dumps(out))
    if not as_json:
        _print_measurements(rows)
    if unreadable:
        raise typer.Exit(2)


def bench_accuracy_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    angles: _AnglesOpt = "-60,0,60",
    count: _CountOpt = 40,
    bands: _BandsOpt = 30,
    cut: _CutOpt = 8,
    seed: Annotated[int, typer.Option("--seed")] = 2024,
    real: _RealOpt = None,
    no_real: Annotated[bool, typer.Option("--no-real", help="Skip the real clouds.")] = False,
    config: Annotated[Path | None, typer.Option("--config", help="Station config (TOML).")] = None,
) -> None:
    """Accuracy on simulated bags beside the paper's figures (Table 4), per orientation, per range band
    and per evidence kind; how well the uncertainty is calibrated; and the real clouds."""
    from edge.config import load_config
    from edge.log import configure_logging
    from edge.machine import describe_machine, machine_info
    from edge.vision.bench import bench_accuracy
    from edge.vision.bench_real import REALDATA_DIR, bench_real
    from edge.vision.bench_report import print_accuracy

    layout = _parse_angles(angles)
    try:
        cfg = load_config(config)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    configure_logging("error", "json")
    machine = machine_info()
    summary = bench_accuracy(
        layout,
        count,
        cut,
        seed,
        cfg,
        progress=None if as_json else (lambda it: track(list(it), description="measuring")),
        band_count=bands,
    )
    root = real or REALDATA_DIR
    if not no_real:
        if (root / "clouds.json").is_file():
            try:
                summary["real"] = bench_real(root, cfg)
            except EdgeError as exc:
                raise _fail(str(exc)) from None
        elif real is not None:
            raise _fail(f"--real {real}: no clouds.json in it")
    summary["machine"] = machine
    if as_json:
        typer.echo(json.dumps(summary))
        return
    console = Console()
    print_accuracy(console, summary, layout)
    console.print(f"machine: {describe_machine(machine)}")


def bench_pipeline_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    runs: Annotated[int, typer.Option("--runs", min=1, max=1000)] = 15,
    config: Annotated[Path | None, typer.Option("--config", help="Station config (TOML).")] = None,
    in_process: Annotated[
        bool,
        typer.Option(
            "--in-process",
            help="Measure in this process, its library threads unbounded, not as the worker "
            "(nor through its calls: no heap trim or warming).",
        ),
    ] = False,
) -> None:
    """Median milliseconds per stage and in total for one three-view capture, measured in a process
    set up as the station's measurement worker (its threads bounded by `cycle.worker_threads`),
    through the worker's own calls (its heap trimmed after each capture and warmed before the next)."""
    from edge.config import load_config
    from edge.log import configure_logging
    from edge.machine import describe_machine, machine_info
    from edge.vision.bench_pipeline import bench_pipeline, bench_pipeline_as_worker

    try:
        cfg = load_config(config)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    configure_logging("error", "json")
    machine = machine_info()
    res = bench_pipeline(runs, cfg=cfg) if in_process else bench_pipeline_as_worker(runs, cfg=cfg)
    res["machine"] = machine
    if as_json:
        typer.echo(json.dumps(res))
        return
    table = Table(
        title=f"pipeline, {res['runs']} runs of a {res['frames']}-view capture",
        caption=describe_machine(machine),
    )
    table.add_column("stage")
    table.add_column("median ms")
    for k, v in res.items():
        if k.startswith("median_ms_"):
            table.add_row(k.removeprefix("median_ms_"), f"{v:.1f}")
    Console().print(table)


_SourcesArg = Annotated[
    list[Path],
    typer.Argument(
        help="Recordings, one view each: .ply/.pcd point clouds, .png uint16 depth (with --intrinsics), "
        ".db3/.bag RealSense recordings."
    ),
]
_ImportOut = Annotated[
    Path, typer.Option("--out", help="Directory to write the capture into (edge-capture/1).")
]
_FloorOpt = Annotated[
    Path | None,
    typer.Option(
        "--floor", help="A recording of the empty floor (belt) from the same camera: places the view."
    ),
]
_IntrinsicsOpt = Annotated[
    Path | None,
    typer.Option("--intrinsics", help="JSON: width, height, fx, fy, cx (ppx), cy (ppy)[, depth_scale]."),
]
_AxesOpt = Annotated[
    str, typer.Option("--axes", help="A cloud's camera axes: auto, opencv (z forward) or opengl (z back).")
]
_DepthScaleOpt = Annotated[
    float | None,
    typer.Option("--depth-scale", help="Metres per unit of a depth PNG (default 0.001).", min=1e-7),
]
_FramesOpt = Annotated[
    int, typer.Option("--frames", help="RealSense: per-pixel median of this many frames.", min=1, max=300)
]
_PoseOpt = Annotated[
    Path | None, typer.Option("--pose", help="JSON: a 4×4 camera_to_world matrix, or a list, one per view.")
]
_ImportAnglesOpt = Annotated[
    str | None,
    typer.Option(
        "--angles", help="Rail angles of the views, e.g. -60,0,60: measured with the station rig config."
    ),
]
_CentreOpt = Annotated[
    str,
    typer.Option(
        "--centre",
        help=(
            "Where a floor-placed view's station centre goes: object (the largest object in view), "
            "nearest (the object nearest the view's middle) or axis (where the optical axis meets "
            "the floor)."
        ),
    ),
]


def capture_import(
    sources: _SourcesArg,
    out: _ImportOut,
    floor: _FloorOpt = None,
    intrinsics: _IntrinsicsOpt = None,
    axes: _AxesOpt = "auto",
    depth_scale: _DepthScaleOpt = None,
    frames: _FramesOpt = 15,
    pose: _PoseOpt = None,
    angles: _ImportAnglesOpt = None,
    centre: _CentreOpt = "object",
    as_json: Annotated[bool, typer.Option("--json", help="Print what was written as JSON.")] = False,
) -> None:
    """Import real recordings as a capture `edge measure` and the replay camera read."""
    from edge.log import configure_logging
    from edge.vision.recordings.base import ReadOptions, read_intrinsics_json
    from edge.vision.recordings.importer import ImportRequest, import_capture, read_poses_json

    configure_logging("warning", "json")
    if axes not in ("auto", "opencv", "opengl"):
        raise _fail(f"--axes {axes!r}: expected auto, opencv or opengl")
    if centre not in ("object", "nearest", "axis"):
        raise _fail(f"--centre {centre!r}: expected object, nearest or axis")
    if pose is not None and angles is not None:
        raise _fail("--pose and --angles both place the views; give one")
    try:
        intr, file_scale = read_intrinsics_json(intrinsics) if intrinsics is not None else (None, None)
        options = ReadOptions(
            intrinsics=intr,
            axes=axes,  # type: ignore[arg-type]
            depth_scale=depth_scale if depth_scale is not None else file_scale,
            frames=frames,
        )
        req = ImportRequest(
            sources=list(sources),
            out=out,
            options=options,
            floor=floor,
            poses=read_poses_json(pose) if pose is not None else None,
            angles_deg=list(_parse_angles(angles)) if angles is not None else None,
            centre=centre,  # type: ignore[arg-type]
        )
        result = import_capture(req)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    _print_import(result, as_json)


def _print_import(result: ImportResult, as_json: bool) -> None:
    cap = result.capture
    i = cap.intrinsics
    summary = {
        "capture": str(result.directory),
        "frames": [{"angle_deg": f.angle_deg, "depth": f.name} for f in cap.frames],
        "intrinsics": i.as_dict(),
        **{k: v for k, v in cap.extra.items() if k != "imported"},
        **result.provenance,
    }
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(
        f"{result.directory}: {len(cap.frames)} view(s) at "
        f"{', '.join(f'{f.angle_deg:g}' for f in cap.frames)} deg, {i.width}×{i.height} px, fx {i.fx:g}"
    )
    typer.echo(f"  pose: {result.provenance['pose']}")
    for key in ("station_centre", "floor_rms_mm", "camera_height_m"):
        if key in result.provenance:
            typer.echo(f"  {key.replace('_', ' ')}: {result.provenance[key]}")
    if "depth_noise_mm_at_1m" in cap.extra:
        typer.echo(f"  depth noise read off the floor: {cap.extra['depth_noise_mm_at_1m']} mm at 1 m")
    typer.echo(f"measure it with: edge measure {result.directory}")


def register(app: typer.Typer, bench_app: typer.Typer, capture_app: typer.Typer) -> None:
    """Add the vision commands to the top-level app, its `bench` group and its `capture` group."""
    app.command("sim-scene")(sim_scene)
    capture_app.command("import")(capture_import)
    app.command("measure")(measure)
    bench_app.command("accuracy")(bench_accuracy_cmd)
    bench_app.command("pipeline")(bench_pipeline_cmd)
