"""Vision commands: `edge sim-scene`, `edge measure`, `edge bench accuracy|pipeline`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import track
from rich.table import Table

from edge.errors import EdgeError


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


def sim_scene(
    out: Annotated[Path, typer.Option("--out", help="Directory to write the capture into.")],
    length: Annotated[
        float | None, typer.Option("--length", help="Bag length, mm.", min=50, max=2000)
    ] = None,
    width: Annotated[float | None, typer.Option("--width", help="Bag width, mm.", min=50, max=2000)] = None,
    height: Annotated[
        float | None, typer.Option("--height", help="Bag height, mm.", min=20, max=1000)
    ] = None,
    yaw: Annotated[
        float | None, typer.Option("--yaw", help="Yaw of the length axis from X, deg.", min=-180, max=180)
    ] = None,
    offset_x: Annotated[
        float | None, typer.Option("--offset-x", help="Offset along X, mm.", min=-1000, max=1000)
    ] = None,
    offset_y: Annotated[
        float | None, typer.Option("--offset-y", help="Offset along Y, mm.", min=-1000, max=1000)
    ] = None,
    radius: Annotated[
        float | None, typer.Option("--radius", help="Rail radius, m.", min=0.25, max=3.0)
    ] = None,
    axis_height: Annotated[
        float | None, typer.Option("--axis-height", help="Rail axis height, m.", min=-0.5, max=2.0)
    ] = None,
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
    """Measure captures: length, width, height, volume and yaw, or why not."""
    from edge.config import apply_calibration, load_config, measure_settings
    from edge.log import configure_logging
    from edge.results import ReasonCode, ResultStatus
    from edge.vision.capture import Capture, read_capture
    from edge.vision.measurement import Measurement
    from edge.vision.pipeline import measure_capture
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
    for c in captures:
        cap: Capture | None = None
        try:
            cap = read_capture(c)
        except EdgeError as exc:
            m = Measurement(str(c), ResultStatus.FAILED, reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        else:
            m = measure_capture(cap, settings, roi)
        m.capture = str(c)
        out = m.as_json()
        try:
            if snapshot is not None and not snap_done and cap is not None:
                write_snapshot(snapshot, cap, m, roi, cfg.rig)
                snap_done = True
            if mesh is not None and not mesh_done and m.status is ResultStatus.OK:
                out["mesh"] = write_mesh(mesh, m, cfg.vision.alpha)
                mesh_done = True
        except EdgeError as exc:
            typer.echo(f"error: {exc}", err=True)
        rows.append(out)
        if as_json:
            typer.echo(json.dumps(out))
    if not as_json:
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


def bench_accuracy_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    angles: Annotated[
        str, typer.Option("--angles", help="Shooting layout, comma-separated degrees.")
    ] = "-60,0,60",
    count: Annotated[
        int, typer.Option("--count", help="Random bags besides the paper's 21.", min=0, max=1000)
    ] = 40,
    bands: Annotated[
        int,
        typer.Option(
            "--bands", help="Bags per rail-radius band (0.5-0.75, 0.75-1.0, 1.0-1.2 m).", min=0, max=500
        ),
    ] = 30,
    cut: Annotated[
        int, typer.Option("--cut", help="Cut-off bags that must be rejected.", min=0, max=200)
    ] = 8,
    seed: Annotated[int, typer.Option("--seed")] = 2024,
    real: Annotated[
        Path | None,
        typer.Option("--real", help="Directory of real clouds with clouds.json (default: the repository's)."),
    ] = None,
    no_real: Annotated[bool, typer.Option("--no-real", help="Skip the real clouds.")] = False,
    config: Annotated[Path | None, typer.Option("--config", help="Station config (TOML).")] = None,
) -> None:
    """Accuracy on simulated bags beside the paper's figures (Table 4), per orientation, per range band
    and per evidence kind; how well the uncertainty is calibrated; and the real clouds."""
    from edge.config import load_config
    from edge.log import configure_logging
    from edge.vision.bench import PAPER, REALDATA_DIR, TARGET, bench_accuracy, bench_real, format_accuracy

    layout = _parse_angles(angles)
    try:
        cfg = load_config(config)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    configure_logging("error", "json")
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
    if as_json:
        typer.echo(json.dumps(summary))
        return
    con = Console()
    table = Table(title=f"accuracy, angles {','.join(f'{a:g}' for a in layout)} (bags published ok)")
    for col in (
        "group",
        "dim",
        "n",
        "acc %",
        "RMSE mm",
        "max mm",
        "bias mm",
        "R²",
        "paper acc %",
        "paper RMSE",
    ):
        table.add_column(col)
    for row in format_accuracy(summary):
        table.add_row(*row)
    con.print(table)
    cal = Table(title="uncertainty: residuals within 1σ / 2σ (every bag measured; published ok)")
    for col in ("dim", "n", "within 1σ", "within 2σ", "median σ mm", "published: 1σ", "2σ"):
        cal.add_column(col)
    for d, c in summary["calibration"].items():
        p = summary["calibration_published"][d]
        if c.get("n"):
            cal.add_row(
                d, str(c["n"]), f"{100 * c['within_1_sigma']:.0f} %", f"{100 * c['within_2_sigma']:.0f} %",
                f"{c['median_sigma_mm']:.2f}",
                f"{100 * p['within_1_sigma']:.0f} %" if p.get("n") else "",
                f"{100 * p['within_2_sigma']:.0f} %" if p.get("n") else "",
            )  # fmt: skip
    con.print(cal)
    gate = Table(title="[vision] max_uncertainty_mm: what each limit would publish from these bags")
    for col in ("limit mm", "published", "yield", "L RMSE / max mm", "W RMSE / max mm", "H RMSE / max mm"):
        gate.add_column(col)
    for g in summary["gate_sweep"]:
        gate.add_row(
            "none" if g["max_uncertainty_mm"] is None else f"{g['max_uncertainty_mm']:g}",
            str(g["published"]),
            f"{100 * g['yield']:.0f} %",
            *(
                f"{g[d]['rmse_mm']:.2f} / {g[d]['max_residual_mm']:.2f}" if g[d] else "-"
                for d in ("length", "width", "height")
            ),
        )
    con.print(gate)
    con.print(
        f"measurable {summary['measured_ok']}/{summary['measurable']} published ok "
        f"({100 * summary['yield']:.0f} %), {len(summary['low_confidence'])} rejected as low_confidence; "
        f"wrongly rejected: {summary['wrongly_rejected'] or 'none'}; cut-off rejected "
        f"{summary['cut_off_rejected']}/{summary['cut_off']}; "
        f"median {summary['median_ms_total']:.0f} ms per capture"
    )
    w1 = TARGET["within_1_sigma"]
    con.print(
        f"target per band: accuracy ≥ {TARGET['accuracy_pct']} %, "
        f"RMSE ≤ {TARGET['rmse_mm']['length']:g} mm, "
        f"max ≤ {'/'.join(f'{v:g}' for v in TARGET['max_residual_mm'].values())} mm; uncertainty "
        f"{100 * w1[0]:.0f}-{100 * w1[1]:.0f} % within 1σ, "
        f"≥ {100 * TARGET['within_2_sigma']:.0f} % within 2σ → "
        f"{'MET' if summary['meets_target'] else 'NOT MET'} "
        f"(bands {summary['bands_meet_target']}, calibration {summary['calibration_meets_target']}); "
        f"paper max residual {PAPER['max_residual_mm']}"
    )
    real_summary = summary.get("real")
    if real_summary:
        rt = Table(title=f"real clouds ({real_summary['root']}), configured {real_summary['station_config']}")
        for col in (
            "cloud",
            "whole",
            "status",
            "L mm (ref)",
            "W mm (ref)",
            "H mm (ref)",
            "dev L/W %, H mm",
            "±σ mm",
            "default config",
        ):
            rt.add_column(col)
        for r in real_summary["rows"]:
            c, ref = r["configured"], r["reference"]
            if c["status"] == "ok":
                cells = [f"{c[f'{d}_mm']:.1f} ({ref[f'{d}_mm']:.1f})" for d in ("length", "width", "height")]
                dev = c["deviation"]
                devs = f"{dev['length_pct']:+.1f} / {dev['width_pct']:+.1f}, {dev['height_mm']:+.1f}"
            else:
                cells = ["", "", ""]
                devs = f"{c['reason']}: {c.get('message', '')}"[:60]
            sig = "/".join(f"{v:.1f}" for v in c.get("uncertainty_mm", {}).values())
            default = r["default"]["status"] + (
                f" {r['default']['reason']}" if r["default"]["reason"] else ""
            )
            rt.add_row(r["name"], "yes" if r["whole"] else "no", c["status"], *cells, devs, sig, default)
        con.print(rt)
        con.print(
            f"real clouds: {real_summary['whole_measured']}/{real_summary['whole']} whole boxes measured, "
            f"{real_summary['not_whole_rejected']}/{real_summary['not_whole']} cut rejected, "
            f"wrong ok results: {real_summary['wrong_ok']}"
        )


def bench_pipeline_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    runs: Annotated[int, typer.Option("--runs", min=1, max=1000)] = 15,
    config: Annotated[Path | None, typer.Option("--config", help="Station config (TOML).")] = None,
) -> None:
    """Median milliseconds per stage and in total for one three-view capture."""
    from edge.config import load_config
    from edge.log import configure_logging
    from edge.vision.bench import bench_pipeline

    try:
        cfg = load_config(config)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    configure_logging("error", "json")
    res = bench_pipeline(runs, cfg=cfg)
    if as_json:
        typer.echo(json.dumps(res))
        return
    table = Table(title=f"pipeline, {res['runs']} runs of a {res['frames']}-view capture")
    table.add_column("stage")
    table.add_column("median ms")
    for k, v in res.items():
        if k.startswith("median_ms_"):
            table.add_row(k.removeprefix("median_ms_"), f"{v:.1f}")
    Console().print(table)


def capture_import(
    sources: Annotated[
        list[Path],
        typer.Argument(
            help="Recordings, one view each: .ply/.pcd point clouds, .png uint16 depth (with --intrinsics), "
            ".db3/.bag RealSense recordings."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Directory to write the capture into (edge-capture/1).")],
    floor: Annotated[
        Path | None,
        typer.Option(
            "--floor", help="A recording of the empty floor (belt) from the same camera: places the view."
        ),
    ] = None,
    intrinsics: Annotated[
        Path | None,
        typer.Option("--intrinsics", help="JSON: width, height, fx, fy, cx (ppx), cy (ppy)[, depth_scale]."),
    ] = None,
    axes: Annotated[
        str,
        typer.Option("--axes", help="A cloud's camera axes: auto, opencv (z forward) or opengl (z back)."),
    ] = "auto",
    depth_scale: Annotated[
        float | None,
        typer.Option("--depth-scale", help="Metres per unit of a depth PNG (default 0.001).", min=1e-7),
    ] = None,
    frames: Annotated[
        int, typer.Option("--frames", help="RealSense: per-pixel median of this many frames.", min=1, max=300)
    ] = 15,
    pose: Annotated[
        Path | None,
        typer.Option("--pose", help="JSON: a 4×4 camera_to_world matrix, or a list, one per view."),
    ] = None,
    angles: Annotated[
        str | None,
        typer.Option(
            "--angles", help="Rail angles of the views, e.g. -60,0,60: measured with the station rig config."
        ),
    ] = None,
    centre: Annotated[
        str,
        typer.Option(
            "--centre",
            help=(
                "Where a floor-placed view's station centre goes: object (the largest object in view), "
                "nearest (the object nearest the view's middle) or axis (where the optical axis meets "
                "the floor)."
            ),
        ),
    ] = "object",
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
