"""`stats.median` is `np.median`, value for value and type for type, on the pipeline's 1-D arrays."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.stats import median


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


def test_median_leaves_its_input_alone_and_refuses_an_empty_array() -> None:
    x = np.array([3.0, 1.0, 2.0], np.float32)
    assert median(x) == 2.0 and x.tolist() == [3.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="empty"):
        median(np.zeros(0))
