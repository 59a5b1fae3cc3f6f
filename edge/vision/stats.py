"""A median without `np.median`'s per-call overhead, value for value the same.

`np.median` spends ~25 µs a call on argument handling, NaN checks and reshaping before its one
`partition`; the dimension stage takes ~90 medians a capture, most of a few hundred points.  This is
the same partition and the same mean of the middle pair, for the 1-D finite arrays the pipeline has.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def median(x: NDArray[Any]) -> Any:
    """``np.median(x)`` for a non-empty 1-D array of finite values: the same value, of the same type
    (a numpy scalar of the array's precision, so arithmetic on it rounds as before)."""
    n = x.shape[0]
    if n == 0:
        raise ValueError("median of an empty array")
    k = n // 2
    if n % 2:
        mid = np.partition(x, k)[k]
        return mid if np.issubdtype(x.dtype, np.floating) else np.float64(mid)  # as np.mean gives
    part = np.partition(x, (k - 1, k))
    return np.mean(part[k - 1 : k + 1])
