"""A median and percentiles without numpy's per-call overhead, value for value the same.

`np.median` spends ~25 µs a call on argument handling, NaN checks and reshaping before its one
`partition`, and `np.percentile` 100-150 µs; the dimension stage takes ~100 medians and ~20
percentiles a capture, most of a few hundred or thousand points.  These are the same partitions and
the same arithmetic (numpy's ``linear`` method and its `_lerp`), for the 1-D finite arrays the
pipeline has; tests hold them to numpy's values and types, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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


def percentile(x: NDArray[Any], q: float) -> Any:
    """``np.percentile(x, q)`` for a 1-D array of finite values and a float ``q`` in 0..100: the same
    value, of the same type (an empty array is numpy's own case, and numpy's answer)."""
    n = x.shape[0]
    if n == 0:
        return np.percentile(x, q)
    virtual = (n - 1) * (q / 100.0)
    lo = math.floor(virtual)
    hi = min(lo + 1, n - 1)
    gamma = virtual - lo
    part = np.partition(x, (lo, hi) if hi != lo else lo)
    a, b = part[lo], part[hi]
    diff = b - a
    # numpy's `_lerp`: from the nearer end, so that the result is exact at both ends.
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma


def percentiles(x: NDArray[Any], qs: Sequence[float]) -> NDArray[np.float64]:
    """``np.percentile(x, qs)`` for a 1-D array of finite values and a list of ``qs`` in 0..100, with
    one partition: the same values, as numpy gives them (float64 for a list of quantiles)."""
    n = x.shape[0]
    if n == 0:
        return np.asarray(np.percentile(x, list(qs)), np.float64)
    virtual = (n - 1) * np.true_divide(np.asarray(qs, np.float64), 100)
    lo = np.floor(virtual)
    hi = lo + 1
    last = virtual >= n - 1
    lo[last] = hi[last] = n - 1
    gamma = virtual - lo
    lo_i, hi_i = lo.astype(np.intp), hi.astype(np.intp)
    part = np.partition(x, np.unique(np.concatenate([lo_i, hi_i])))
    a, b = part[lo_i], part[hi_i]
    diff = b - a
    out = np.add(a, diff * gamma)
    np.subtract(b, diff * (1 - gamma), out=out, where=gamma >= 0.5, casting="unsafe")
    return out
