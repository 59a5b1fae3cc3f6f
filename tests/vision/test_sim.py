"""The simulated D435i: deterministic, with the real camera's noise, holes and labels."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from edge.vision.frames import PixelBox, deproject
from edge.vision.plane import fit_plane_lsq
from edge.vision.sim import (
    BASELINE_M,
    SUBPIXEL_RMS,
    SensorArtefacts,
    SimView,
    _floor_relief_m,
    random_artefacts,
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


# Real stereo artefacts (SensorArtefacts): off by default, each doing what it models.


def _scene_views(seed: int, artefacts: SensorArtefacts | None, angles: list[float]) -> list[SimView]:
    rng = np.random.default_rng(seed)
    spec = replace(random_scene(rng, cut=False), artefacts=artefacts)
    return render_views(spec, rng, angles_deg=angles)


def _in_boxes(view: SimView, margin_px: int = 0) -> np.ndarray:
    mask = np.zeros(view.depth_m.shape, bool)
    for b in view.boxes:
        mask[
            max(0, int(b.y0) - margin_px) : int(b.y1) + margin_px,
            max(0, int(b.x0) - margin_px) : int(b.x1) + margin_px,
        ] = True
    return mask


def test_artefacts_off_render_exactly_as_without_the_field() -> None:
    # The default scene stream and its renders are what the accuracy bench and calibrations rely on.
    rng_a, rng_b, rng_c = (np.random.default_rng(11) for _ in range(3))
    spec = random_scene(rng_a, cut=False)
    assert spec.artefacts is None
    assert random_scene(rng_b, cut=False) == spec == random_scene(rng_c, cut=False)
    plain = render_views(spec, rng_a)
    all_off = render_views(replace(spec, artefacts=SensorArtefacts(seed=5)), rng_b)
    on = render_views(
        replace(spec, artefacts=SensorArtefacts(seed=5, print_patches=3, fill_fraction=0.4)), rng_c
    )
    for a, b in zip(plain, all_off, strict=True):
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        assert a.boxes == b.boxes
    # Turning artefacts on draws nothing from the scene's rng: the stream goes on where it would have.
    assert rng_a.bit_generator.state == rng_b.bit_generator.state == rng_c.bit_generator.state
    assert any(not np.array_equal(a.depth_m, c.depth_m) for a, c in zip(plain, on, strict=True))


def test_artefacts_are_deterministic_per_seed_and_differ_between_seeds() -> None:
    a = _scene_views(12, SensorArtefacts(seed=1, print_patches=3, edge_streak_px=4), [0.0])[0]
    b = _scene_views(12, SensorArtefacts(seed=1, print_patches=3, edge_streak_px=4), [0.0])[0]
    c = _scene_views(12, SensorArtefacts(seed=2, print_patches=3, edge_streak_px=4), [0.0])[0]
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_dark_print_leaves_holes_on_the_bags_only() -> None:
    plain = _scene_views(13, None, [0.0, 60.0])
    printed = _scene_views(13, SensorArtefacts(seed=4, print_patches=4, print_dropout=1.0), [0.0, 60.0])
    holes_total = 0
    for p, q in zip(plain, printed, strict=True):
        holes = (p.depth_m > 0) & (q.depth_m == 0)
        holes_total += int(holes.sum())
        assert not np.any(holes & ~_in_boxes(p)), "print lost pixels off the bags"
        same = ~_in_boxes(p)
        np.testing.assert_array_equal(p.depth_m[same], q.depth_m[same])
    assert holes_total > 500


def test_dark_print_that_still_matches_is_a_noisy_speckle() -> None:
    plain = _scene_views(13, None, [0.0])[0]
    speckled = _scene_views(13, SensorArtefacts(seed=4, print_patches=4, print_dropout=0.0), [0.0])[0]
    both = (plain.depth_m > 0) & (speckled.depth_m > 0)
    moved = both & (np.abs(plain.depth_m - speckled.depth_m) > 0.0015)
    assert moved.sum() > 300 and not np.any(moved & ~_in_boxes(plain))
    spread_mm = 1000.0 * float(np.std((speckled.depth_m - plain.depth_m)[moved]))
    assert 8.0 < spread_mm < 30.0  # print_speckle_mm = 15 (the default)


def test_edge_streaks_smear_pixels_along_the_rays_next_to_depth_edges() -> None:
    plain = _scene_views(14, None, [0.0])[0]
    streaked = _scene_views(14, SensorArtefacts(seed=4, edge_streak_px=5, edge_streak_prob=0.8), [0.0])[0]
    assert np.array_equal(plain.depth_m > 0, streaked.depth_m > 0)  # depth moves, no pixel is lost
    moved = np.abs(plain.depth_m - streaked.depth_m) > 0.01
    assert moved.sum() > 1500
    d = plain.depth_m.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    step = (d > 0) & ((cv2.dilate(d, k) - cv2.erode(np.where(d > 0, d, 99.0).astype(np.float32), k)) > 0.03)
    near_edge = cv2.dilate(step.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    assert not np.any(moved & ~near_edge)
    # Between the two surfaces: never nearer than the nearest nor farther than the farthest around.
    lo = cv2.erode(np.where(d > 0, d, 99.0).astype(np.float32), np.ones((11, 11), np.uint8)) - 0.01
    hi = cv2.dilate(d, np.ones((11, 11), np.uint8)) + 0.01
    assert np.all((streaked.depth_m[moved] >= lo[moved]) & (streaked.depth_m[moved] <= hi[moved]))


def test_floor_relief_is_mm_under_the_bag_and_cm_far_out() -> None:
    art = SensorArtefacts(seed=6, floor_near_mm=3.0, floor_far_mm=30.0)
    plain = _scene_views(15, None, [0.0])
    relief = _scene_views(15, art, [0.0])
    top_p, top_r = plain[0], relief[0]
    belt = (top_p.depth_m > 0) & (top_r.depth_m > 0) & ~_in_boxes(top_p, 10)
    diff_mm = 1000.0 * (top_r.depth_m - top_p.depth_m)[belt]
    assert 0.5 < float(np.std(diff_mm)) < 10.0  # the belt under the station: a few mm
    # The bags are not moved: pixels well above the belt keep their depth (but a flying pixel or two
    # at their edges, where the belt's depth is mixed in).
    raised = (top_p.depth_m > 0) & (top_p.depth_m < float(np.median(top_p.depth_m[belt])) - 0.03)
    raised &= _in_boxes(top_p, -8) & (top_r.depth_m > 0)
    assert raised.sum() > 1000
    assert float(np.mean(top_p.depth_m[raised] == top_r.depth_m[raised])) > 0.999
    # The relief itself: RMS floor_near_mm at the station, floor_far_mm from 1.5 m out.
    rng = np.random.default_rng(0)
    near_xy, far_xy = rng.uniform(-0.1, 0.1, (2, 4000)), rng.uniform(1.6, 2.5, (2, 4000))
    assert 1000.0 * float(np.std(_floor_relief_m(art, *near_xy))) == pytest.approx(3.0, rel=0.5)
    assert 1000.0 * float(np.std(_floor_relief_m(art, *far_xy))) == pytest.approx(30.0, rel=0.5)
    # Smooth: neighbouring belt pixels move together (a relief, not noise).
    shift = np.where(belt.reshape(top_p.depth_m.shape), top_r.depth_m - top_p.depth_m, np.nan)
    step = np.abs(np.diff(shift, axis=1))
    assert float(np.nanmedian(step)) < 0.2 * float(np.nanstd(shift))


def test_sparse_data_keeps_a_third_of_the_pixels_and_the_labels() -> None:
    plain = _scene_views(16, None, [0.0])[0]
    sparse = _scene_views(16, SensorArtefacts(seed=3, fill_fraction=0.35), [0.0])[0]
    kept = (sparse.depth_m > 0).sum() / (plain.depth_m > 0).sum()
    assert 0.3 < kept < 0.4
    assert not np.any((sparse.depth_m > 0) & (plain.depth_m == 0))
    assert sparse.boxes == plain.boxes


def test_random_artefacts_turn_at_least_one_on_and_bad_values_are_named() -> None:
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = random_artefacts(rng)
        assert a.print_patches or a.edge_streak_px or a.floor_far_mm or a.fill_fraction < 1.0
    assert random_artefacts(np.random.default_rng(3)) == random_artefacts(np.random.default_rng(3))
    with pytest.raises(ValueError, match=r"sensor artefact fill_fraction = 0.0 must be in \[0.05, 1\]"):
        SensorArtefacts(fill_fraction=0.0)
