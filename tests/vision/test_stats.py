"""`stats.median` and `stats.percentile(s)` are numpy's, value for value and type for type, on the
pipeline's 1-D arrays."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.stats import median, percentile, percentiles


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_median_is_numpy_s_median_for_odd_even_and_tied_arrays(dtype: type) -> None:
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 4, 5, 10, 11, 305, 306, 5000, 41_028, 41_029):
        for _ in range(5):
            x = (rng.normal(size=n) * rng.uniform(0.001, 300)).astype(dtype)
            if n > 3:
                x[: n // 3] = x[n // 3]  # ties across the middle
                rng.shuffle(x)
            got, want = median(x), np.median(x)
            assert got == want and np.asarray(got).dtype == np.asarray(want).dtype, (n, got, want)
            # Arithmetic on the result rounds as on numpy's: it is a scalar of the same precision.
            assert 1.4826 * got == 1.4826 * want


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_an_even_median_is_numpy_s_to_the_bit_at_the_edges_of_the_float_range(dtype: type) -> None:
    """The middle pair's mean without np.mean: signed zeros, sums that overflow, subnormals that lose
    a bit when halved."""
    fi = np.finfo(dtype)
    tiny = fi.smallest_subnormal
    above_one = np.nextafter(dtype(1.0), dtype(2.0))
    pairs = [[-0.0, -0.0], [-0.0, 0.0], [0.0, -0.0], [fi.max, fi.max], [-fi.max, -fi.max / 2],
             [tiny, 2 * tiny], [tiny, tiny], [-tiny, 4 * tiny], [1.0, above_one]]  # fmt: skip
    for pair in pairs:
        x = np.array(pair * 2, dtype)
        with np.errstate(over="ignore"):
            got, want = median(x), np.median(x)
        assert np.asarray(got).dtype == np.asarray(want).dtype
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes(), (pair, got, want)


def test_median_leaves_its_input_alone_and_refuses_an_empty_array() -> None:
    x = np.array([3.0, 1.0, 2.0], np.float32)
    assert median(x) == 2.0 and x.tolist() == [3.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="empty"):
        median(np.zeros(0))


QUANTILES = (0.0, 0.5, 1.0, 25.0, 50.0, 75.0, 90.0, 98.0, 99.0, 99.5, 100.0)


def _samples(dtype: type, rng: np.random.Generator) -> list[np.ndarray]:
    out = []
    for n in (1, 2, 3, 7, 100, 101, 305, 2000, 41_029):
        x = (rng.normal(size=n) * rng.uniform(0.001, 300)).astype(dtype)
        if n > 3:
            x[: n // 3] = x[n // 3]  # ties
            rng.shuffle(x)
        out.append(x)
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_percentile_is_numpy_s_bit_for_bit_at_every_quantile(dtype: type) -> None:
    rng = np.random.default_rng(2)
    for x in _samples(dtype, rng):
        for q in (*QUANTILES, *rng.uniform(0.0, 100.0, 5)):
            got, want = percentile(x, float(q)), np.percentile(x, float(q))
            assert type(got) is type(want) and np.asarray(got).tobytes() == np.asarray(want).tobytes(), (
                x.size,
                q,
                got,
                want,
            )


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_percentiles_are_numpy_s_bit_for_bit_for_lists_of_quantiles(dtype: type) -> None:
    rng = np.random.default_rng(3)
    for x in _samples(dtype, rng):
        for qs in ([1.0, 99.0], [50.0, 99.0], [0.0, 100.0], [99.0, 1.0], [10.0, 10.0, 90.0]):
            got, want = percentiles(x, qs), np.percentile(x, qs)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), (x.size, qs, got, want)


def test_percentiles_leave_their_input_alone_and_an_empty_array_is_numpy_s_case() -> None:
    x = np.array([3.0, 1.0, 2.0, 5.0], np.float32)
    assert percentile(x, 50.0) == 2.5 and percentiles(x, [0.0, 100.0]).tolist() == [1.0, 5.0]
    assert x.tolist() == [3.0, 1.0, 2.0, 5.0]
    with pytest.raises(IndexError):
        np.percentile(np.zeros(0), 50.0)  # numpy's own answer, which these give as well
    with pytest.raises(IndexError):
        percentile(np.zeros(0), 50.0)
    with pytest.raises(IndexError):
        percentiles(np.zeros(0), [1.0, 99.0])


def _tail_cases(rng: np.random.Generator) -> list[np.ndarray]:
    """Long arrays whose ends are selected from their tails alone: plain, heavy-tailed, tied at the
    ends, clipped, and one whose every 16th value (the subsample) is small, which misleads the
    subsample about the low end so that the whole array is partitioned."""
    out = []
    for n in (8192, 8193, 20_011, 41_029):
        out.append(rng.normal(size=n))
        out.append(rng.standard_cauchy(size=n))
        out.append(np.clip(rng.normal(size=n), -1.0, 1.0))  # thousands of ties at each end
        out.append(np.round(rng.normal(size=n) * 3.0))  # a few distinct values only
        lures = np.where(np.arange(n) % 16 == 0, -5.0, 0.0) + rng.normal(size=n) * 1e-3
        out.append(lures)
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_tail_quantiles_of_long_arrays_are_numpy_s_bit_for_bit(dtype: type) -> None:
    rng = np.random.default_rng(4)
    for x in (c.astype(dtype) for c in _tail_cases(rng)):
        # The same values and types; among tied zeros, which of -0.0 and 0.0 a partition leaves at a
        # rank is its own affair (numpy's percentile partitions at the ends as well), so values.
        for q in (0.0, 0.01, 0.3, 1.0, 2.5, 6.0, 94.0, 97.5, 99.0, 99.7, 100.0):
            got, want = percentile(x, q), np.percentile(x, q)
            assert type(got) is type(want) and got == want, (x.size, q, got, want)
        for qs in ([1.0, 99.0], [0.5, 5.0, 95.0, 99.5], [1.0, 50.0, 99.0]):
            got_qs, want_qs = percentiles(x, qs), np.percentile(x, qs)
            assert got_qs.dtype == want_qs.dtype and np.array_equal(got_qs, want_qs), (x.size, qs, got_qs)
