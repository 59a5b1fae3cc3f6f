"""Scene geometry for the simulator: a soft grain bag, the belt, side guards, the rig frame, the floor.

The bag is built as stacked rounded-rectangle slices whose half-extents follow a pillow profile:
tucked in where it meets the belt, bulging at about 40 % of its height, rounding into a flat top
through a shoulder, with small wrinkles.  Its true extents are read off the finished mesh, so the
ground truth is the geometry itself, not the parameters that shaped it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # Open3D only where a mesh is built: the station's shell computes truth without it
    import open3d as o3d


@dataclass(frozen=True)
class BagShape:
    """A pillow-shaped bag.  Sizes are the intended outer extents; the mesh's own extents are the truth."""

    length_mm: float
    width_mm: float
    height_mm: float
    yaw_deg: float = 0.0
    offset_x_mm: float = 0.0
    offset_y_mm: float = 0.0
    bulge_frac: float = 0.4  # height of the widest slice, as a fraction of the height
    bottom_tuck: float = 0.9  # footprint at the belt relative to the bulge
    shoulder_end_mm: float = 35.0  # horizontal inset of the top at the ends (along the length)
    shoulder_side_mm: float = 30.0  # ... and at the sides (along the width)
    shoulder_exp: float = 2.0  # 2 = elliptical shoulder; larger = squarer
    corner_exp: float = 4.0  # footprint superellipse exponent (2 = ellipse, large = rectangle)
    top_sag_mm: float = 0.0  # positive: the middle of the top sits lower than its rim
    wrinkle_mm: float = 0.8
    wrinkle_phase: float = 0.0


@dataclass(frozen=True)
class Surroundings:
    """Everything at the station that is not the bag under test."""

    belt_width_m: float = 0.9
    guard_height_m: float = 0.08
    guard_thickness_m: float = 0.02
    floor_z_m: float = -0.8
    frame_post_x_m: float = 0.75
    neighbours: tuple[BagShape, ...] = field(default_factory=tuple)


def _profile(
    t: NDArray[np.float64], shape: BagShape, shoulder_mm: float, half_mm: float
) -> NDArray[np.float64]:
    """Half-extent (mm) of the slice at relative height t in [0, 1] for one axis."""
    tb = shape.bulge_frac
    out = np.empty_like(t)
    low = t <= tb
    # Below the bulge: from the tucked footprint up to the full bulge, a quarter-sine blend.
    s_low = shape.bottom_tuck + (1.0 - shape.bottom_tuck) * np.sin(0.5 * math.pi * t[low] / tb) ** 0.6
    out[low] = half_mm * s_low
    # Above: a superelliptic shoulder that meets the flat top with a horizontal tangent.
    tau = np.clip((t[~low] - tb) / (1.0 - tb), 0.0, 1.0)
    p = shape.shoulder_exp
    inset = shoulder_mm * (1.0 - (1.0 - tau**p) ** (1.0 / p))
    out[~low] = half_mm - inset
    return out


def bag_mesh(
    shape: BagShape, n_around: int = 144, n_side: int = 40, n_top: int = 14
) -> o3d.geometry.TriangleMesh:
    """Triangle mesh of the bag in world coordinates (on the belt, yawed and offset)."""
    import open3d as o3d

    world, tris = bag_vertices(shape, n_around, n_side, n_top)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(world), o3d.utility.Vector3iVector(tris))
    mesh.compute_triangle_normals()
    return mesh


def bag_vertices(
    shape: BagShape, n_around: int = 144, n_side: int = 40, n_top: int = 14
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """`bag_mesh`'s vertices (world coordinates, m) and triangles, as arrays."""
    h_mm = shape.height_mm
    tb = shape.bulge_frac
    # Denser slices near the shoulder, where the surface turns fastest.
    u = np.linspace(0.0, 1.0, n_side)
    t = np.where(u < 0.4, tb * u / 0.4, tb + (1.0 - tb) * np.sin(0.5 * math.pi * (u - 0.4) / 0.6))
    phi = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / shape.corner_exp
    ux = np.sign(c) * np.abs(c) ** e
    uy = np.sign(s) * np.abs(s) ** e
    a = _profile(t, shape, shape.shoulder_end_mm, shape.length_mm / 2.0)
    b = _profile(t, shape, shape.shoulder_side_mm, shape.width_mm / 2.0)
    wr = shape.wrinkle_mm * (
        np.sin(7.0 * phi[None, :] + shape.wrinkle_phase) * np.sin(math.pi * t[:, None]) * 0.6
        + np.sin(13.0 * phi[None, :] + 2.0 * shape.wrinkle_phase + 5.0 * t[:, None]) * 0.4
    )
    xs = (a[:, None] + wr) * ux[None, :]
    ys = (b[:, None] + wr) * uy[None, :]
    zs = np.repeat((t * h_mm)[:, None], n_around, axis=1)
    rings = [np.stack([xs[i], ys[i], zs[i]], axis=1) for i in range(n_side)]
    # Top cap: concentric rings from the rim to the centre, sagging (or doming) by top_sag_mm.
    rim = rings[-1]
    for k in range(1, n_top):
        f = 1.0 - k / n_top
        ring = rim.copy()
        ring[:, :2] *= f
        ring[:, 2] = h_mm - shape.top_sag_mm * (1.0 - f**2)
        rings.append(ring)
    verts = np.concatenate([*rings, [[0.0, 0.0, h_mm - shape.top_sag_mm]], [[0.0, 0.0, 0.0]]])
    n_rings = len(rings)
    top_c, bot_c = n_rings * n_around, n_rings * n_around + 1
    tris: list[NDArray[np.int64]] = []
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    for r in range(n_rings - 1):
        a0, a1 = r * n_around + j, r * n_around + jn
        b0, b1 = (r + 1) * n_around + j, (r + 1) * n_around + jn
        tris.append(np.stack([a0, a1, b1], axis=1))
        tris.append(np.stack([a0, b1, b0], axis=1))
    last = (n_rings - 1) * n_around
    tris.append(np.stack([last + j, last + jn, np.full(n_around, top_c)], axis=1))
    tris.append(np.stack([jn, j, np.full(n_around, bot_c)], axis=1))
    yaw = math.radians(shape.yaw_deg)
    rot = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    )
    world = (verts @ rot.T + [shape.offset_x_mm, shape.offset_y_mm, 0.0]) / 1000.0
    return world, np.concatenate(tris).astype(np.int32)


def bag_truth_mm(shape: BagShape, mesh: o3d.geometry.TriangleMesh | NDArray[np.float64]) -> dict[str, float]:
    """The bag's own extents (mm), measured on its mesh (or `bag_vertices`' vertices) in the bag's
    frame, with L ≥ W."""
    world = np.asarray(mesh) if isinstance(mesh, np.ndarray) else np.asarray(mesh.vertices)
    v = world * 1000.0 - [shape.offset_x_mm, shape.offset_y_mm, 0.0]
    yaw = math.radians(shape.yaw_deg)
    along = v[:, 0] * math.cos(yaw) + v[:, 1] * math.sin(yaw)
    across = -v[:, 0] * math.sin(yaw) + v[:, 1] * math.cos(yaw)
    ext_a, ext_b = float(np.ptp(along)), float(np.ptp(across))
    length, width = max(ext_a, ext_b), min(ext_a, ext_b)
    yaw_l = shape.yaw_deg if ext_a >= ext_b else shape.yaw_deg + 90.0
    yaw_l = (yaw_l + 90.0) % 180.0 - 90.0
    return {"length_mm": length, "width_mm": width, "height_mm": float(v[:, 2].max()), "yaw_deg": yaw_l}


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> o3d.geometry.TriangleMesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    m.translate((x0, y0, z0))
    return m


def surroundings_meshes(s: Surroundings) -> list[o3d.geometry.TriangleMesh]:
    """Belt (top at z = 0), side guards, frame posts and floor."""
    half = s.belt_width_m / 2.0
    g = s.guard_thickness_m
    parts = [
        _box(-3.0, 3.0, -half, half, -0.05, 0.0),  # belt
        _box(-3.0, 3.0, -half - g, -half, -0.05, s.guard_height_m),  # guards
        _box(-3.0, 3.0, half, half + g, -0.05, s.guard_height_m),
        _box(-4.0, 4.0, -4.0, 4.0, s.floor_z_m - 0.02, s.floor_z_m),  # floor
    ]
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            x, y = sx * s.frame_post_x_m, sy * (half + 0.12)
            parts.append(_box(x - 0.03, x + 0.03, y - 0.03, y + 0.03, s.floor_z_m, 0.35))
    return parts


@dataclass(frozen=True)
class ReferenceBox:
    """A rigid calibration box with crisp edges and a flat top, measured by hand (mm)."""

    length_mm: float
    width_mm: float
    height_mm: float
    yaw_deg: float = 0.0
    offset_x_mm: float = 0.0
    offset_y_mm: float = 0.0


def reference_box_mesh(box: ReferenceBox) -> o3d.geometry.TriangleMesh:
    """Triangle mesh of the box standing on the belt, yawed and offset (world coordinates)."""
    import open3d as o3d

    lx, wy, hz = box.length_mm / 1000.0, box.width_mm / 1000.0, box.height_mm / 1000.0
    mesh = o3d.geometry.TriangleMesh.create_box(lx, wy, hz)
    mesh.translate((-lx / 2.0, -wy / 2.0, 0.0))
    yaw = math.radians(box.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    mesh.rotate(rot, center=(0.0, 0.0, 0.0))
    mesh.translate((box.offset_x_mm / 1000.0, box.offset_y_mm / 1000.0, 0.0))
    mesh.compute_triangle_normals()
    return mesh


def reference_truth_mm(box: ReferenceBox) -> dict[str, float]:
    """The box's extents with L ≥ W, and the yaw of its length axis in (-90, 90]."""
    length, width = max(box.length_mm, box.width_mm), min(box.length_mm, box.width_mm)
    yaw = box.yaw_deg if box.length_mm >= box.width_mm else box.yaw_deg + 90.0
    return {
        "length_mm": length,
        "width_mm": width,
        "height_mm": box.height_mm,
        "yaw_deg": (yaw + 90.0) % 180.0 - 90.0,
    }
