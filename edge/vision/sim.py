"""The simulated D435i at the station: ray-cast scenes with the camera's real faults.

A product module: `edge sim-scene` writes its captures, the detector trains on its views and the
simulated station uses it as its camera.  What it models, because the real camera does it:

- noise σ(z) = z²·0.08 px/(fx·B), part white and part spatially correlated, larger on slanted surfaces;
- 1 mm quantisation, a minimum range, no data past ~75° incidence, in stereo shadows (points the right
  imager cannot see) and in the left band the right imager does not overlap, sparse dropouts and holes;
- flying pixels at depth edges;
- rail angle errors the recorded pose does not know (the paper's main error source).

Real stereo depth has faults the views above lack, and a detector trained on clean renders does not
transfer to it (holes on print split a box in two, a sagging floor or sparse data hides it).  A scene
with ``artefacts`` (`SensorArtefacts`, off by default; `random_artefacts` draws a set) adds them:

- dark print on the bags: printed labels and logos on the top and the sides absorb the projector's
  pattern and have no texture of their own, so block matching fails there: most of the print's pixels
  have no depth, the rest are a sparse speckle of wrong matches (metres of disparity error are rare; a
  few centimetres along the ray are common);
- edge noise along the rays: a matching window that straddles a depth edge mixes both surfaces, so
  pixels up to half a window from the edge get a depth anywhere between foreground and background —
  a streak along each pixel's own viewing ray, wider and denser than the 3×3 flying pixels above;
- floors and belts that are not flat: a smooth low-frequency height field on every upward surface
  that is not a bag (belt, guard tops, floor), a few mm under the bag and growing to a few cm far out,
  as a belt on rollers or a stereo floor seen out to 2 m sags; the depth moves by the height over the
  ray's vertical component, what the camera sees of such a surface;
- sparse data: a voxel-thinned cloud re-gridded into an image fills only ~30-40 % of the pixels, in a
  regular-ish sieve (the voxel lattice aliased against the pixel grid).

The artefacts draw their randomness from generators seeded by `SensorArtefacts.seed` (and, per view,
the pose), never from the rng the caller passes: a scene without them renders bit-identically to
before, and turning them on does not move any other random draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.capture import Capture, CaptureFrame, Intrinsics, write_capture
from edge.vision.pose import Mat4, rig_camera_to_world
from edge.vision.scene import (
    bag_mesh,
    reference_box_mesh,
    surroundings_meshes,
)
from edge.vision.sim_artefacts import (
    SensorArtefacts,
    artefact_view_rng,
    edge_streaks,
    floor_relief_depth,
    print_mask,
    random_artefacts,
    sparse_sieve,
)
from edge.vision.sim_scene import (
    SceneSpec,
    radius_for,
    random_bag,
    random_scene,
    reference_scene,
    scene_truth,
    shape_for,
)

if TYPE_CHECKING:
    import open3d as o3d

BASELINE_M = 0.050
SUBPIXEL_RMS = 0.08
MIN_RANGE_M = 0.2
MAX_RANGE_M = 4.0
GRAZING_LIMIT_DEG = 75.0

__all__ = [
    "LabelBox",
    "PreparedScene",
    "SceneSpec",
    "SensorArtefacts",
    "SimView",
    "prepare_scene",
    "radius_for",
    "random_artefacts",
    "random_bag",
    "random_scene",
    "reference_scene",
    "render_view",
    "render_views",
    "scene_truth",
    "shape_for",
    "simulate_capture",
    "write_scene",
]


@dataclass(frozen=True)
class LabelBox:
    """A labelled box in pixels around the bag's measured pixels: `bag` when the whole bag is in the
    measured field, `bag_partial` when an image edge or the stereo no-data band cuts it."""

    label: str
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass
class SimView:
    """One rendered view."""

    angle_deg: float
    depth_m: NDArray[np.float32]
    intrinsics: Intrinsics
    boxes: list[LabelBox]
    camera_to_world: Mat4  # what the rig model believes (the recorded pose)
    true_camera_to_world: Mat4


class _Scene:
    """The ray-casting scene of a spec, with the geometry id of each bag."""

    def __init__(self, spec: SceneSpec) -> None:
        import open3d as o3d  # here, where the rays are cast: the simulated station's shell only plans

        self.scene = o3d.t.geometry.RaycastingScene()
        self.bag_ids: list[int] = []
        self.bag_vertices: list[NDArray[np.float64]] = []
        self.bag_mesh = bag_mesh(spec.bag) if spec.reference is None else reference_box_mesh(spec.reference)
        for i, shape in enumerate((spec.bag, *spec.surroundings.neighbours)):
            mesh = self.bag_mesh if i == 0 else bag_mesh(shape, n_around=96, n_side=24, n_top=8)
            self.bag_ids.append(self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh)))
            self.bag_vertices.append(np.asarray(mesh.vertices))
        for m in surroundings_meshes(spec.surroundings):
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))


def _tensor(rays: NDArray[np.float32]) -> o3d.core.Tensor:
    import open3d as o3d

    return o3d.core.Tensor.from_numpy(rays)


def _pixel_rays(intr: Intrinsics) -> NDArray[np.float64]:
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)


def _correlated_noise(
    rng: np.random.Generator, shape: tuple[int, int], sigma_px: float
) -> NDArray[np.float32]:
    """Unit-variance Gaussian noise, low-pass filtered to a correlation length of ``sigma_px``."""
    small = (max(8, shape[1] // 4), max(8, shape[0] // 4))
    white = rng.standard_normal((small[1], small[0])).astype(np.float32)
    blurred = np.asarray(cv2.GaussianBlur(white, (0, 0), sigma_px / 4.0), np.float32)
    blurred /= max(float(blurred.std()), 1e-6)
    return np.asarray(cv2.resize(blurred, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), np.float32)


@dataclass
class _Hits:
    """What the left imager's rays hit, per pixel."""

    t: NDArray[np.float64]  # distance along the ray (0 where nothing was hit)
    gid: NDArray[np.int64]  # geometry id
    normals: NDArray[np.float64]
    finite: NDArray[np.bool_]  # something was hit
    z: NDArray[np.float64]  # true depth
    pts_w: NDArray[np.float64]  # the hit points, world frame
    dirs_w: NDArray[np.float64]  # unit rays, world frame
    unit_cam_z: NDArray[np.float64]  # the rays' z component in the camera frame


def _cast(sc: _Scene, intr: Intrinsics, pose: Mat4) -> _Hits:
    dirs_cam = _pixel_rays(intr)
    norm = np.linalg.norm(dirs_cam, axis=-1, keepdims=True)
    unit_cam = dirs_cam / norm
    rot, origin = pose[:3, :3], pose[:3, 3]
    dirs_w = unit_cam @ rot.T
    rays = np.concatenate([np.broadcast_to(origin, dirs_w.shape), dirs_w], axis=-1).astype(np.float32)
    hit = sc.scene.cast_rays(_tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    finite = np.isfinite(t)
    t = np.where(finite, t, 0.0)
    return _Hits(
        t,
        gid,
        normals,
        finite,
        t * unit_cam[..., 2],
        origin + dirs_w * t[..., None],
        dirs_w,
        unit_cam[..., 2],
    )


def _stereo_valid(
    sc: _Scene,
    intr: Intrinsics,
    pose: Mat4,
    hits: _Hits,
    cos_inc: NDArray[np.float64],
    rng: np.random.Generator,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which pixels have depth (range, incidence, stereo shadow, the left band), and the left band."""
    z = hits.z
    valid = hits.finite & (z > MIN_RANGE_M) & (z < MAX_RANGE_M)
    # Incidence: no data near grazing, a soft fall-off before the hard limit.
    inc_deg = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
    p_lost = np.clip((inc_deg - (GRAZING_LIMIT_DEG - 8.0)) / 8.0, 0.0, 1.0)
    valid &= rng.random(z.shape) >= p_lost
    # Stereo: the right imager sits B along camera +X; it must see the point too.
    right = pose[:3, 3] + pose[:3, 0] * BASELINE_M
    to_pt = hits.pts_w - right
    dist = np.linalg.norm(to_pt, axis=-1)
    sel = valid.reshape(-1)
    rr = np.concatenate(
        [np.broadcast_to(right, to_pt.shape), to_pt / np.maximum(dist, 1e-9)[..., None]], axis=-1
    )
    rr_flat = rr.reshape(-1, 6)[sel].astype(np.float32)
    shadow = np.zeros(sel.shape, dtype=bool)
    if rr_flat.shape[0]:
        t_r = sc.scene.cast_rays(_tensor(np.ascontiguousarray(rr_flat)))["t_hit"].numpy()
        shadow[sel] = t_r < dist.reshape(-1)[sel] - 0.004
    valid &= ~shadow.reshape(z.shape)
    u_right = np.arange(intr.width)[None, :] - intr.fx * BASELINE_M / np.maximum(z, 1e-6)
    in_band = hits.finite & (u_right < 0.0)  # the left band the right imager does not overlap
    return valid & ~in_band, in_band


def _sensor_depth(
    spec: SceneSpec,
    z: NDArray[np.float64],
    valid: NDArray[np.bool_],
    cos_inc: NDArray[np.float64],
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The camera's depth and validity: noise, flying pixels, dropouts and holes."""
    intr = spec.intrinsics
    # Noise in disparity, mapped to depth: white + spatially correlated, worse on slanted surfaces.
    sigma = z**2 * SUBPIXEL_RMS / (intr.fx * BASELINE_M) / np.sqrt(np.clip(cos_inc, 0.25, 1.0))
    noise = 0.75 * rng.standard_normal(z.shape) + 0.66 * _correlated_noise(rng, z.shape, 6.0)
    depth = z * (1.0 + spec.depth_scale_error) + sigma * noise
    # Flying pixels: at depth steps, some pixels land between foreground and background.
    zf = np.where(valid, z, 0.0).astype(np.float32)
    zmax = cv2.dilate(zf, np.ones((3, 3), np.uint8))
    zmin = cv2.erode(np.where(valid, zf, 99.0).astype(np.float32), np.ones((3, 3), np.uint8))
    step = valid & ((zmax - zmin) > 0.03)
    fly = step & (rng.random(z.shape) < 0.35)
    mix = rng.random(z.shape)
    depth = np.where(fly, zmin + mix * (zmax - zmin), depth)
    # Dropouts: sparse pixels and a few small holes.
    valid = valid & (rng.random(z.shape) >= 0.004)
    holes = np.zeros(z.shape, np.uint8)
    for _ in range(int(rng.integers(2, 9))):
        cx, cy = int(rng.integers(0, intr.width)), int(rng.integers(0, intr.height))
        cv2.circle(holes, (cx, cy), int(rng.integers(2, 9)), 1, -1)
    return depth, valid & (holes == 0)


def _render_one(
    sc: _Scene, spec: SceneSpec, angle_deg: float, error_deg: float, rng: np.random.Generator
) -> SimView:
    intr = spec.intrinsics
    true_pose = rig_camera_to_world(angle_deg + error_deg, spec.radius_m, spec.axis_height_m)
    recorded = rig_camera_to_world(angle_deg, spec.radius_m, spec.axis_height_m)
    hits = _cast(sc, intr, true_pose)
    cos_inc = np.abs(np.sum(hits.normals * hits.dirs_w, axis=-1))
    valid, in_band = _stereo_valid(sc, intr, true_pose, hits, cos_inc, rng)
    z = hits.z
    art = spec.artefacts
    if art is not None and (art.floor_near_mm > 0.0 or art.floor_far_mm > 0.0):
        z = floor_relief_depth(
            sc.bag_ids, art, hits.gid, hits.finite, hits.t, hits.pts_w, hits.dirs_w, hits.normals,
            hits.unit_cam_z, z,
        )  # fmt: skip
    depth, valid = _sensor_depth(spec, z, valid, cos_inc, rng)
    art_rng = artefact_view_rng(art, angle_deg, error_deg) if art is not None else None
    if art is not None and art_rng is not None:
        if art.edge_streak_px > 0:
            depth = edge_streaks(depth, valid, z, art, art_rng)
        if art.print_patches > 0:
            bags = (spec.bag, *spec.surroundings.neighbours)
            ink = print_mask(
                bags, sc.bag_ids, art, hits.gid, hits.finite, hits.pts_w, hits.dirs_w, hits.normals
            )
            lost = ink & (art_rng.random(z.shape) < art.print_dropout)
            speckle = art_rng.standard_normal(z.shape) * (art.print_speckle_mm / 1000.0)
            depth = np.where(ink, depth + speckle, depth)
            valid &= ~lost
    depth_m = np.where(valid, np.round(depth * 1000.0) / 1000.0, 0.0).astype(np.float32)
    boxes = _label_boxes(sc, hits.gid, hits.finite, depth_m > 0, in_band, true_pose, intr)
    if art is not None and art_rng is not None and art.fill_fraction < 1.0:
        # After the labels: a sieve thins what the image shows without moving the bag's extent in it.
        depth_m = np.where(sparse_sieve(z.shape, art.fill_fraction, art_rng), depth_m, 0.0).astype(np.float32)
    return SimView(angle_deg, depth_m, intr, boxes, recorded, true_pose)


def _label_boxes(
    sc: _Scene,
    gid: NDArray[np.int64],
    finite: NDArray[np.bool_],
    measured: NDArray[np.bool_],
    in_band: NDArray[np.bool_],
    pose: Mat4,
    intr: Intrinsics,
) -> list[LabelBox]:
    """Boxes of every bag seen in the view, labelled by what the depth image can show.

    The box spans the bag's pixels that carry depth (``measured``): parts lost to the stereo band,
    shadows or grazing incidence are not in the image, so they are not in the box either.  A bag is
    `bag_partial` when the edge of the measured field cuts it: part of it projects outside the image
    (and its silhouette reaches that edge), part of it lies in the left band the right imager does not
    overlap (``in_band``, where a D4xx has no depth), or part of it is behind the camera.  A bag that
    runs into the no-data band looks the same whether or not the image edge would also cut it, and the
    pipeline treats the band as an edge of the view too, so both get the same label.
    """
    boxes: list[LabelBox] = []
    world_to_cam = np.linalg.inv(pose)
    for bag_id, verts in zip(sc.bag_ids, sc.bag_vertices, strict=True):
        silhouette = finite & (gid == bag_id)
        mask = silhouette & measured
        if int(mask.sum()) < 150:
            continue
        ys, xs = np.nonzero(mask)
        x0, x1, y0, y1 = float(xs.min()), float(xs.max() + 1), float(ys.min()), float(ys.max() + 1)
        if (x1 - x0) < 8 or (y1 - y0) < 8:
            continue
        sy, sx = np.nonzero(silhouette)
        touches = sx.min() <= 1 or sy.min() <= 1 or sx.max() >= intr.width - 2 or sy.max() >= intr.height - 2
        cam = verts @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        front = cam[:, 2] > 0.05
        u = intr.fx * cam[front, 0] / cam[front, 2] + intr.cx
        v = intr.fy * cam[front, 1] / cam[front, 2] + intr.cy
        outside = (u < -0.5) | (u > intr.width - 0.5) | (v < -0.5) | (v > intr.height - 0.5)
        cut = (bool(outside.any()) and touches) or bool(np.any(silhouette & in_band)) or not front.all()
        boxes.append(LabelBox("bag_partial" if cut else "bag", x0, y0, x1, y1))
    return boxes


def render_views(
    spec: SceneSpec, rng: np.random.Generator, angles_deg: tuple[float, ...] | list[float] | None = None
) -> list[SimView]:
    """Render the scene at each angle (the spec's by default) with the rig's angle errors applied."""
    sc = _Scene(spec)
    angles = tuple(spec.angles_deg if angles_deg is None else angles_deg)
    out = []
    for i, a in enumerate(angles):
        if not -90.0 <= a <= 90.0:
            raise ValueError(f"angle {a} deg is outside the rail's -90..90 deg")
        err = spec.angle_errors_deg[i] if i < len(spec.angle_errors_deg) else float(rng.uniform(-1.5, 1.5))
        out.append(_render_one(sc, spec, float(a), err, rng))
    return out


class PreparedScene:
    """A scene built once for ray casting, so a camera can render it view by view as the rig moves
    (``build=False``: built where it is first rendered, if it is; a camera rendering in another
    process builds it there)."""

    def __init__(self, spec: SceneSpec, *, build: bool = True) -> None:
        self.spec = spec
        self._built = _Scene(spec) if build else None

    @property
    def _scene(self) -> _Scene:
        if self._built is None:
            self._built = _Scene(spec=self.spec)
        return self._built


def prepare_scene(spec: SceneSpec) -> PreparedScene:
    """Build the ray-casting scene of ``spec`` (the costly part of rendering, done once per bag)."""
    return PreparedScene(spec)


def render_view(
    prepared: PreparedScene, angle_deg: float, true_angle_deg: float, rng: np.random.Generator
) -> SimView:
    """One view as the camera sees it from ``true_angle_deg``, recorded as taken at ``angle_deg``."""
    for label, a in (("angle", angle_deg), ("true angle", true_angle_deg)):
        if not math.isfinite(a) or not -90.0 - 5.0 <= a <= 90.0 + 5.0:
            raise ValueError(f"{label} {a:g} deg is outside the rail's -90..90 deg")
    error_deg = float(true_angle_deg - angle_deg)
    return _render_one(prepared._scene, prepared.spec, float(angle_deg), error_deg, rng)


def simulate_capture(spec: SceneSpec, rng: np.random.Generator, *, with_pose: bool = True) -> Capture:
    """A capture of the scene, as the station would record it (recorded poses, not the true ones)."""
    views = render_views(spec, rng)
    frames = [
        CaptureFrame(
            angle_deg=v.angle_deg,
            depth_m=v.depth_m,
            camera_to_world=v.camera_to_world if with_pose else None,
            timestamp=float(i) * 1.5,
            name=f"depth_{v.angle_deg:+.0f}.png".replace("+", ""),
        )
        for i, v in enumerate(views)
    ]
    return Capture(intrinsics=spec.intrinsics, frames=frames)


def write_scene(out_dir: str | Path, spec: SceneSpec, seed: int) -> Path:
    """Render ``spec`` and write it as an edge-capture/1 directory with `truth.json` beside it."""
    import json

    rng = np.random.default_rng(seed)
    d = write_capture(out_dir, simulate_capture(spec, rng))
    truth = scene_truth(spec)
    truth["seed"] = seed
    (Path(d) / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return Path(d)
