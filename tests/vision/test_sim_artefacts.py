"""The simulated D435i's real stereo artefacts (edge.vision.sim_artefacts): off by default, each doing
what it models, seen through rendered views."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from edge.vision.sim import SimView, random_scene, render_views
from edge.vision.sim_artefacts import SensorArtefacts, _floor_relief_m, random_artefacts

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
