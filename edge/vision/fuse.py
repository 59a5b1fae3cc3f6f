"""Fusion: level each view against the belt (absorbing rail angle error), then stack the views."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge.errors import PipelineError
from edge.vision.frames import ViewPoints
from edge.vision.plane import ransac_plane
from edge.vision.pose import rotate_about_x_in_place, rotation_about_axis
from edge.vision.rows import rows
from edge.vision.stats import median


@dataclass(frozen=True)
class ViewCorrection:
    """How far one view was moved to sit on the belt: a roll about the rail axis and a lift."""

    angle_deg: float
    roll_deg: float
    lift_mm: float
    belt_points: int


def level_view(
    view: ViewPoints,
    axis_height_m: float,
    band_m: float,
    tolerance_m: float,
    max_roll_deg: float,
    rng: np.random.Generator,
    near: NDArray[np.bool_] | None = None,
) -> ViewCorrection:
    """Rotate the view about the rail axis (and lift it) so its own belt is the plane z = 0.

    The rail turns about one axis, so its angle error shows as a roll of the belt about X in that
    view alone; each view is corrected independently, the top view included.  ``near``: the points
    within ``band_m`` of z = 0, when the caller has them already.
    """
    if near is None:
        near = np.abs(view.world[:, 2]) < band_m
    if int(near.sum()) < 200:
        return ViewCorrection(view.angle_deg, 0.0, 0.0, int(near.sum()))
    belt = rows(view.world, near)
    plane = ransac_plane(belt, tolerance_m, rng)
    roll = plane.tilt_about_x_deg
    if abs(roll) > max_roll_deg:
        raise PipelineError(
            f"view at {view.angle_deg:g} deg: belt is rolled {roll:.2f} deg about the rail axis "
            f"(more than the {max_roll_deg:g} deg a rail error can explain); check the pose or calibration"
        )
    fix = rotation_about_axis(roll, axis_height_m)
    on_belt = near.copy()
    on_belt[near] = np.abs(plane.height_m(belt)) < tolerance_m
    rotate_about_x_in_place(fix, view.world)  # transform_points(fix, view.world), in place
    view.camera_to_world = fix @ view.camera_to_world
    # After the roll, the belt's remaining height error is a lift along Z.
    on_belt_z = view.world[:, 2].compress(on_belt)
    lift = float(np.clip(-median(on_belt_z), -band_m, band_m)) if on_belt_z.size else 0.0
    view.world[:, 2] += lift
    view.camera_to_world[2, 3] += lift
    return ViewCorrection(view.angle_deg, roll, lift * 1000.0, int(on_belt.sum()))


@dataclass
class FusedCloud:
    """All views' points in the world frame, with where each came from."""

    points: NDArray[np.float32]
    range_m: NDArray[np.float32]  # camera Z of each point: what its depth noise follows
    starts: tuple[int, ...]  # where each view's points begin, then the end: view i is starts[i]:starts[i + 1]
    # Each view's pixel columns and rows (its `ViewPoints.u`, `.v`): stacked only when asked for, as
    # no stage after fusion reads them for the whole cloud (the views' own are read per view).
    pixels: tuple[tuple[NDArray[np.int32], NDArray[np.int32]], ...] = ()

    @functools.cached_property
    def u(self) -> NDArray[np.int32]:
        """Each point's pixel column in its view."""
        return np.concatenate([u for u, _ in self.pixels]) if self.pixels else np.zeros(0, np.int32)

    @functools.cached_property
    def v(self) -> NDArray[np.int32]:
        """Each point's pixel row in its view."""
        return np.concatenate([v for _, v in self.pixels]) if self.pixels else np.zeros(0, np.int32)

    def of_view(self, i: int) -> slice:
        """View ``i``'s points: the views are stacked in order, so they are this slice."""
        return slice(self.starts[i], self.starts[i + 1])


def fuse(views: list[ViewPoints]) -> FusedCloud:
    """Stack the views' world points."""
    if not views:
        raise PipelineError("fusion: no views")
    starts = tuple(int(x) for x in np.cumsum([0] + [v.world.shape[0] for v in views]))
    return FusedCloud(
        points=np.concatenate([v.world for v in views]),
        range_m=np.concatenate([v.cam[:, 2] for v in views]),
        starts=starts,
        pixels=tuple((v.u, v.v) for v in views),
    )
