"""The simulated D435i: deterministic, with the real camera's noise, holes and labels."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.frames import PixelBox, deproject
from edge.vision.plane import fit_plane_lsq
from edge.vision.sim import (
    BASELINE_M,
    SUBPIXEL_RMS,
    random_scene,
    render_views,
    scene_truth,
)
from tests.conftest import rendered


def test_render_is_deterministic_per_seed() -> None:
    a = render_views(random_scene(np.random.default_rng(4)), np.random.default_rng(4))
    b = render_views(random_scene(np.random.default_rng(4)), np.random.default_rng(4))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.depth_m, y.depth_m)


def test_depth_is_quantised_and_has_the_left_band_and_dropouts() -> None:
    _, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    top = capture.frames[1].depth_m
    valid = top[top > 0]
    np.testing.assert_allclose(valid * 1000, np.round(valid * 1000), atol=1e-3)
    # No data left of fx·B/z: the right imager does not see there (z: the farthest depth in that row).
    for row in range(100, 380, 20):
        far = float(top[row].max())
        assert not top[row, : int(capture.intrinsics.fx * BASELINE_M / far) - 1].any()
    assert 0.75 < float((top > 0).mean()) < 0.99


def test_belt_noise_follows_the_d435_rms_formula() -> None:
    spec, capture, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    fr = capture.frames[1]
    assert fr.camera_to_world is not None
    vp = deproject(fr, capture.intrinsics, fr.camera_to_world, [PixelBox(0, 0, 640, 480)], 0.15, 2.5)
    belt = vp.world[
        (np.abs(vp.world[:, 2]) < 0.03) & (np.abs(vp.world[:, 1]) < 0.2) & (vp.world[:, 0] > 0.25)
    ]
    assert belt.shape[0] > 2000
    normal, d = fit_plane_lsq(belt)
    resid = belt @ normal + d
    z = spec.radius_m + spec.axis_height_m
    expected = z**2 * SUBPIXEL_RMS / (capture.intrinsics.fx * BASELINE_M)
    sigma = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))  # robust to a neighbour's foot
    assert 0.6 * expected < sigma < 1.6 * expected


def test_labels_mark_whole_and_cut_bags() -> None:
    rng = np.random.default_rng(31)
    spec = random_scene(rng, cut=True)
    views = render_views(spec, rng)
    assert any(b.label == "bag_partial" for b in views[1].boxes)
    spec, _, _ = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    views = render_views(spec, np.random.default_rng(0))
    station = [b for b in views[1].boxes if b.x0 < 320 < b.x1 and b.y0 < 240 < b.y1]
    assert len(station) == 1 and station[0].label == "bag"


def test_truth_is_the_mesh_extent_close_to_the_asked_size() -> None:
    spec, _, truth = rendered(240.0, 180.0, 100.0, 0.0, seed=11)
    assert truth["length_mm"] == pytest.approx(240, abs=4)
    assert truth["width_mm"] == pytest.approx(180, abs=4)
    assert truth["height_mm"] == pytest.approx(100, abs=6)
    assert scene_truth(spec) == truth


def test_bad_angle_is_refused() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"outside the rail's -90\.\.90 deg"):
        render_views(random_scene(rng), rng, angles_deg=[0.0, 100.0])


def test_labels_follow_the_measured_field() -> None:
    # Held-out scene 0 of `edge bench detector`: at -60 deg the bag lies inside the image but runs
    # into the left band where the D4xx has no depth, so it is cut as far as the image can show.
    from edge.vision.detector.dataset import scene_angles_deg

    rng = np.random.default_rng(424_242)
    cut = True if rng.random() < 0.3 else None
    spec = random_scene(rng, cut=cut)
    views = render_views(spec, rng, angles_deg=scene_angles_deg(rng, cut))
    (bag,) = views[0].boxes
    assert bag.label == "bag_partial" and bag.x0 > 20
    for view in views:
        for b in view.boxes:  # every box is tight on pixels with depth: its edge rows/columns have data
            d = view.depth_m[int(b.y0) : int(b.y1), int(b.x0) : int(b.x1)]
            assert d[:, 0].any() and d[:, -1].any() and d[0].any() and d[-1].any()
