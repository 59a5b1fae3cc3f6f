"""Detector commands: `edge train detector|dataset`, `edge detect`, `edge bench detector`."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer

from edge.errors import EdgeError
from edge.log import configure_logging
from edge.vision.detector.decode import Detection
from edge.vision.detector.infer import DetectorROI
from edge.vision.render import colorize_depth

BOX_COLOURS_BGR = {"bag": (255, 255, 255), "bag_partial": (0, 0, 255)}


def _fail(message: str, code: int = 2) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


GraphOption = Annotated[
    str,
    typer.Option(
        "--graph",
        help="Which graph of the model: auto (nchwc on x86-64 with AVX-512 when present), plain or nchwc.",
    ),
]


def _load_detector(
    model: Path | None, threads: int, score_threshold: float = 0.3, graph: str = "auto"
) -> DetectorROI:
    try:
        return DetectorROI(model, threads=threads, score_threshold=score_threshold, graph=graph)
    except EdgeError as exc:
        raise _fail(str(exc)) from None


_OutOpt = Annotated[
    Path, typer.Option("--out", help="Directory for the dataset, checkpoint, ONNX and model card.")
]
_DatasetOpt = Annotated[
    Path | None,
    typer.Option("--dataset", help="Train on this YOLO dataset root instead of rendering one."),
]
_MaxMinutesOpt = Annotated[
    float | None,
    typer.Option("--max-minutes", help="Time budget: the schedule anneals and training stops within it."),
]
_InitOpt = Annotated[
    Path | None, typer.Option("--init", help="Start from this checkpoint's weights and anchors.")
]
_InitOnnxOpt = Annotated[
    Path | None,
    typer.Option(
        "--init-onnx",
        help="Start from this plain ONNX export's weights and anchors (e.g. the shipped model).",
    ),
]
_HflipOpt = Annotated[
    float,
    typer.Option(
        "--hflip", help="Probability of a horizontal flip per image (0: the sensor is not symmetric)."
    ),
]
_PatienceOpt = Annotated[
    int | None,
    typer.Option("--patience", help="Stop after this many epochs without a better validation mAP."),
]
_SnapshotOpt = Annotated[
    Path | None, typer.Option("--snapshot", help="Write the renders with their boxes to this PNG.")
]
_ModelOpt = Annotated[Path | None, typer.Option("--model", help="ONNX model (default: the shipped one).")]
_SeedOpt = Annotated[int, typer.Option("--seed", help="Held-out scene seed (never used by training).")]
_CheckpointOpt = Annotated[
    Path | None, typer.Option("--checkpoint", help="Trained torch checkpoint for the torch timing.")
]
_ArtefactsOpt = Annotated[
    float,
    typer.Option(
        "--artefacts",
        help="Fraction of held-out scenes with real stereo artefacts (1: every standard scene).",
    ),
]
_WideOpt = Annotated[
    float, typer.Option("--wide", help="Fraction of held-out scenes seen by a 16:9 camera (letterboxed).")
]


def train_detector_cmd(
    out: _OutOpt = Path("out/detector"),
    images: Annotated[int, typer.Option("--images", help="Training images to render.")] = 3200,
    val_images: Annotated[int, typer.Option("--val-images", help="Validation images to render.")] = 300,
    epochs: Annotated[int, typer.Option("--epochs", help="Passes over the training images.")] = 16,
    seed: Annotated[int, typer.Option("--seed", help="Seed for scenes, weights and batches.")] = 0,
    dataset: _DatasetOpt = None,
    threads: Annotated[int, typer.Option("--threads", help="torch CPU threads.")] = 2,
    batch: Annotated[int, typer.Option("--batch", help="Batch size.")] = 32,
    max_minutes: _MaxMinutesOpt = None,
    init: _InitOpt = None,
    init_onnx: _InitOnnxOpt = None,
    lr: Annotated[float, typer.Option("--lr", help="Peak learning rate (AdamW).")] = 3e-3,
    hflip: _HflipOpt = 0.0,
    patience: _PatienceOpt = None,
) -> None:
    """Train the bag detector on CPU (needs the `train` extra: torch, onnx)."""
    configure_logging("info")  # progress per epoch, on stderr
    if importlib.util.find_spec("torch") is None or importlib.util.find_spec("onnx") is None:
        raise _fail("training needs torch and onnx: pip install 'edge-bagdim[train]'")
    from edge.vision.detector.train import TrainConfig, train_detector

    cfg = TrainConfig(
        out_dir=str(out),
        images=images,
        val_images=val_images,
        epochs=epochs,
        seed=seed,
        dataset=str(dataset) if dataset is not None else None,
        threads=threads,
        batch_size=batch,
        init_checkpoint=str(init) if init is not None else None,
        init_onnx=str(init_onnx) if init_onnx is not None else None,
        lr=lr,
        hflip=hflip,
        patience=patience,
    )
    try:
        result = train_detector(cfg, deadline_s=max_minutes * 60.0 if max_minutes is not None else None)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    typer.echo(
        f"val mAP@0.5 {result.val_map50:.4f} (epoch {result.best_epoch} of {result.epochs_run}), "
        f"{result.train_seconds / 60:.1f} min\n"
        f"model: {result.onnx_path}\ncard: {result.model_card}\ncheckpoint: {result.checkpoint}"
    )


def train_export_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by `edge train detector`.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Directory for the two ONNX graphs (default: beside it).")
    ] = None,
) -> None:
    """Export a trained checkpoint again: the plain ONNX graph and its NCHWc graph, both checked
    against the torch model. Needs the train extra."""
    configure_logging("warning")
    if importlib.util.find_spec("torch") is None or importlib.util.find_spec("onnx") is None:
        raise _fail("exporting needs torch and onnx: pip install '.[train]'")
    from edge.vision.detector.export import export_checkpoint
    from edge.vision.detector.infer import nchwc_path

    try:
        path = export_checkpoint(checkpoint, out)
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    typer.echo(f"model: {path}\nnchwc graph: {nchwc_path(path)}")


def train_dataset_cmd(
    out: Annotated[Path, typer.Option("--out", help="Dataset root (YOLO layout); created or added to.")],
    images: Annotated[int, typer.Option("--images", help="Views to render.")] = 3200,
    seed: Annotated[int, typer.Option("--seed", help="Scene seed; another seed gives other scenes.")] = 0,
    split: Annotated[str, typer.Option("--split", help="train or val.")] = "train",
    artefacts: Annotated[
        float,
        typer.Option(
            "--artefacts", help="Fraction of scenes with real stereo artefacts (holes, streaks...)."
        ),
    ] = 0.0,
    wide: Annotated[
        float, typer.Option("--wide", help="Fraction of scenes seen by a 16:9 camera (848×480, 424×240).")
    ] = 0.0,
) -> None:
    """Render labelled views from the simulated station into a dataset (no torch needed).

    Adds to an existing root, so more seeds mean more data: `edge train detector --dataset DIR`
    then trains on all of it. The held-out seed of `edge bench detector` is refused."""
    configure_logging("info")
    from edge.vision.detector.dataset import render_sim_dataset

    try:
        samples = render_sim_dataset(
            out, images, seed=seed, split=split, artefact_fraction=artefacts, wide_fraction=wide
        )
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    boxes = sum(len(smp.boxes) for smp in samples)
    typer.echo(f"{len(samples)} views, {boxes} boxes written to {out / 'images' / split}")


def draw_detections(rgb: np.ndarray, detections: list[Detection]) -> np.ndarray:
    """A BGR copy of a render with each box and its label drawn on it."""
    img = np.ascontiguousarray(rgb[:, :, ::-1]).copy()
    for d in detections:
        colour = BOX_COLOURS_BGR.get(d.label, (0, 255, 0))
        p0 = (round(d.x0), round(d.y0))
        p1 = (max(round(d.x1) - 1, p0[0]), max(round(d.y1) - 1, p0[1]))
        cv2.rectangle(img, p0, p1, colour, 2)
        cv2.putText(img, f"{d.label} {d.score:.2f}", (p0[0] + 3, max(p0[1] + 14, 14)), 0, 0.45, colour, 1)
    return img


def _snapshot_path(snapshot: Path, capture_id: str, many: bool) -> Path:
    return (
        snapshot.with_name(f"{snapshot.stem}_{capture_id}{snapshot.suffix or '.png'}") if many else snapshot
    )


def detect_cmd(
    captures: Annotated[list[Path], typer.Argument(help="Capture directories (edge-capture/1).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document.")] = False,
    snapshot: _SnapshotOpt = None,
    model: _ModelOpt = None,
    threads: Annotated[int, typer.Option("--threads", help="ONNX Runtime threads.")] = 1,
    score_threshold: Annotated[float, typer.Option("--score-threshold", help="Minimum box score.")] = 0.3,
    graph: GraphOption = "auto",
) -> None:
    """Print the detector's boxes for every frame of each capture (maintenance view)."""
    configure_logging("warning")  # stdout is the report
    from edge.vision.capture import read_capture

    detector = _load_detector(model, threads, score_threshold, graph)
    report: list[dict[str, Any]] = []
    failed = 0
    for directory in captures:
        try:
            capture = read_capture(directory)
            frames: list[dict[str, Any]] = []
            renders = []
            for i, frame in enumerate(capture.frames):
                dets = detector.detect(frame.depth_m)
                frames.append(
                    {
                        "frame": frame.name or str(i),
                        "angle_deg": frame.angle_deg,
                        "detections": [d.as_dict() for d in dets],
                    }
                )
                if snapshot is not None:
                    renders.append(draw_detections(colorize_depth(frame.depth_m), dets))
        except EdgeError as exc:
            failed += 1
            report.append({"capture": str(directory), "error": str(exc)})
            if not as_json:
                typer.echo(f"error: {directory}: {exc}", err=True)
            continue
        entry: dict[str, Any] = {"capture": str(directory), "frames": frames}
        if snapshot is not None and renders:
            path = _snapshot_path(snapshot, capture.capture_id, len(captures) > 1)
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), np.hstack(renders)):
                raise _fail(f"{path}: could not write the snapshot (use a .png name in a writable directory)")
            entry["snapshot"] = str(path)
        report.append(entry)
        if not as_json:
            for f in frames:
                boxes = "; ".join(
                    f"{d['label']} {d['score']:.2f} [{d['x0']:.0f},{d['y0']:.0f},{d['x1']:.0f},{d['y1']:.0f}]"
                    for d in f["detections"]
                )
                typer.echo(f"{directory} {f['frame']} {f['angle_deg']:+.1f}°: {boxes or 'no bag'}")
            if "snapshot" in entry:
                typer.echo(f"snapshot: {entry['snapshot']}")
    if as_json:
        doc = {"model": str(detector.model_path), "graph": detector.graph, "captures": report}
        typer.echo(json.dumps(doc, indent=2))
    if failed:
        raise typer.Exit(2)


def bench_detector(
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as JSON.")] = False,
    images: Annotated[int, typer.Option("--images", help="Held-out views to render for mAP.")] = 300,
    seed: _SeedOpt = 424_242,
    runs: Annotated[int, typer.Option("--runs", help="Timed runs per latency figure.")] = 200,
    threads: Annotated[int, typer.Option("--threads", help="Threads for ONNX Runtime and torch.")] = 2,
    model: _ModelOpt = None,
    checkpoint: _CheckpointOpt = None,
    artefacts: _ArtefactsOpt = 0.0,
    wide: _WideOpt = 0.0,
    graph: GraphOption = "auto",
) -> None:
    """Detector mAP@0.5 on held-out rendered views and median latency in ONNX Runtime vs torch eager.

    The headline figures are for the graph ``--graph`` selects (the station's); the other graph of
    the model, when its file is there, is measured too (``*_by_graph``)."""
    configure_logging("warning")  # stdout is the report
    from edge.machine import describe_machine
    from edge.vision.detector.bench import bench_detector as run_bench

    detector = _load_detector(model, threads, graph=graph)
    try:
        if not (0.0 <= artefacts <= 1.0 and 0.0 <= wide <= 1.0):
            raise _fail(f"--artefacts and --wide are fractions in [0, 1], got {artefacts} and {wide}")
        result = run_bench(
            detector,
            n_images=images,
            seed=seed,
            runs=runs,
            checkpoint=checkpoint,
            artefact_fraction=artefacts,
            wide_fraction=wide,
        )
    except EdgeError as exc:
        raise _fail(str(exc)) from None
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    ap = ", ".join(f"{k} {v:.4f}" for k, v in result["ap50_per_class"].items())
    typer.echo(f"mAP@0.5 {result['map50']:.4f} on {result['heldout_images']} held-out views ({ap})")
    typer.echo(
        f"ONNX Runtime: {result['ort_ms_median']:.2f} ms/frame median ({threads} threads, "
        f"{result['graph']} graph)"
    )
    for name, ms in result["ort_ms_median_by_graph"].items():
        if name != result["graph"]:
            typer.echo(f"  {name} graph: {ms:.2f} ms/frame, mAP@0.5 {result['map50_by_graph'][name]:.4f}")
    typer.echo(f"detect() incl. render + decode: {result['detect_ms_median']:.2f} ms/frame median")
    if "torch_ms_median" in result:
        typer.echo(
            f"torch eager: {result['torch_ms_median']:.2f} ms/frame ({result['speedup_vs_torch']}× slower)"
        )
    else:
        typer.echo("torch eager: not installed, not measured")
    typer.echo(f"machine: {describe_machine(result['machine'])}")


def register(app: typer.Typer, bench_app: typer.Typer | None = None) -> None:
    """Add `train detector` and `detect` to ``app`` and `detector` to the `bench` group.

    Without a ``bench_app`` a `bench` group is created on ``app``.
    """
    train_app = typer.Typer(help="Train the station's models.", no_args_is_help=True)
    train_app.command("detector")(train_detector_cmd)
    train_app.command("dataset")(train_dataset_cmd)
    train_app.command("export")(train_export_cmd)
    app.add_typer(train_app, name="train")
    app.command("detect")(detect_cmd)
    if bench_app is None:
        bench_app = typer.Typer(help="Measure the station's accuracy and speed.", no_args_is_help=True)
        app.add_typer(bench_app, name="bench")
    bench_app.command("detector")(bench_detector)
