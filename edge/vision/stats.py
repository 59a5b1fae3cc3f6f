"""A median and percentiles without numpy's per-call overhead, value for value the same.

`np.median` spends ~25 µs a call on argument handling, NaN checks and reshaping before its one
`partition`, and `np.percentile` 100-150 µs; the dimension stage takes ~100 medians and ~20
percentiles a capture, most of a few hundred or thousand points.  These are the same order
statistics and the same arithmetic (numpy's ``linear`` method and its `_lerp`), for the 1-D finite
arrays the pipeline has; tests hold them to numpy's values and types, bit for bit (only which of
two tied zeros, -0.0 or 0.0, sits at a rank is a partition's own choice).  A long array's tail
percentiles (a 1st, a 99th) are selected from its tail alone (`_order_stats`).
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
    if x.dtype == np.float32 or x.dtype == np.float64:
        # What np.mean of the two computes, without its ~8 µs of argument handling: their sum in the
        # array's precision (its reduction starts from +0.0, so two -0.0 sum to +0.0), halved (exactly),
        # as a scalar of that precision.
        return (part[k - 1] + part[k] + 0.0) / 2
    return np.mean(part[k - 1 : k + 1])


#: Arrays this long have their tail ranks selected from their tails alone (`_order_stats`).
TAIL_SELECT_MIN = 8192
_TAIL_SHARE = 1 / 16  # a rank this near either end is a tail rank
_SUBSAMPLE_STEP = 16


def _order_stats(x: NDArray[Any], ranks: Sequence[int]) -> NDArray[Any]:
    """``np.partition(x, ranks)[ranks]``: the values at those ranks of the sorted ``x`` (finite, 1-D).

    A long array's ranks near either end are selected from that end alone: the values at or beyond a
    threshold that a regular subsample puts safely past the ranks.  The k-th smallest of ``x`` is the
    k-th smallest of its values at or below any threshold that more than k of them are under (and
    likewise from the top), so these are the same values, ties included; where a count shows the
    subsample misjudged an end, the whole array is partitioned.  From `TAIL_SELECT_MIN` values on
    (below it one partition is as fast): a 1st and 99th percentile of 20 000 points then cost a third
    of a partition."""
    n = x.shape[0]
    want = sorted(set(ranks))
    low = [r for r in want if r < n * _TAIL_SHARE]
    high = [r for r in want if r >= n - n * _TAIL_SHARE]
    found: dict[int, Any] | None = None
    if n >= TAIL_SELECT_MIN and len(low) + len(high) == len(want):
        sub = x[::_SUBSAMPLE_STEP]
        found = {}
        for tail, from_top in ((low, False), (high, True)):
            if tail and found is not None:
                got = _tail_order_stats(x, tail, sub, from_top)
                found = None if got is None else found | got
    if found is None:
        part = np.partition(x, want)
        return part[np.asarray(ranks, np.intp)]
    return np.array([found[r] for r in ranks], dtype=x.dtype)


def _tail_order_stats(
    x: NDArray[Any], ranks: list[int], sub: NDArray[Any], from_top: bool
) -> dict[int, Any] | None:
    """`_order_stats` of ranks at one end of ``x``, from the values beyond a threshold taken from its
    regular subsample ``sub`` (twice the ranks' reach, and 8 subsample points more); None when fewer
    values than that reach lie beyond it."""
    n, m = x.shape[0], sub.shape[0]
    reach = (n - min(ranks)) if from_top else (max(ranks) + 1)  # values the ranks need from their end
    at = min(m - 1, 2 * reach // _SUBSAMPLE_STEP + 8)
    at = m - 1 - at if from_top else at
    threshold = np.partition(sub, at)[at]
    beyond = x[x >= threshold] if from_top else x[x <= threshold]
    if beyond.shape[0] < reach:
        return None
    first = n - beyond.shape[0] if from_top else 0  # the rank in x of the tail's smallest value
    local = [r - first for r in ranks]
    part = np.partition(beyond, local)
    return {r: part[lr] for r, lr in zip(ranks, local, strict=True)}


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
    a, b = _order_stats(x, (lo, hi))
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
    k = lo_i.shape[0]
    ab = _order_stats(x, [int(r) for r in np.concatenate([lo_i, hi_i])])
    a, b = ab[:k], ab[k:]
    diff = b - a
    out = np.add(a, diff * gamma)
    np.subtract(b, diff * (1 - gamma), out=out, where=gamma >= 0.5, casting="unsafe")
    return out
