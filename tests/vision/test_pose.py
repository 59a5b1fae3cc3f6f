"""Pose math of the rig: rigid, looks at the axis, and a rail error is a rotation about the axis."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from edge.vision.pose import rig_camera_to_world, rigid_problem, rotation_about_axis, transform_points

angles = st.floats(-90, 90, allow_nan=False)
radii = st.floats(0.25, 3.0, allow_nan=False)
heights = st.floats(-0.5, 2.0, allow_nan=False)


@given(angles, radii, heights)
def test_rig_pose_is_rigid_and_looks_at_the_axis(angle: float, radius: float, height: float) -> None:
    m = rig_camera_to_world(angle, radius, height)
    assert rigid_problem(m) is None
    # The optical axis (camera +Z) passes through the axis point (0, 0, h) at distance R.
    target = m[:3, 3] + m[:3, 2] * radius
    np.testing.assert_allclose(target, [0.0, 0.0, height], atol=1e-9)
    np.testing.assert_allclose(m[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)


@given(angles, st.floats(-5, 5, allow_nan=False), radii, heights)
def test_rail_error_is_a_rotation_about_the_axis(
    angle: float, err: float, radius: float, height: float
) -> None:
    # A positive rotation turns +Y toward +Z, i.e. toward smaller rail angles.
    moved = rig_camera_to_world(angle + err, radius, height)
    predicted = rotation_about_axis(-err, height) @ rig_camera_to_world(angle, radius, height)
    np.testing.assert_allclose(moved, predicted, atol=1e-9)


@given(angles, radii, heights, st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3))
def test_world_camera_round_trip(angle: float, radius: float, height: float, p: list[float]) -> None:
    m = rig_camera_to_world(angle, radius, height)
    pts = np.array([p])
    back = transform_points(np.linalg.inv(m), transform_points(m, pts))
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_rigid_problem_names_each_defect() -> None:
    m = np.eye(4)
    assert rigid_problem(m) is None
    assert "4×4" in str(rigid_problem(np.eye(3)))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    assert "NaN" in str(rigid_problem(bad))
    bad = np.eye(4)
    bad[3, 0] = 1
    assert "last row" in str(rigid_problem(bad))
    bad = np.eye(4) * 2
    bad[3, 3] = 1
    assert "orthonormal" in str(rigid_problem(bad))
    bad = np.diag([1.0, 1.0, -1.0, 1.0])
    assert "reflection" in str(rigid_problem(bad))


def test_the_fast_transforms_compute_what_transform_points_computes() -> None:
    from edge.vision.pose import rotate_about_x_in_place, rotation_about_axis, transform_xyz

    rng = np.random.default_rng(2)
    for dtype in (np.float32, np.float64):
        pts = rng.normal(size=(1000, 3)).astype(dtype)
        m = rig_camera_to_world(-60.0, 0.6, 0.05)
        x, y, z = (np.ascontiguousarray(pts[:, i]) for i in range(3))
        assert np.array_equal(transform_xyz(m, x, y, z), transform_points(m, pts))
        fix = rotation_about_axis(1.3, 0.05)
        moved = pts.copy()
        rotate_about_x_in_place(fix, moved)
        assert moved.dtype == dtype and np.array_equal(moved, transform_points(fix, pts))
    turn_about_z = np.eye(4)
    turn_about_z[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    with pytest.raises(ValueError, match="moves X"):
        rotate_about_x_in_place(turn_about_z, pts.copy())
