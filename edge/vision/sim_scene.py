"""The simulator's scenes: what stands on the belt and how the rig is built (`edge.vision.sim` renders them).

`random_scene` draws a realistic scene for the bench and the training data (a bag, neighbours, guards,
rail angle errors the pose does not know); `reference_scene` a calibration scene with a rigid reference
box; `scene_truth` is the ground truth a scene was built with.  Pure geometry: no ray casting here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from edge.vision.capture import D435I_640x480, Intrinsics
from edge.vision.scene import (
    BagShape,
    ReferenceBox,
    Surroundings,
    bag_truth_mm,
    bag_vertices,
    reference_truth_mm,
)
from edge.vision.sim_artefacts import SensorArtefacts


@dataclass(frozen=True)
class SceneSpec:
    """One scene: the bag under test, what surrounds it, and the rig as built (errors included)."""

    bag: BagShape
    surroundings: Surroundings = field(default_factory=Surroundings)
    radius_m: float = 0.55
    axis_height_m: float = 0.05
    angles_deg: tuple[float, ...] = (-60.0, 0.0, 60.0)
    angle_errors_deg: tuple[float, ...] = (0.0, 0.0, 0.0)  # true angle = nominal + error, unknown to the pose
    intrinsics: Intrinsics = D435I_640x480
    # A calibration scene: a rigid reference box stands where the bag would, and the bag is not rendered.
    reference: ReferenceBox | None = None
    # The camera reads depth as (1 + this) × the true depth: an uncalibrated D4xx is off by up to ~2 %.
    depth_scale_error: float = 0.0
    # Real stereo faults (holes on print, edge streaks, floor relief, sparse data); None: none.
    artefacts: SensorArtefacts | None = None


def random_bag(rng: np.random.Generator, *, warehouse: bool | None = None) -> BagShape:
    """A random bag: the paper's lab sizes or warehouse sizes, with a random soft shape."""
    if warehouse is None:
        warehouse = bool(rng.random() < 0.3)
    if warehouse:
        length = rng.uniform(320.0, 640.0)
        width = rng.uniform(240.0, min(450.0, length * 0.85))
        height = rng.uniform(110.0, 220.0)
    else:
        length = rng.uniform(150.0, 300.0)
        width = rng.uniform(130.0, min(240.0, length * 0.95 + 5.0))
        height = rng.uniform(70.0, 135.0)
    return shape_for(length, width, height, rng)


def shape_for(length_mm: float, width_mm: float, height_mm: float, rng: np.random.Generator) -> BagShape:
    """Random soft-bag shape parameters for the given intended extents."""
    bulge = rng.uniform(0.3, 0.5)
    above = height_mm * (1.0 - bulge)
    return BagShape(
        length_mm=length_mm,
        width_mm=width_mm,
        height_mm=height_mm,
        bulge_frac=bulge,
        bottom_tuck=rng.uniform(0.86, 0.96),
        shoulder_end_mm=min(rng.uniform(0.45, 0.95) * above, 0.3 * width_mm),
        shoulder_side_mm=min(rng.uniform(0.4, 0.9) * above, 0.3 * width_mm),
        shoulder_exp=rng.uniform(1.8, 2.8),
        corner_exp=rng.uniform(3.0, 6.0),
        top_sag_mm=rng.uniform(-4.0, 3.0),
        wrinkle_mm=rng.uniform(0.3, 1.5),
        wrinkle_phase=rng.uniform(0.0, 2.0 * math.pi),
    )


def radius_for(bag: BagShape) -> float:
    """A rail radius that frames this bag the way an integrator would size the rig."""
    return float(np.clip(0.42 + 0.75 * max(bag.length_mm, bag.width_mm * 1.3) / 1000.0, 0.5, 1.0))


def _fov_half_extent_m(spec: SceneSpec, height_m: float) -> tuple[float, float]:
    """Half extents (X, Y) of the top view's footprint at a height above the belt."""
    z = spec.axis_height_m + spec.radius_m - height_m
    intr = spec.intrinsics
    return z * (intr.width / 2.0) / intr.fx, z * (intr.height / 2.0) / intr.fy


def _half_extents_m(shape: BagShape) -> tuple[float, float]:
    """Half the footprint's extent along X and Y at its yaw, m."""
    yaw = math.radians(shape.yaw_deg)
    ex = 0.5 * (abs(math.cos(yaw)) * shape.length_mm + abs(math.sin(yaw)) * shape.width_mm) / 1000.0
    ey = 0.5 * (abs(math.sin(yaw)) * shape.length_mm + abs(math.cos(yaw)) * shape.width_mm) / 1000.0
    return ex, ey


def _placed(
    base: BagShape, cut: bool, fov_half_m: tuple[float, float], belt_w: float, rng: np.random.Generator
) -> tuple[BagShape, float]:
    """The bag off-centre but (unless ``cut``) fully inside the top view and between the guards; the
    belt widened where a bag cut across the belt needs it."""
    fx, fy = fov_half_m
    ex, ey = _half_extents_m(base)
    room_y = max(0.0, min(fy - ey - 0.03, belt_w / 2.0 - ey - 0.03))
    room_x = max(0.0, fx - ex - 0.05)
    if cut:
        if rng.random() < 0.7:
            off_x = float(rng.choice([-1.0, 1.0])) * (fx - ex + rng.uniform(0.12, 0.4) * 2.0 * ex)
            off_y = float(rng.uniform(-room_y, room_y)) * 0.5
        else:
            off_x = float(rng.uniform(-room_x, room_x)) * 0.5
            off_y = float(rng.choice([-1.0, 1.0])) * (fy - ey + rng.uniform(0.15, 0.4) * 2.0 * ey)
            belt_w = max(belt_w, 2.0 * (abs(off_y) + ey) + 0.1)
    else:
        off_x = float(rng.uniform(-1.0, 1.0)) * min(room_x, 0.08)
        off_y = float(rng.uniform(-1.0, 1.0)) * min(room_y, 0.06)
    return replace(base, offset_x_mm=off_x * 1000.0, offset_y_mm=off_y * 1000.0), belt_w


def _neighbours(base: BagShape, cut: bool, rng: np.random.Generator) -> list[BagShape]:
    """Up to one bag on each side along the belt; a bag pushed off the station has its neighbour on
    the far side, not at the centre."""
    neighbours: list[BagShape] = []
    for side in (-1.0, 1.0):
        toward_centre = cut and side * base.offset_x_mm < 0
        if rng.random() < 0.45 and not toward_centre:
            nb = random_bag(rng, warehouse=base.length_mm > 320.0)
            nb = replace(nb, yaw_deg=float(rng.uniform(-15.0, 15.0)) + float(rng.choice([0.0, 90.0])))
            gap = rng.uniform(0.04, 0.25)
            n_ex = _half_extents_m(nb)[0]
            b_ex = _half_extents_m(base)[0]
            x = base.offset_x_mm / 1000.0 + side * (b_ex + gap + n_ex)
            y = float(rng.uniform(-0.05, 0.05))
            neighbours.append(replace(nb, offset_x_mm=x * 1000.0, offset_y_mm=y * 1000.0))
    return neighbours


def random_scene(
    rng: np.random.Generator,
    *,
    cut: bool | None = None,
    bag: BagShape | None = None,
    angles_deg: tuple[float, ...] = (-60.0, 0.0, 60.0),
    max_angle_error_deg: float = 1.5,
    radius_m: float | None = None,
    axis_height_m: float | None = None,
) -> SceneSpec:
    """A random, realistic station scene.  ``cut=True`` puts the bag partly out of the top view.

    The rig's radius and axis height are random (sized to the bag) unless given: a station with a
    fixed rig passes its own, so that placements (in view, or cut by the top view's edge) are made
    for the camera it really has."""
    if cut is None:
        cut = bool(rng.random() < 0.15)
    base = bag if bag is not None else random_bag(rng)
    if bag is None:
        base = replace(base, yaw_deg=float(rng.uniform(-90.0, 90.0)))
    radius = radius_for(base) * float(rng.uniform(0.95, 1.08))
    axis_h = float(rng.uniform(0.02, 0.12))
    radius = radius if radius_m is None else radius_m  # drawn anyway: the same stream either way
    axis_h = axis_h if axis_height_m is None else axis_height_m
    belt_w = float(np.clip(max(base.width_mm, base.length_mm) / 1000.0 + rng.uniform(0.15, 0.45), 0.5, 1.3))
    spec0 = SceneSpec(bag=base, radius_m=radius, axis_height_m=axis_h, angles_deg=angles_deg)
    fx, fy = _fov_half_extent_m(spec0, base.height_mm / 1000.0)
    if bag is None:
        base, belt_w = _placed(base, cut, (fx, fy), belt_w, rng)
    neighbours = _neighbours(base, cut, rng)
    surroundings = Surroundings(
        belt_width_m=belt_w,
        guard_height_m=float(rng.uniform(0.04, 0.16)),
        floor_z_m=-float(rng.uniform(0.6, 0.9)),
        frame_post_x_m=float(rng.uniform(0.6, 1.0)) * max(1.0, radius / 0.6),
        neighbours=tuple(neighbours),
    )
    errors = tuple(float(rng.uniform(-max_angle_error_deg, max_angle_error_deg)) for _ in angles_deg)
    return replace(spec0, bag=base, surroundings=surroundings, angle_errors_deg=errors)


def reference_scene(
    box: ReferenceBox,
    *,
    radius_m: float = 0.55,
    axis_height_m: float = 0.05,
    angles_deg: tuple[float, ...] = (-60.0, 0.0, 60.0),
    angle_errors_deg: tuple[float, ...] = (0.0, 0.0, 0.0),
    belt_width_m: float = 0.7,
) -> SceneSpec:
    """A calibration scene: the reference box on an otherwise empty belt, the rig as built.

    ``radius_m``, ``axis_height_m`` and ``angle_errors_deg`` are the rig's *true* geometry, which the
    recorded poses do not know; calibration has to recover them.
    """
    if len(angle_errors_deg) != len(angles_deg):
        raise ValueError(f"{len(angle_errors_deg)} angle errors for {len(angles_deg)} angles")
    stand_in = BagShape(
        box.length_mm, box.width_mm, box.height_mm, box.yaw_deg, box.offset_x_mm, box.offset_y_mm
    )
    return SceneSpec(
        bag=stand_in,
        surroundings=Surroundings(belt_width_m=belt_width_m),
        radius_m=radius_m,
        axis_height_m=axis_height_m,
        angles_deg=angles_deg,
        angle_errors_deg=angle_errors_deg,
        reference=box,
    )


def scene_truth(spec: SceneSpec) -> dict[str, Any]:
    """Ground truth for the bag under test: its own extents, plus how the scene was built."""
    obj: BagShape | ReferenceBox
    if spec.reference is not None:
        obj = spec.reference
        truth: dict[str, Any] = reference_truth_mm(spec.reference)
        truth["reference"] = True
    else:
        obj = spec.bag
        truth = bag_truth_mm(spec.bag, bag_vertices(spec.bag)[0])  # no Open3D in the station shell
    truth.update(
        {
            "offset_x_mm": obj.offset_x_mm,
            "offset_y_mm": obj.offset_y_mm,
            "radius_m": spec.radius_m,
            "axis_height_m": spec.axis_height_m,
            "angle_errors_deg": list(spec.angle_errors_deg),
            "neighbours": len(spec.surroundings.neighbours),
        }
    )
    return truth
