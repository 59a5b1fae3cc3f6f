"""Train the bag detector on CPU from a rendered (or user-supplied) YOLO dataset.  Needs torch.

Deterministic for a seed: the data are rendered from seeded scenes, the weights start from
``torch.manual_seed`` and the batches and flips come from one numpy generator.  Loss and target
assignment follow YOLOv5 / Yolo-FastestV2: each box goes to every anchor within a 4× size ratio,
in its own cell and the two nearest neighbours; CIoU box loss, BCE objectness against the IoU,
softmax cross-entropy for the class scores the anchors of a cell share.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from edge.errors import EdgeError
from edge.log import get_logger
from edge.vision.detector.anchors import kmeans_anchors, mean_best_iou, split_levels
from edge.vision.detector.dataset import Sample, load_rgb, read_split, render_sim_dataset
from edge.vision.detector.decode import postprocess
from edge.vision.detector.export import export_onnx, model_spec
from edge.vision.detector.infer import nchwc_path
from edge.vision.detector.metrics import mean_ap
from edge.vision.detector.model import YoloFastestV2, count_parameters
from edge.vision.detector.spec import (
    ANCHORS_PER_LEVEL,
    CLASSES,
    IMAGE_HEIGHT_PX,
    IMAGE_WIDTH_PX,
    INPUT_RESIZE,
    INPUT_RESIZE_TEXT,
    INPUT_SIZE_PX,
    STRIDES,
    letterbox_for,
    letterbox_rgb,
)

log = get_logger("vision.detector.train")

ANCHOR_RATIO_LIMIT = 4.0
LEVEL_OBJ_BALANCE = (1.0, 0.4)
BOX_GAIN, OBJ_GAIN, CLS_GAIN = 0.05, 1.0, 0.25
MAP_SCORE_THRESHOLD = 0.001
SQUARE_INPUT = letterbox_for(INPUT_SIZE_PX, INPUT_SIZE_PX, (INPUT_SIZE_PX, INPUT_SIZE_PX))


class TrainingError(EdgeError, ValueError):
    """Training cannot start or continue with the given settings or data."""


@dataclass
class TrainConfig:
    """Everything one training run depends on (recorded in the checkpoint and the model card)."""

    out_dir: str = "out/detector"
    images: int = 3200
    val_images: int = 300
    epochs: int = 16
    seed: int = 0
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 5e-4
    threads: int = 2
    dataset: str | None = None  # an existing YOLO dataset root (train/ and val/) instead of rendering
    init_checkpoint: str | None = None  # start from these weights (and their anchors) instead of scratch
    # Or from a plain ONNX export (the shipped model): converted back to torch weights (convert.py).
    init_onnx: str | None = None
    ema_decay: float = 0.998
    # Off by default: the D435i is not left-right symmetric (the no-data band and the stereo shadows
    # are always on the left), so a mirrored view is one the station never sees.
    hflip: float = 0.0
    # Stop after this many epochs without a better validation mAP (None: run every epoch planned).
    patience: int | None = None

    def check(self) -> None:
        for name in ("images", "val_images", "epochs", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise TrainingError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise TrainingError(f"seed must be non-negative, got {self.seed}")
        if not 0 < self.lr < 1:
            raise TrainingError(f"learning rate must be in (0, 1), got {self.lr}")
        if not 0.0 <= self.hflip <= 1.0:
            raise TrainingError(f"horizontal flip probability must be in [0, 1], got {self.hflip}")
        if self.patience is not None and self.patience < 1:
            raise TrainingError(f"patience must be at least 1 epoch, got {self.patience}")
        if self.init_checkpoint is not None and self.init_onnx is not None:
            raise TrainingError("start from a checkpoint or from an ONNX file, not both")


@dataclass
class TrainResult:
    checkpoint: Path
    onnx_path: Path
    model_card: Path
    val_map50: float
    val_ap: dict[str, float]
    best_epoch: int
    epochs_run: int
    train_seconds: float
    params: int
    anchors_px: list[list[list[float]]]
    history: list[dict[str, float]] = field(default_factory=list)
    stopped_early: bool = False  # by `TrainConfig.patience`


def to_input_arrays(samples: Sequence[Sample]) -> tuple[NDArray[np.uint8], list[NDArray[np.float32]]]:
    """Images as the network input (N, S, S, 3) and their boxes in input pixels.

    The same letterbox and resize as inference (`edge.vision.detector.spec`, `INPUT_RESIZE`): a view
    of another aspect ratio than 640×480 is padded with black to it before the resize, and its boxes
    move with it."""
    s = INPUT_SIZE_PX
    images = np.empty((len(samples), s, s, 3), dtype=np.uint8)
    targets = []
    for i, smp in enumerate(samples):
        images[i] = letterbox_rgb(load_rgb(smp.image_path), s)
        lb = letterbox_for(smp.width_px, smp.height_px)
        boxes = smp.boxes.copy()
        boxes[:, 1:5] = lb.boxes_to_input(smp.boxes[:, 1:5], s)
        targets.append(boxes)
    return images, targets


def make_batch(
    images: NDArray[np.uint8],
    targets: Sequence[NDArray[np.float32]],
    idx: NDArray[np.int64],
    flip: NDArray[np.bool_],
) -> tuple[Tensor, Tensor]:
    """A float NCHW batch and its (T, 6) targets: image index, class, cx, cy, w, h in input pixels."""
    s = float(INPUT_SIZE_PX)
    batch = images[idx].copy()
    batch[flip] = batch[flip][:, :, ::-1]
    rows = []
    for b, (i, f) in enumerate(zip(idx, flip, strict=True)):
        t = targets[int(i)]
        if len(t) == 0:
            continue
        x0, x1 = (s - t[:, 3], s - t[:, 1]) if f else (t[:, 1], t[:, 3])
        y0, y1 = t[:, 2], t[:, 4]
        rows.append(
            np.stack([np.full(len(t), b), t[:, 0], (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], axis=1)
        )
    tgt = np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, 6), np.float32)
    x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)
    return x.contiguous(), torch.from_numpy(tgt)


def bbox_ciou(pred_xywh: Tensor, true_xywh: Tensor) -> Tensor:
    """Complete IoU of matched centre-size boxes (elementwise over the first dimension)."""
    eps = 1e-7
    p0, p1 = pred_xywh[:, :2] - pred_xywh[:, 2:] / 2, pred_xywh[:, :2] + pred_xywh[:, 2:] / 2
    t0, t1 = true_xywh[:, :2] - true_xywh[:, 2:] / 2, true_xywh[:, :2] + true_xywh[:, 2:] / 2
    inter = (torch.min(p1, t1) - torch.max(p0, t0)).clamp(min=0).prod(1)
    union = pred_xywh[:, 2:].prod(1) + true_xywh[:, 2:].prod(1) - inter + eps
    iou = inter / union
    enclose = torch.max(p1, t1) - torch.min(p0, t0)
    c2 = enclose.pow(2).sum(1) + eps
    rho2 = (pred_xywh[:, :2] - true_xywh[:, :2]).pow(2).sum(1)
    v = (4 / math.pi**2) * (
        torch.atan(true_xywh[:, 2] / (true_xywh[:, 3] + eps))
        - torch.atan(pred_xywh[:, 2] / (pred_xywh[:, 3] + eps))
    ).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


_NEIGHBOUR_OFFSETS = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]) * 0.5


def build_targets(
    targets: Tensor, anchors_grid: Tensor, grid: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Assign boxes (grid units) to anchors and cells of one level.

    Returns image index, anchor index, cell x, cell y, box target (offset in cell, w, h), the
    matched anchor sizes and the class of every assignment.
    """
    if targets.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty, empty, empty, torch.zeros(0, 4), torch.zeros(0, 2), empty
    gxy, gwh = targets[:, 2:4], targets[:, 4:6]
    ratio = gwh[:, None, :] / anchors_grid[None]
    ok = torch.max(ratio, 1.0 / ratio).max(2).values < ANCHOR_RATIO_LIMIT
    t_idx, a_idx = ok.nonzero(as_tuple=True)
    gxy_m, gwh_m = gxy[t_idx], gwh[t_idx]
    inv = grid - gxy_m
    frac, frac_inv = gxy_m % 1.0, inv % 1.0
    use = torch.stack(
        [
            torch.ones_like(frac[:, 0], dtype=torch.bool),
            (frac[:, 0] < 0.5) & (gxy_m[:, 0] > 1.0),
            (frac[:, 1] < 0.5) & (gxy_m[:, 1] > 1.0),
            (frac_inv[:, 0] < 0.5) & (inv[:, 0] > 1.0),
            (frac_inv[:, 1] < 0.5) & (inv[:, 1] > 1.0),
        ]
    )  # (5, M)
    reps = use.sum(0)
    rep_t = torch.repeat_interleave(torch.arange(len(t_idx)), reps)
    which = use.T.nonzero(as_tuple=True)[1]
    offsets = _NEIGHBOUR_OFFSETS[which]
    cxy = gxy_m[rep_t]
    cell = (cxy - offsets).long().clamp(0, grid - 1)
    tbox = torch.cat((cxy - cell.float(), gwh_m[rep_t]), 1)
    tgt_rows = targets[t_idx[rep_t]]
    return (
        tgt_rows[:, 0].long(),
        a_idx[rep_t],
        cell[:, 0],
        cell[:, 1],
        tbox,
        anchors_grid[a_idx[rep_t]],
        tgt_rows[:, 1].long(),
    )


def yolo_loss(
    outputs: Sequence[Tensor], targets: Tensor, anchors_px: Tensor, strides: Sequence[int] = STRIDES
) -> tuple[Tensor, dict[str, float]]:
    """Total loss over both levels and its box / objectness / class parts."""
    a = anchors_px.shape[1]
    lbox = torch.zeros(())
    lobj = torch.zeros(())
    lcls = torch.zeros(())
    for level, (out, stride) in enumerate(zip(outputs, strides, strict=True)):
        bsz, h, w, _ = out.shape
        reg = out[..., : 4 * a].reshape(bsz, h, w, a, 4)
        obj = out[..., 4 * a : 5 * a]
        cls = out[..., 5 * a :]
        scaled = targets.clone()
        scaled[:, 2:6] /= stride
        b, ai, gi, gj, tbox, anc, tcls = build_targets(scaled, anchors_px[level] / stride, h)
        tobj = torch.zeros_like(obj)
        if b.numel():
            ps = reg[b, gj, gi, ai].sigmoid()
            pxy = ps[:, :2] * 2.0 - 0.5
            pwh = (ps[:, 2:] * 2.0) ** 2 * anc
            iou = bbox_ciou(torch.cat((pxy, pwh), 1), tbox)
            lbox = lbox + (1.0 - iou).mean()
            tobj[b, gj, gi, ai] = iou.detach().clamp(0).to(tobj.dtype)
            lcls = lcls + F.cross_entropy(cls[b, gj, gi], tcls)
        lobj = lobj + F.binary_cross_entropy_with_logits(obj, tobj) * LEVEL_OBJ_BALANCE[level]
    total = BOX_GAIN * lbox + OBJ_GAIN * lobj + CLS_GAIN * lcls
    return total, {"box": float(lbox.detach()), "obj": float(lobj.detach()), "cls": float(lcls.detach())}


class ModelEMA:
    """Exponential moving average of the weights, ramped in so early steps are not over-smoothed."""

    def __init__(self, model: nn.Module, decay: float, ramp_updates: float = 300.0) -> None:
        self.ema = YoloFastestV2()
        self.ema.load_state_dict(model.state_dict())
        self.ema.eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.ramp = ramp_updates
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1.0 - math.exp(-self.updates / self.ramp))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1.0 - d)
            else:
                v.copy_(msd[k])


@torch.no_grad()
def predict_arrays(
    model: YoloFastestV2, images: NDArray[np.uint8], anchors_px: NDArray[np.float32], batch_size: int = 32
) -> list[NDArray[np.float32]]:
    """(N, 6) class, score, x0, y0, x1, y1 rows per image in input pixels, for mAP."""
    spec = model_spec(anchors_px)
    was = model.training, model.export
    model.eval()
    model.export = True
    preds: list[NDArray[np.float32]] = []
    try:
        for start in range(0, len(images), batch_size):
            x = torch.from_numpy(images[start : start + batch_size]).permute(0, 3, 1, 2).float().div_(255.0)
            outs = [o.numpy() for o in model(x)]
            for k in range(x.shape[0]):
                dets = postprocess(
                    [o[k : k + 1] for o in outs],
                    spec,
                    (INPUT_SIZE_PX, INPUT_SIZE_PX),
                    MAP_SCORE_THRESHOLD,
                    0.45,
                    letterbox=SQUARE_INPUT,  # already the network input: nothing to take off
                )
                preds.append(
                    np.asarray(
                        [[CLASSES.index(d.label), d.score, d.x0, d.y0, d.x1, d.y1] for d in dets], np.float32
                    ).reshape(-1, 6)
                )
    finally:
        model.train(was[0])
        model.export = was[1]
    return preds


def _datasets(cfg: TrainConfig, out: Path) -> tuple[list[Sample], list[Sample], str]:
    if cfg.dataset is not None:
        root = Path(cfg.dataset)
        return read_split(root, "train"), read_split(root, "val"), f"YOLO dataset at {root}"
    root = out / "dataset"
    t0 = time.perf_counter()
    train = render_sim_dataset(root, cfg.images, seed=cfg.seed, split="train")
    # The validation scenes come from a different seed stream, so no scene is in both splits.
    val = render_sim_dataset(root, cfg.val_images, seed=cfg.seed + 1_000_003, split="val")
    log.info(
        "dataset_rendered",
        root=str(root),
        train=len(train),
        val=len(val),
        seconds=round(time.perf_counter() - t0),
    )
    return train, val, f"simulated station (edge.vision.sim), rendered to {root}"


def _lr_at(progress: float, step: int, base: float, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine from ``base`` to 2 % of it as progress goes 0 → 1."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


BN_CALIBRATION_IMAGES = 512


def _init_from_onnx(path: Path, train_imgs: NDArray[np.uint8], val_imgs: NDArray[np.uint8]) -> dict[str, Any]:
    """The state to start from for a plain ONNX export: its weights, BatchNorms calibrated on training
    images (`calibrate_batchnorm`), checked against ONNX Runtime on validation images."""
    from edge.vision.detector.convert import calibrate_batchnorm, check_against_onnx, onnx_to_model

    if not path.is_file():
        raise TrainingError(f"{path}: initial ONNX model not found")
    model, anchors_px = onnx_to_model(path)
    pick = np.random.default_rng(0).permutation(len(train_imgs))[:BN_CALIBRATION_IMAGES]
    calibrate_batchnorm(model, train_imgs[np.sort(pick)])
    probe = val_imgs[:4].transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
    worst = check_against_onnx(model, path, np.ascontiguousarray(probe))
    log.info("init_from_onnx", model=str(path), max_abs_diff=float(f"{worst:.2e}"))
    return {"model": model.state_dict(), "anchors_px": np.asarray(anchors_px).tolist()}


RESERVE_S = 120.0  # kept back from a time budget for the last validation, export and model card


def _anchors(
    cfg: TrainConfig, wh: NDArray[np.float32], train_imgs: NDArray[np.uint8], val_imgs: NDArray[np.uint8]
) -> tuple[dict[str, Any] | None, NDArray[np.float32], NDArray[np.float32]]:
    """The initial state (an ONNX model or a checkpoint to fine-tune; None: from scratch), and the
    anchors per level and flat: the initial model's, else k-means over the training boxes."""
    init_state: dict[str, Any] | None = None
    if cfg.init_onnx is not None:
        init_state = _init_from_onnx(Path(cfg.init_onnx), train_imgs, val_imgs)
    elif cfg.init_checkpoint is not None:
        init_path = Path(cfg.init_checkpoint)
        if not init_path.is_file():
            raise TrainingError(f"{init_path}: initial checkpoint not found")
        init_state = torch.load(init_path, weights_only=True)
    if init_state is not None:
        anchors_px = np.asarray(init_state["anchors_px"], np.float32)
        return init_state, anchors_px, anchors_px.reshape(-1, 2)
    anchors_flat = kmeans_anchors(wh, 2 * ANCHORS_PER_LEVEL, np.random.default_rng(cfg.seed))
    return None, split_levels(anchors_flat, len(STRIDES)), anchors_flat


def _optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW, with weight decay on the convolution weights only."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for name, p in model.named_parameters():
        (decay if p.ndim == 4 and not name.endswith("bias") else no_decay).append(p)
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
    )


@dataclass
class _Schedule:
    """Where the run is: steps taken of ``total_steps``, or (time-budgeted) time spent of the budget,
    whichever is further along."""

    total_steps: int
    warmup: int
    budget_s: float | None
    start: float = field(default_factory=time.perf_counter)
    step: int = 0

    def progress(self) -> float:
        by_steps = self.step / self.total_steps
        if self.budget_s is None:
            return by_steps
        return max(by_steps, (time.perf_counter() - self.start) / self.budget_s)

    @property
    def out_of_time(self) -> bool:
        return self.budget_s is not None and self.progress() >= 1.0


@dataclass
class _Run:
    """One training run's moving parts."""

    cfg: TrainConfig
    model: YoloFastestV2
    ema: ModelEMA
    opt: torch.optim.AdamW
    anchors_t: Tensor
    schedule: _Schedule
    rng: np.random.Generator


def _train_epoch(
    run: _Run, imgs: NDArray[np.uint8], tgts: list[NDArray[np.float32]], steps_per_epoch: int
) -> tuple[dict[str, float], int, bool]:
    """One pass over a shuffled, flipped training split: the summed losses, the steps taken, and
    whether the time budget ran out during it."""
    cfg, sch = run.cfg, run.schedule
    run.model.train()
    order = run.rng.permutation(len(imgs))
    flips = run.rng.random(len(imgs)) < cfg.hflip
    sums = {"loss": 0.0, "box": 0.0, "obj": 0.0, "cls": 0.0}
    steps_done = 0
    for k in range(steps_per_epoch):
        if sch.out_of_time:
            return sums, steps_done, True
        idx = order[k * cfg.batch_size : (k + 1) * cfg.batch_size]
        x, tgt = make_batch(imgs, tgts, idx, flips[idx])
        for group in run.opt.param_groups:
            group["lr"] = _lr_at(sch.progress(), sch.step, cfg.lr, sch.warmup)
        loss, parts = yolo_loss(run.model(x), tgt, run.anchors_t)
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(run.model.parameters(), 10.0)
        run.opt.step()
        run.ema.update(run.model)
        sch.step += 1
        steps_done += 1
        sums["loss"] += float(loss.detach())
        for key, val in parts.items():
            sums[key] += val
    return sums, steps_done, False


def _save_checkpoint(
    run: _Run, anchors_px: NDArray[np.float32], epoch: int, val_map: float, path: Path
) -> None:
    """The EMA model of this epoch, with what `edge train detector --init` and export need."""
    torch.save(
        {
            "model": run.ema.ema.state_dict(),
            "anchors_px": anchors_px.tolist(),
            "epoch": epoch,
            "val_map50": val_map,
            "config": asdict(run.cfg),
        },
        path,
    )


@dataclass
class _Fit:
    """What the epochs gave: the best validation mAP, its epoch and per-class AP, and the history."""

    best_map: float
    best_epoch: int
    best_ap: dict[str, float]
    history: list[dict[str, float]]
    epochs_run: int
    stopped_early: bool


def _fit(
    run: _Run,
    train: tuple[NDArray[np.uint8], list[NDArray[np.float32]]],
    val: tuple[NDArray[np.uint8], list[NDArray[np.float32]]],
    anchors_px: NDArray[np.float32],
    ckpt_path: Path,
    steps_per_epoch: int,
) -> _Fit:
    """Train epoch by epoch, validate the EMA model after each and keep the best one in ``ckpt_path``;
    stop at the planned epochs, the time budget, or ``patience`` epochs without a better one."""
    best_ap: dict[str, float] = {}
    best_map, best_epoch = -1.0, 0
    history: list[dict[str, float]] = []
    epochs_run = 0
    stopped_early = False
    for epoch in range(1, run.cfg.epochs + 1):
        epoch_start = time.perf_counter()
        sums, steps_done, out_of_time = _train_epoch(run, train[0], train[1], steps_per_epoch)
        epochs_run = epoch
        preds = predict_arrays(run.ema.ema, val[0], anchors_px)
        val_map, val_ap = mean_ap(preds, val[1], CLASSES)
        row = {k: round(v / max(1, steps_done), 5) for k, v in sums.items()}
        row.update(
            epoch=epoch,
            steps=steps_done,
            lr=round(run.opt.param_groups[0]["lr"], 6),
            val_map50=round(val_map, 5),
            seconds=round(time.perf_counter() - epoch_start, 1),
        )
        history.append(row)
        log.info("epoch", **row, **{f"ap_{k}": round(v, 4) for k, v in val_ap.items()})
        if val_map > best_map:
            best_map, best_epoch, best_ap = val_map, epoch, val_ap
            _save_checkpoint(run, anchors_px, epoch, val_map, ckpt_path)
        if out_of_time:
            log.warning(
                "time_budget_stop",
                epoch=epoch,
                of=run.cfg.epochs,
                steps=run.schedule.step,
                of_steps=run.schedule.total_steps,
            )
            break
        if run.cfg.patience is not None and epoch - best_epoch >= run.cfg.patience:
            log.info("early_stop", epoch=epoch, best_epoch=best_epoch, best_val_map50=round(best_map, 5))
            stopped_early = True
            break
    return _Fit(best_map, best_epoch, best_ap, history, epochs_run, stopped_early)


def _new_run(
    cfg: TrainConfig,
    init_state: dict[str, Any] | None,
    anchors_px: NDArray[np.float32],
    steps_per_epoch: int,
    deadline_s: float | None,
    started: float,
    rng: np.random.Generator,
) -> _Run:
    """The model (from ``init_state`` when fine-tuning), its EMA, the optimiser and the schedule; a
    time budget leaves `RESERVE_S` for the last validation, export and model card."""
    model = YoloFastestV2()
    if init_state is not None:
        model.load_state_dict(init_state["model"])
    total_steps = steps_per_epoch * cfg.epochs
    loop_start = time.perf_counter()
    return _Run(
        cfg,
        model,
        ModelEMA(model, cfg.ema_decay),
        _optimizer(model, cfg),
        torch.from_numpy(anchors_px.copy()),
        _Schedule(
            total_steps,
            min(200 if init_state is None else 30, total_steps // 10 + 1),
            None if deadline_s is None else max(60.0, deadline_s - (loop_start - started) - RESERVE_S),
            loop_start,
        ),
        rng,
    )


def _exported(
    fit: _Fit, anchors_px: NDArray[np.float32], ckpt_path: Path, out: Path, train_seconds: float
) -> TrainResult:
    """The best checkpoint exported to ONNX, and what the run gave."""
    best = YoloFastestV2()
    best.load_state_dict(torch.load(ckpt_path, weights_only=True)["model"])
    return TrainResult(
        checkpoint=ckpt_path,
        onnx_path=export_onnx(best, anchors_px, out / "bag_yolofastestv2.onnx"),
        model_card=out / "MODEL_CARD.md",
        val_map50=fit.best_map,
        val_ap=fit.best_ap,
        best_epoch=fit.best_epoch,
        epochs_run=fit.epochs_run,
        train_seconds=train_seconds,
        params=count_parameters(best),
        anchors_px=np.round(anchors_px.astype(np.float64), 1).tolist(),
        history=fit.history,
        stopped_early=fit.stopped_early,
    )


def train_detector(cfg: TrainConfig, deadline_s: float | None = None) -> TrainResult:
    """Render (or read) the data, fit anchors, train, keep the best epoch on val, export and describe it.

    With ``deadline_s`` (seconds from the start) the run is time-budgeted: the learning-rate schedule
    advances by whichever is further along, steps or time, so it anneals fully by the deadline, and
    training stops there (mid-epoch if need be, followed by a last validation).  A budgeted run on a
    busy machine is therefore not bit-reproducible; without a deadline it is.
    """
    cfg.check()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    train_samples, val_samples, data_source = _datasets(cfg, out)
    train_imgs, train_tgts = to_input_arrays(train_samples)
    val_imgs, val_tgts = to_input_arrays(val_samples)
    wh = np.concatenate([t[:, 3:5] - t[:, 1:3] for t in train_tgts if len(t)])
    if len(wh) < 2 * ANCHORS_PER_LEVEL:
        raise TrainingError(
            f"the training split has {len(wh)} boxes; at least {2 * ANCHORS_PER_LEVEL} are needed"
        )
    init_state, anchors_px, anchors_flat = _anchors(cfg, wh, train_imgs, val_imgs)
    anchor_fit = mean_best_iou(wh, anchors_flat)
    log.info("anchors", anchors_px=np.round(anchors_px, 1).tolist(), mean_best_iou=round(anchor_fit, 3))

    steps_per_epoch = max(1, len(train_imgs) // cfg.batch_size)
    run = _new_run(cfg, init_state, anchors_px, steps_per_epoch, deadline_s, started, rng)
    ckpt_path = out / "checkpoint.pt"
    fit = _fit(run, (train_imgs, train_tgts), (val_imgs, val_tgts), anchors_px, ckpt_path, steps_per_epoch)
    train_seconds = time.perf_counter() - started

    result = _exported(fit, anchors_px, ckpt_path, out, train_seconds)
    write_model_card(
        result,
        deadline_s / 60.0 if deadline_s is not None else None,
        cfg,
        data_source,
        (box_counts(train_tgts), box_counts(val_tgts)),
        (len(train_samples), len(val_samples)),
        anchor_fit,
    )
    (out / "history.json").write_text(json.dumps(fit.history, indent=1))
    return result


def box_counts(targets: Sequence[NDArray[np.float32]]) -> dict[str, int]:
    """Number of labelled boxes per class."""
    ids = np.concatenate([t[:, 0] for t in targets]) if targets else np.zeros(0)
    return {name: int(np.sum(ids == c)) for c, name in enumerate(CLASSES)}


def _card_model(result: TrainResult, anchor_fit: float) -> list[str]:
    """The model card's head: the file, its input and outputs, the anchors."""
    size_kb = result.onnx_path.stat().st_size / 1024
    return [
        "# Bag detector: Yolo-FastestV2 on colour-rendered depth",
        "",
        f"- Date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- File: `{result.onnx_path.name}`, {size_kb:.0f} KiB, ONNX opset 17, float32",
        f"- NCHWc graph of the same weights: `{nchwc_path(result.onnx_path).name}`, "
        f"{nchwc_path(result.onnx_path).stat().st_size / 1024:.0f} KiB (run on x86-64; "
        "`edge.vision.detector.nchwc`)",
        f"- Parameters: {result.params:,}",
        f"- Classes: {', '.join(CLASSES)} (`bag_partial`: a bag cut by an image edge or running into "
        "the stereo no-data band)",
        f"- Input: 1×3×{INPUT_SIZE_PX}×{INPUT_SIZE_PX} RGB in 0..1, {INPUT_RESIZE_TEXT[INPUT_RESIZE]}; "
        "outputs: one activated NHWC map per stride "
        f"{', '.join(str(s) for s in STRIDES)}",
        f"- Anchors (w, h in input px, k-means on the training boxes, mean best IoU {anchor_fit:.3f}): "
        f"{result.anchors_px}",
        "",
    ]


def _card_data(
    cfg: TrainConfig,
    data_source: str,
    counts: tuple[dict[str, int], dict[str, int]],
    n_images: tuple[int, int],
) -> list[str]:
    """What the model was trained and validated on."""
    return [
        "## Data",
        f"- Source: {data_source}",
        f"- Train: {n_images[0]} images (seed {cfg.seed}), boxes {counts[0]}",
        f"- Validation: {n_images[1]} images (a separate seed stream), boxes {counts[1]}",
        "- Views: two per scene, one at -60/0/+60° and one anywhere in ±80°; 30 % of scenes force the "
        "station bag cut by the top view's edge; neighbours, guards, noise and rig geometry as the "
        "simulator randomises them; "
        + (
            f"horizontal flips with probability {cfg.hflip}"
            if cfg.hflip
            else "no flips (the sensor is not mirror-symmetric)"
        ),
        "- Labels: each box spans the bag's pixels that carry depth; `bag_partial` when the bag is cut "
        "by the image edge or runs into the left band where the stereo pair has no depth",
        "",
    ]


def _card_training(result: TrainResult, cfg: TrainConfig, budget_min: float | None) -> list[str]:
    """How it was trained."""
    machine = f"{platform.machine()} × {os.cpu_count()} CPUs"
    return [
        "## Training",
        f"- {result.epochs_run} of {cfg.epochs} epochs planned, batch {cfg.batch_size}, AdamW lr {cfg.lr} "
        f"(cosine, warm-up), weight decay {cfg.weight_decay}, EMA {cfg.ema_decay}, "
        f"CPU with {cfg.threads} threads",
        f"- Wall time (rendering included): {result.train_seconds / 60:.1f} min on {machine}, "
        f"torch {torch.__version__}",
        f"- Best epoch on validation: {result.best_epoch}"
        + (f" (stopped after {cfg.patience} epochs without a better one)" if result.stopped_early else ""),
        f"- Started from: {cfg.init_checkpoint or cfg.init_onnx or 'random initialisation (seeded)'}",
        f"- Time budget: {f'{budget_min:.0f} min (schedule annealed by time)' if budget_min else 'none'}",
        "",
    ]


def _card_metrics(result: TrainResult) -> list[str]:
    """Validation mAP, and the loss and mAP of every epoch."""
    ap = ", ".join(f"{k} {v:.4f}" for k, v in result.val_ap.items())
    lines = [
        "## Metrics",
        f"- Validation mAP@0.5: {result.val_map50:.4f} (per class: {ap})",
        "- Held-out figures (a test set rendered from another seed, never trained on): "
        "`edge bench detector`; see docs/benchmarks.md",
        "",
        "## Per epoch",
        "",
        "| epoch | loss | box | obj | cls | val mAP@0.5 | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in result.history:
        lines.append(
            f"| {int(row['epoch'])} | {row['loss']:.4f} | {row['box']:.4f} | {row['obj']:.4f} "
            f"| {row['cls']:.4f} | {row['val_map50']:.4f} | {row['seconds']:.0f} |"
        )
    return lines


def _card_limits(cfg: TrainConfig, budget_min: float | None) -> list[str]:
    """What the model does not know, and the command that trains it again."""
    return [
        "",
        "## Limits",
        "- Trained on simulated D435i depth only; real captures differ in noise and surroundings. "
        "Label real renders in the same YOLO layout and retrain with `edge train detector --dataset DIR`.",
        f"- Views of another aspect ratio than {IMAGE_WIDTH_PX}×{IMAGE_HEIGHT_PX} (848×480, real clouds "
        "re-gridded at ~16:9) are letterboxed: padded with black to 4:3, as in training.",
        "",
        "Reproduce: `edge train detector "
        f"--images {cfg.images} --val-images {cfg.val_images} --epochs {cfg.epochs} --seed {cfg.seed}"
        f"{f' --batch {cfg.batch_size}' if cfg.batch_size != 32 else ''}"
        f"{f' --lr {cfg.lr}' if cfg.lr != 3e-3 else ''}"
        f"{f' --hflip {cfg.hflip}' if cfg.hflip else ''}"
        f"{f' --max-minutes {budget_min:.0f}' if budget_min else ''}"
        f"{f' --patience {cfg.patience}' if cfg.patience else ''}"
        f"{f' --init {cfg.init_checkpoint}' if cfg.init_checkpoint else ''}"
        f"{f' --init-onnx {cfg.init_onnx}' if cfg.init_onnx else ''}"
        f"{f' --dataset {cfg.dataset}' if cfg.dataset else ''}`",
        "",
    ]


def write_model_card(
    result: TrainResult,
    budget_min: float | None,
    cfg: TrainConfig,
    data_source: str,
    counts: tuple[dict[str, int], dict[str, int]],
    n_images: tuple[int, int],
    anchor_fit: float,
) -> Path:
    """A Markdown description of the trained model: data, training, metrics, provenance."""
    lines = [
        *_card_model(result, anchor_fit),
        *_card_data(cfg, data_source, counts, n_images),
        *_card_training(result, cfg, budget_min),
        *_card_metrics(result),
        *_card_limits(cfg, budget_min),
    ]
    result.model_card.write_text("\n".join(lines))
    return result.model_card
