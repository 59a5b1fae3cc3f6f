"""Each side of the bag from its own evidence: a face seen, free space, or the model; and its 1 σ."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.results import Evidence
from edge.vision.dimensions import (
    FreeSpace,
    _belt_offset,
    _Footprint,
    _near_free_space,
    _PointNoise,
    _side_bound_m,
    _strips,
    belt_offset_m,
    free_space_bound_m,
    top_height,
)
from edge.vision.segment import Grid, height_map
from edge.vision.sides import (
    SOFT_FRACTION_TABLE,
    SideEstimate,
    best_incidence_deg,
    dimension_sigma_m,
    estimate_side,
    face_was_seen,
    soft_fraction,
    top_rim_m,
)
from edge.vision.stats import percentiles

TOP_M = 0.19


def flat_top(
    lo: float = -0.20, hi: float = 0.20, n: int = 4000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.uniform(lo, hi, n)
    return a, np.full(n, TOP_M) + rng.normal(0.0, 0.0005, n)


def face(
    at_m: float, n: int = 1500, lo_rel: float = 0.05, hi_rel: float = 0.88, seed: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    h = rng.uniform(lo_rel * TOP_M, hi_rel * TOP_M, n)
    return np.full(n, at_m) + rng.normal(0.0, 0.0005, n), h


def side(a: np.ndarray, h: np.ndarray, **kw: object) -> SideEstimate:
    noise = np.full(a.shape, 0.0005)
    return estimate_side(a, h, noise, noise, TOP_M, 0.002, kw.pop("bound", None), **kw)  # type: ignore[arg-type]


def test_an_unseen_side_is_not_taken_from_the_opposite_face() -> None:
    # The repro: a flat top at h = 0.19 m over a in [-0.20, 0.20] plus only the -side face
    # (a = -0.20).  Seen from the +side, that face sits at -0.20 at every face height; the +side is at
    # the top's rim, +0.20, and nothing was seen of it.
    top_a, top_h = flat_top()
    far_a, far_h = face(-0.20)
    a, h = np.concatenate([top_a, far_a]), np.concatenate([top_h, far_h])
    s = side(a, h, shape="rigid")
    assert s.position_m == pytest.approx(0.20, abs=0.002)
    assert s.evidence is Evidence.MODEL and s.lowest_rel == 1.0
    # And the -side, whose face was seen down to the belt, is measured from it.
    seen = side(-a, h)
    assert seen.evidence is Evidence.SEEN_FACE and seen.position_m == pytest.approx(0.20, abs=0.001)


def test_a_seen_bulge_is_measured_where_the_face_is_outermost() -> None:
    top_a, top_h = flat_top(-0.18, 0.18)
    rng = np.random.default_rng(2)
    h = rng.uniform(0.01, 0.85 * TOP_M, 3000)
    bulge = 0.20 - 0.02 * ((h / TOP_M - 0.4) / 0.5) ** 2  # widest at 40 % of the height
    a = np.concatenate([top_a, bulge + rng.normal(0, 0.0005, h.size)])
    s = side(a, np.concatenate([top_h, h]))
    assert s.evidence is Evidence.SEEN_FACE
    assert s.position_m == pytest.approx(0.20, abs=0.0015)
    assert s.extension_m == 0.0


def test_free_space_pins_an_unseen_soft_side_between_its_rim_and_the_bound() -> None:
    top_a, top_h = flat_top(-0.18, 0.18)
    s = side(top_a, top_h, bound=0.20, incidence_deg=85.0)
    assert s.evidence is Evidence.FREE_SPACE
    assert s.last_seen_m < s.position_m < 0.20
    frac, frac_sigma = soft_fraction(1.0, 85.0)
    assert s.position_m == pytest.approx(s.last_seen_m + frac * (0.20 - s.last_seen_m))
    assert s.shape_sigma_m == pytest.approx(frac_sigma * (0.20 - s.last_seen_m))
    # No bound and no face: the soft model alone, unsure by a centimetre, which the gate rejects.
    unbounded = side(top_a, top_h)
    assert unbounded.evidence is Evidence.MODEL and unbounded.sigma_m > 0.009


def test_a_rigid_box_side_is_its_tops_rim_and_never_past_the_bound() -> None:
    top_a, top_h = flat_top(-0.18, 0.18)
    s = side(top_a, top_h, bound=0.25, shape="rigid")
    assert s.evidence is Evidence.MODEL and s.position_m == pytest.approx(0.18, abs=0.002)
    assert s.sigma_m < 0.003
    inside = side(top_a, top_h, bound=0.17, shape="rigid")
    assert inside.position_m == pytest.approx(inside.last_seen_m)  # a bound inside the rim cannot move it in


def test_the_rim_is_the_tops_edge_not_its_99th_percentile() -> None:
    a, h = flat_top(-0.30, 0.30, n=20000)
    assert top_rim_m(a, h, TOP_M) == pytest.approx(0.30, abs=0.0015)
    assert top_rim_m(a[:5], h[:5], TOP_M) is None


def test_a_face_seen_only_above_its_bulge_is_not_seen() -> None:
    from edge.vision.sides import FaceBand

    high = [FaceBand(lo, 0.2, 0.001, 50) for lo in (0.575, 0.65, 0.725)]
    assert not face_was_seen(high)
    assert face_was_seen([FaceBand(0.2, 0.2, 0.001, 50), *high])
    turned = [
        FaceBand(0.425, 0.19, 0.001, 50),
        FaceBand(0.5, 0.195, 0.001, 50),
        FaceBand(0.575, 0.2, 0.001, 50),
    ]
    assert face_was_seen(turned)


def test_the_soft_fraction_table_is_ordered_and_covers_every_case() -> None:
    for inc in (0.0, 64.9, 70.0, 80.0, 120.0):
        for low in (0.0, 0.3, 0.55, 0.7, 1.0):
            frac, sigma = soft_fraction(low, inc)
            assert 0.0 <= frac <= 1.0 and 0.0 < sigma <= 0.29
    assert all(0.0 <= row[2] <= 1.0 and row[3] > 0 for row in SOFT_FRACTION_TABLE)
    # Grazing sides keep more beyond their last surface than faced ones.
    assert soft_fraction(0.7, 85.0)[0] > soft_fraction(0.4, 40.0)[0]


def test_opposite_sides_share_their_shape_uncertainty() -> None:
    a = SideEstimate(0.1, Evidence.FREE_SPACE, 0.003, 0.09, 0.11, 0.0, 0.7, shape_sigma_m=0.002)
    b = SideEstimate(0.1, Evidence.FREE_SPACE, 0.004, 0.09, 0.11, 0.0, 0.7, shape_sigma_m=0.003)
    own = math.hypot(math.sqrt(0.003**2 - 0.002**2), math.sqrt(0.004**2 - 0.003**2))
    assert dimension_sigma_m(a, b) == pytest.approx(math.hypot(own, 0.005))
    seen = SideEstimate(0.1, Evidence.SEEN_FACE, 0.001, 0.1, None, 0.0, 0.1)
    assert dimension_sigma_m(seen, seen) == pytest.approx(math.sqrt(2) * 0.001)


def test_incidence_is_measured_from_the_side_normal() -> None:
    p, n = np.array([0.2, 0.0, 0.05]), np.array([1.0, 0.0, 0.0])
    assert best_incidence_deg(np.array([[1.2, 0.0, 0.05]]), p, n) == pytest.approx(0.0, abs=1e-6)
    assert best_incidence_deg(np.array([[0.2, 0.0, 1.0]]), p, n) == pytest.approx(90.0)
    assert best_incidence_deg(np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]), p, n) == pytest.approx(90.0)
    assert best_incidence_deg(np.array([[-1.0, 0.0, 0.05]]), p, n) == pytest.approx(180.0)


def test_the_free_space_bound_follows_the_belt_seen_beyond_and_its_noise() -> None:
    # A camera 1 m above the centre sees the belt from x = 0.23 m on: at 40 mm height the ray to the
    # first belt point passes x = 0.23 * (1 - 0.04) = 0.2208 (the bound is a low percentile of the rays).
    xs = np.arange(0.23, 0.35, 0.002)
    ys = np.linspace(-0.02, 0.02, 9)
    belt = np.array([[x, y] for x in xs for y in ys])
    cams = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0]])
    free = [FreeSpace(belt, cams)]
    args = (np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 1.0]), 0.2, 0.05, 0.04)
    bound = free_space_bound_m(free, *args)
    assert bound == pytest.approx(0.2215, abs=0.0015)
    noisy = free_space_bound_m([FreeSpace(belt, cams, belt_sigma_m=0.005)], *args)
    assert noisy is not None and bound is not None and noisy > bound  # moved out by twice the noise along X
    assert free_space_bound_m([FreeSpace(np.zeros((0, 2)), cams)], *args) is None


def _bound_placing_every_point(
    free: list[FreeSpace], centre: np.ndarray, axis: np.ndarray, across: np.ndarray,
    edge_m: float, half_band_m: float, bulge_m: float,
) -> float | None:  # fmt: skip
    """`free_space_bound_m` as it was before the band window: every belt point past the edge placed
    at the bulge height from each imager, the band tested on all of them."""
    bounds = []
    for fs in free:
        u_all = fs.belt_xy_m[:, 0] * axis[0] + fs.belt_xy_m[:, 1] * axis[1] - float(centre @ axis)
        p_across = fs.belt_xy_m[:, 0] * across[0] + fs.belt_xy_m[:, 1] * across[1]
        beyond = (u_all > edge_m) & (u_all < edge_m + 0.15)
        if int(np.count_nonzero(beyond)) < 10:
            continue
        u, v = u_all[beyond], p_across[beyond] - float(centre @ across)
        origin = fs.imagers_m[0]
        o_rel = origin[:2] - centre
        du, dv = u - float(o_rel @ axis), v - float(o_rel @ across)
        along = np.abs(du) / np.maximum(np.sqrt(du * du + dv * dv + origin[2] * origin[2]), 1e-9)
        noise_out = 2.0 * fs.belt_sigma_m * along
        for cam in fs.imagers_m:
            f = bulge_m / float(cam[2])
            c_rel = cam[:2] - centre
            uq = u + noise_out + (float(c_rel @ axis) - u) * f
            vq = v + (float(c_rel @ across) - v) * f
            ok = np.abs(vq) < half_band_m
            if int(np.count_nonzero(ok)) >= 5:
                bounds.append(uq[ok])
    return float(np.percentile(np.concatenate(bounds), 1.0)) if bounds else None


def test_the_band_window_leaves_out_only_points_the_band_never_takes() -> None:
    # Imagers beside the band, above it and far off it, high and low (one below the bulge: no window),
    # belts dense and sparse around the band's edges: every bound the same, to the bit.
    rng = np.random.default_rng(11)
    axis, across = np.array([0.6, 0.8]), np.array([-0.8, 0.6])
    checked = 0
    for trial in range(60):
        centre = rng.uniform(-0.1, 0.1, 2)
        free = []
        for _ in range(int(rng.integers(1, 4))):
            n = int(rng.integers(5, 4000))
            xy = (
                centre
                + np.outer(rng.uniform(0.1, 0.5, n), axis)
                + np.outer(rng.uniform(-0.3, 0.3, n), across)
            )
            left = np.array([*rng.uniform(-0.6, 0.6, 2), rng.uniform(0.3, 1.4)])
            right = left + np.array([0.05, 0.0, 0.0])
            if trial % 15 == 0:
                right[2] = 0.03  # at or below the bulge height: no window for this view
            free.append(
                FreeSpace(xy.astype(np.float32), np.stack([left, right]), float(rng.uniform(0, 0.004)))
            )
        edge, band, bulge = float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.005, 0.05)), 0.04
        want = _bound_placing_every_point(free, centre, axis, across, edge, band, bulge)
        got = free_space_bound_m(free, centre, axis, across, edge, band, bulge)
        assert got == want, (trial, got, want)
        checked += want is not None
    assert checked > 30  # most trials had a bound to compare


def test_the_sides_bounds_from_the_footprint_frame_equal_the_bound_from_the_belt_coordinates() -> None:
    # measure_dimensions places the belt points in the footprint's frame once (_near_free_space) and
    # bounds each side from those projections: the same bounds, and the same belt offset, as the
    # public functions give from the points' world coordinates.
    rng = np.random.default_rng(3)
    centre, theta = np.array([0.031, -0.017]), 0.6
    ax, ay = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
    bag_u, bag_v = rng.uniform(-0.25, 0.25, 3000), rng.uniform(-0.18, 0.18, 3000)
    fp = _Footprint(centre, theta, ax, ay, bag_u, bag_v, percentiles(bag_u, [1.0, 99.0]),
                    percentiles(bag_v, [1.0, 99.0]))  # fmt: skip
    free = []
    for cam_xy in ([-0.3, 0.05], [0.35, -0.1]):
        u, v = rng.uniform(-0.45, 0.45, 20000), rng.uniform(-0.4, 0.4, 20000)
        out = (np.abs(u) > 0.26) | (np.abs(v) > 0.19)
        xy = centre + np.outer(u[out], ax) + np.outer(v[out], ay)
        cams = np.array([[*cam_xy, 0.9], [cam_xy[0] + 0.05, cam_xy[1], 0.9]])
        free.append(FreeSpace(xy.astype(np.float32), cams, 0.002, rng.normal(0.001, 0.0005, xy.shape[0])))
    near = _near_free_space(free, fp)
    bounds = []
    for st in _strips(fp, _PointNoise(np.zeros(3000), np.zeros(3000))):
        c_side = centre + st.d_across * float(np.mean(st.q))
        rim = float(np.percentile(st.along[st.core], 99.0))
        band = 0.12 * float(st.q[1] - st.q[0])
        expected = free_space_bound_m(free, c_side, st.d_axis, st.d_across, rim, band, 0.04)
        got = _side_bound_m(near, centre, st, rim, 0.04)
        assert expected is not None and got == pytest.approx(expected, abs=1e-12)
        bounds.append(got)
    # Each side bounded within a centimetre of the bag's side (its half-extents: 0.25 m, 0.18 m).
    assert bounds == pytest.approx([0.25, 0.25, 0.18, 0.18], abs=0.01)
    half = (0.25, 0.18)
    belt_xy = np.concatenate([fs.belt_xy_m for fs in free])
    belt_h = np.concatenate([fs.belt_h_m for fs in free if fs.belt_h_m is not None])
    expected_offset = belt_offset_m(belt_xy, belt_h, centre, ax, ay, half)
    assert _belt_offset(near, half) == pytest.approx(expected_offset, abs=1e-12)
    assert expected_offset[0] == pytest.approx(0.001, abs=0.0002)


def test_the_height_of_a_noisy_flat_top_does_not_read_high() -> None:
    # 12 mm of noise a point (a stereo camera at ~1.3 m): the 98th percentile of the raw heights reads
    # ~25 mm high; the fitted top does not.
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.14, 0.14, (3000, 2))
    h = 0.10 + rng.normal(0.0, 0.012, 3000)
    grid = Grid(0.6, 0.5, 0.002)
    hmap, _ = height_map(xy, h, grid)
    for shape in ("soft", "rigid"):
        top = top_height(xy, h, np.full(3000, 0.012), hmap, shape)  # type: ignore[arg-type]
        assert top.height_m == pytest.approx(0.10, abs=0.0025), shape
        assert 0.0005 < top.sigma_m < 0.003
    assert float(np.percentile(h, 98)) > 0.12


def test_the_top_fits_least_squares_are_lstsq_s_and_an_ill_conditioned_fit_goes_to_lstsq() -> None:
    from edge.vision.dimensions import _least_squares, _surface_terms

    rng = np.random.default_rng(4)
    x, y = rng.uniform(-0.3, 0.3, 5000), rng.uniform(-0.2, 0.2, 5000)
    h = 0.15 + 0.01 * x - 0.03 * x * y - 0.05 * y * y + rng.normal(0.0, 0.002, 5000)
    for dtype in (np.float32, np.float64):
        terms, b = _surface_terms(x, y, True).astype(dtype), h.astype(dtype)
        got = _least_squares(terms, b)
        want = np.linalg.lstsq(terms, b, rcond=None)[0]
        assert got.dtype == want.dtype
        assert np.allclose(terms @ got, terms @ want, rtol=0.0, atol=1e-6 if dtype == np.float32 else 1e-12)
    # Two equal columns: the normal equations are singular; lstsq's minimum-norm answer is given.
    twin = np.stack([np.ones(50), x[:50], x[:50]], axis=1)
    got = _least_squares(twin, h[:50])
    assert np.allclose(got, np.linalg.lstsq(twin, h[:50], rcond=None)[0])
