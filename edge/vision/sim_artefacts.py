"""The real stereo faults the simulated D435i adds to a scene on request (`edge.vision.sim`).

Dark print on the bags, edge streaks along the rays, floors and belts that are not flat, and sparse
data: what each models, and why, is in `edge.vision.sim`'s docstring.  Each draws its randomness from
generators seeded by `SensorArtefacts.seed` (and, per view, the pose), never from the scene's rng.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.scene import BagShape


@dataclass(frozen=True)
class SensorArtefacts:
    """Real stereo faults to add to a scene's views (module docstring); each is off at its default.

    ``seed`` seeds every random draw the artefacts make: the print layout on each bag and the floor's
    relief (the same in every view of the scene, as they are on the real objects) and per view, with
    the view's pose, the pixels they hit.
    """

    seed: int = 0
    # Dark print: patches per bag (on its top or sides); the fraction of their pixels with no depth;
    # the spread along the ray of the rest (a sparse speckle of wrong matches).
    print_patches: int = 0
    print_dropout: float = 0.8
    print_speckle_mm: float = 15.0
    # Edge streaks: how far from a depth edge (px, about half a matching window) pixels are smeared
    # along their rays toward the other surface, and the chance of it next to the edge.
    edge_streak_px: int = 0
    edge_streak_prob: float = 0.6
    # Relief of the belt and floor (RMS height, mm): at the station centre, and from 1.5 m out.
    floor_near_mm: float = 0.0
    floor_far_mm: float = 0.0
    # Fraction of pixels kept in a regular-ish sieve (1: every pixel, as the camera gives them).
    fill_fraction: float = 1.0

    def __post_init__(self) -> None:
        checks = [
            ("seed", self.seed >= 0, "must be non-negative"),
            ("print_patches", 0 <= self.print_patches <= 16, "must be 0..16"),
            ("print_dropout", 0.0 <= self.print_dropout <= 1.0, "must be in [0, 1]"),
            ("print_speckle_mm", 0.0 <= self.print_speckle_mm <= 200.0, "must be in [0, 200]"),
            ("edge_streak_px", 0 <= self.edge_streak_px <= 16, "must be 0..16"),
            ("edge_streak_prob", 0.0 <= self.edge_streak_prob <= 1.0, "must be in [0, 1]"),
            ("floor_near_mm", 0.0 <= self.floor_near_mm <= 50.0, "must be in [0, 50]"),
            ("floor_far_mm", 0.0 <= self.floor_far_mm <= 200.0, "must be in [0, 200]"),
            ("fill_fraction", 0.05 <= self.fill_fraction <= 1.0, "must be in [0.05, 1]"),
        ]
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"sensor artefact {name} = {getattr(self, name)!r} {rule}")


def random_artefacts(rng: np.random.Generator) -> SensorArtefacts:
    """A random set of real stereo faults: each artefact on or off by chance, at least one on.

    Pass a generator of its own (not the scene's), so that the scene stream stays what it was."""
    seed = int(rng.integers(0, 2**31 - 1))
    on = rng.random(4) < np.array([0.6, 0.6, 0.6, 0.35])
    if not on.any():
        on[int(rng.integers(0, 3))] = True
    return SensorArtefacts(
        seed=seed,
        print_patches=int(rng.integers(1, 5)) if on[0] else 0,
        print_dropout=float(rng.uniform(0.55, 0.97)),
        print_speckle_mm=float(rng.uniform(5.0, 30.0)),
        edge_streak_px=int(rng.integers(2, 7)) if on[1] else 0,
        edge_streak_prob=float(rng.uniform(0.4, 0.9)),
        floor_near_mm=float(rng.uniform(1.0, 5.0)) if on[2] else 0.0,
        floor_far_mm=float(rng.uniform(10.0, 40.0)) if on[2] else 0.0,
        fill_fraction=float(rng.uniform(0.3, 0.45)) if on[3] else 1.0,
    )


def artefact_view_rng(art: SensorArtefacts, angle_deg: float, error_deg: float) -> np.random.Generator:
    """The artefacts' generator for one view: their seed and the view's true pose, not the scene's rng."""
    pose_key = (round((angle_deg + 360.0) * 1e3), round((error_deg + 360.0) * 1e6))
    return np.random.default_rng([art.seed, 3, *pose_key])


def _facing(normals: NDArray[np.float64], dirs: NDArray[np.float64]) -> NDArray[np.float64]:
    """The surface normals turned toward the camera (a mesh's winding does not say which side is out)."""
    sign = -np.sign(np.sum(normals * dirs, axis=-1, keepdims=True))
    return normals * np.where(sign == 0.0, 1.0, sign)


def _floor_relief_m(
    art: SensorArtefacts, x: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Height (m) of the belt and floor above their nominal planes at world (x, y).

    A sum of a few long plane waves (0.3-1.6 m) with unit RMS, scaled from ``floor_near_mm`` at the
    station centre to ``floor_far_mm`` 1.5 m out and beyond (a sagging far floor)."""
    rng = np.random.default_rng([art.seed, 2])
    waves = 5
    field = np.zeros_like(x)
    for _ in range(waves):
        wavelength = rng.uniform(0.3, 1.6)
        theta, phase = rng.uniform(0.0, 2.0 * math.pi, 2)
        field += np.sin(2.0 * math.pi * (x * math.cos(theta) + y * math.sin(theta)) / wavelength + phase)
    field *= math.sqrt(2.0 / waves)
    reach = np.minimum(1.0, (x**2 + y**2) / 1.5**2)
    return (art.floor_near_mm + (art.floor_far_mm - art.floor_near_mm) * reach) * field / 1000.0


def floor_relief_depth(
    bag_ids: list[int],
    art: SensorArtefacts,
    gid: NDArray[np.int64],
    finite: NDArray[np.bool_],
    t: NDArray[np.float64],
    pts_w: NDArray[np.float64],
    dirs_w: NDArray[np.float64],
    normals: NDArray[np.float64],
    unit_cam_z: NDArray[np.float64],
    z: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Depth with every upward surface that is not a bag (belt, guard tops, floor) raised by its relief.

    A surface raised by h meets the ray a distance h / d_z earlier (d_z < 0 looking down); at grazing
    rays that would run away, so the shift is held to ±0.15 m."""
    up = finite & (_facing(normals, dirs_w)[..., 2] > 0.7) & ~np.isin(gid, bag_ids)
    if not up.any():
        return z
    h = _floor_relief_m(art, pts_w[up, 0], pts_w[up, 1])
    dz = np.minimum(dirs_w[up, 2], -1e-3)
    out = z.copy()
    out[up] = (t[up] + np.clip(h / dz, -0.15, 0.15)) * unit_cam_z[up]
    return out


def edge_streaks(
    depth: NDArray[np.float64],
    valid: NDArray[np.bool_],
    z: NDArray[np.float64],
    art: SensorArtefacts,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Depth with pixels near depth edges smeared along their rays between the two surfaces.

    The chance falls from ``edge_streak_prob`` at the edge to 0 at ``edge_streak_px`` from it."""
    r = art.edge_streak_px
    zf = np.where(valid, z, 0.0).astype(np.float32)
    far_fill = np.where(valid, zf, 99.0).astype(np.float32)
    k3 = np.ones((3, 3), np.uint8)
    step = valid & ((cv2.dilate(zf, k3) - cv2.erode(far_fill, k3)) > 0.03)
    if not step.any():
        return depth
    dist = cv2.distanceTransform((~step).astype(np.uint8), cv2.DIST_L2, 3)
    window = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    zmax, zmin = cv2.dilate(zf, window), cv2.erode(far_fill, window)
    near = valid & (dist <= r) & ((zmax - zmin) > 0.03)
    p = art.edge_streak_prob * np.clip(1.0 - dist / (r + 1.0), 0.0, 1.0)
    streak = near & (rng.random(z.shape) < p)
    mix = rng.random(z.shape)
    return np.where(streak, zmin + mix * (zmax - zmin), depth)


@dataclass(frozen=True)
class _PrintPatch:
    """A printed label on one face of a bag, in the face's coordinates normalised to the bag's extents.

    ``face``: 0 top (coordinates: along, across), 1/2 the ±across sides (along, height), 3/4 the ±along
    ends (across, height).  ``ink`` is the label's pattern of dark cells (text, logos) over its area."""

    face: int
    centre: tuple[float, float]
    half: tuple[float, float]
    ink: NDArray[np.bool_]


def _print_layout(art: SensorArtefacts, bag_index: int) -> list[_PrintPatch]:
    """The print on one bag: the same in every view of the scene (it is on the bag)."""
    rng = np.random.default_rng([art.seed, 1, bag_index])
    patches = []
    for _ in range(art.print_patches):
        face = 0 if rng.random() < 0.45 else int(rng.integers(1, 5))
        if face == 0:
            centre = (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)))
            half = (float(rng.uniform(0.15, 0.45)), float(rng.uniform(0.15, 0.45)))
        else:
            centre = (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(0.3, 0.7)))
            half = (float(rng.uniform(0.15, 0.5)), float(rng.uniform(0.1, 0.3)))
        ink = rng.random((int(rng.integers(1, 6)), int(rng.integers(1, 6)))) < rng.uniform(0.6, 0.95)
        ink.flat[int(rng.integers(0, ink.size))] = True
        patches.append(_PrintPatch(face, centre, half, ink))
    return patches


def print_mask(
    bags: Sequence[BagShape],
    bag_ids: list[int],
    art: SensorArtefacts,
    gid: NDArray[np.int64],
    finite: NDArray[np.bool_],
    pts_w: NDArray[np.float64],
    dirs_w: NDArray[np.float64],
    normals: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """Pixels that see dark print on any bag."""
    ink_px = np.zeros(gid.shape, bool)
    facing = _facing(normals, dirs_w)
    for i, (shape, bag_id) in enumerate(zip(bags, bag_ids, strict=True)):
        sel = finite & (gid == bag_id)
        if not sel.any():
            continue
        yaw = math.radians(shape.yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        p = pts_w[sel] * 1000.0 - [shape.offset_x_mm, shape.offset_y_mm, 0.0]
        n = facing[sel]
        along = (p[:, 0] * c + p[:, 1] * s) / (shape.length_mm / 2.0)
        across = (-p[:, 0] * s + p[:, 1] * c) / (shape.width_mm / 2.0)
        height = p[:, 2] / shape.height_mm
        n_along, n_across = n[:, 0] * c + n[:, 1] * s, -n[:, 0] * s + n[:, 1] * c
        top = n[:, 2] > 0.6
        side = ~top & (np.abs(n_across) >= np.abs(n_along))
        end = ~top & ~side
        faces = [
            (top, along, across),
            (side & (n_across > 0), along, height),
            (side & (n_across < 0), along, height),
            (end & (n_along > 0), across, height),
            (end & (n_along < 0), across, height),
        ]
        hit = np.zeros(len(p), bool)
        for patch in _print_layout(art, i):
            on, a, b = faces[patch.face]
            fa = (a - patch.centre[0] + patch.half[0]) / (2.0 * patch.half[0])
            fb = (b - patch.centre[1] + patch.half[1]) / (2.0 * patch.half[1])
            inside = on & (fa >= 0.0) & (fa < 1.0) & (fb >= 0.0) & (fb < 1.0)
            ga = np.clip((fa[inside] * patch.ink.shape[0]).astype(int), 0, patch.ink.shape[0] - 1)
            gb = np.clip((fb[inside] * patch.ink.shape[1]).astype(int), 0, patch.ink.shape[1] - 1)
            hit[np.flatnonzero(inside)[patch.ink[ga, gb]]] = True
        ink_px[sel] = hit
    return ink_px


def sparse_sieve(shape: tuple[int, ...], fill: float, rng: np.random.Generator) -> NDArray[np.bool_]:
    """Pixels a voxel-thinned, re-gridded cloud still fills: ``fill`` of them, on a jittered lattice."""
    h, w = shape[0], shape[1]
    period_u, period_v = rng.uniform(2.0, 3.5, 2)
    phase_u, phase_v = rng.uniform(0.0, 2.0 * math.pi, 2)
    lattice = (
        np.cos(2.0 * math.pi * np.arange(h) / period_v + phase_v)[:, None]
        * np.cos(2.0 * math.pi * np.arange(w) / period_u + phase_u)[None, :]
    )
    return rng.random((h, w)) < np.clip(fill * (1.0 + 0.8 * lattice), 0.0, 1.0)
