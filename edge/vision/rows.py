"""Row selection for N×k point arrays, at the speed of a copy.

numpy's own ``a[mask]`` and ``a[index]`` on a 2-D array go through its general fancy-indexing
machinery, several times slower on ~100 k points than ``compress`` and ``take`` along axis 0, which
give the same rows, bit for bit.  The pipeline selects rows of its clouds a dozen times a capture.
Those two copy a strided array whole before they select, so select whole rows of the contiguous
cloud and slice the columns after (``rows(points, sel)[:, :2]``, not ``rows(points[:, :2], sel)``);
a strided array is selected by numpy's own indexing.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

T = TypeVar("T", bound=np.generic)


def rows(a: NDArray[T], which: NDArray[np.bool_] | NDArray[np.integer[Any]]) -> NDArray[T]:
    """``a[which]`` for an N×k array: the rows a boolean mask (length N) or an index array selects."""
    if not a.flags.c_contiguous:
        return a[which]
    if which.dtype == np.bool_:
        if which.shape != a.shape[:1]:  # compress would take a short mask as False beyond its end
            raise IndexError(f"a mask of shape {which.shape} cannot select rows of {a.shape[0]}")
        return a.compress(which, axis=0)
    return np.take(a, which, axis=0)
