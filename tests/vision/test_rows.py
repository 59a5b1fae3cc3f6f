"""`rows` selects what numpy's row indexing selects, bit for bit, from contiguous and strided arrays."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.rows import rows


def test_rows_are_numpy_s_own_selection_for_masks_and_indices() -> None:
    rng = np.random.default_rng(4)
    for dtype in (np.float32, np.float64):
        pts = rng.normal(size=(5000, 3)).astype(dtype)
        mask = rng.random(5000) < 0.4
        idx = rng.choice(5000, 700, replace=False)
        for a in (pts, pts[:, :2]):  # contiguous, and a strided view
            for which in (mask, idx, idx.astype(np.int16) % 3000, np.zeros(5000, bool), idx[:0]):
                got = rows(a, which)
                assert got.dtype == a.dtype and got.flags.c_contiguous
                assert np.array_equal(got, a[which])


def test_rows_refuses_an_index_or_a_mask_that_does_not_fit() -> None:
    a = np.zeros((4, 3), np.float32)
    with pytest.raises(IndexError, match="4"):
        rows(a, np.array([4]))
    for n in (3, 5):  # compress alone would take a short mask as False beyond its end
        with pytest.raises(IndexError, match=f"mask of shape \\({n},\\) cannot select rows of 4"):
            rows(a, np.ones(n, bool))
