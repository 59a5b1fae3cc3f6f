"""Toy detector data: depth images of flat boxes on a belt, with their labels, no simulator needed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge.vision.detector.dataset import write_dataset_meta, write_sample
from edge.vision.render import colorize_depth

W, H = 640, 480


def toy_depth(rng: np.random.Generator) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """A belt at ~0.9 m with one raised block; the block is `bag_partial` when it touches an edge."""
    depth = np.full((H, W), 0.9, np.float32) + rng.normal(0, 0.002, (H, W)).astype(np.float32)
    w, h = int(rng.integers(120, 260)), int(rng.integers(90, 200))
    x0 = int(rng.integers(-w // 2, W - w // 2))
    y0 = int(rng.integers(-h // 3, H - 2 * h // 3))
    x1, y1 = min(W, x0 + w), min(H, y0 + h)
    x0, y0 = max(0, x0), max(0, y0)
    depth[y0:y1, x0:x1] = 0.62
    cut = x0 == 0 or y0 == 0 or x1 == W or y1 == H
    boxes = np.array([[1.0 if cut else 0.0, x0, y0, x1, y1]], np.float32)
    return depth, boxes


def write_toy_dataset(root: Path, n_train: int, n_val: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    write_dataset_meta(root)
    for split, n in (("train", n_train), ("val", n_val)):
        for i in range(n):
            depth, boxes = toy_depth(rng)
            write_sample(root, split, f"toy{i:04d}", colorize_depth(depth), boxes)
    return root
