"""Otsu's threshold of a few hundred values, as ``skimage.filters.threshold_otsu`` gives it.

The sphere ring test thresholds two small windows per candidate, some thirty candidates a
tracked chamber; skimage's function spends nearly all its time in ``np.histogram``'s and
its own numpy calls on 256 bins. Here the bin edges are numpy's own (``np.linspace`` over
the values' range in their dtype, as ``np.histogram`` makes them), each value is counted
in the bin whose edges hold it (the last bin closed, as ``np.histogram`` counts), and the
class variances are summed in the same order and types in a numba kernel, so the
threshold is the same value.
"""

from __future__ import annotations

import numba as nb
import numpy as np

NBINS = 256


@nb.njit(cache=True, nogil=True)
def _otsu_index(values: np.ndarray, edges: np.ndarray, centres: np.ndarray) -> int:  # pragma: no cover
    """Index of the best threshold bin (the first of equal maxima). Counts and class
    sums are float32 and cumulated one by one, as skimage's (float32 counts) are."""
    n = len(centres)
    counts = np.zeros(n, np.float32)
    for v in values:
        b = int(np.searchsorted(edges, v, side="right")) - 1
        counts[min(max(b, 0), n - 1)] += np.float32(1.0)
    w1 = np.empty(n, np.float32)
    m1 = np.empty(n, np.float32)
    acc_w, acc_c = np.float32(0.0), np.float32(0.0)
    for i in range(n):
        acc_w += counts[i]
        acc_c += counts[i] * centres[i]
        w1[i] = acc_w
        m1[i] = acc_c / acc_w
    w2 = np.empty(n, np.float32)
    m2 = np.empty(n, np.float32)
    acc_w, acc_c = np.float32(0.0), np.float32(0.0)
    for i in range(n - 1, -1, -1):
        acc_w += counts[i]
        acc_c += counts[i] * centres[i]
        w2[i] = acc_w
        m2[i] = acc_c / acc_w
    best, best_i = np.float32(-np.inf), 0
    for i in range(n - 1):
        d = m1[i] - m2[i + 1]
        v = (w1[i] * w2[i + 1]) * (d * d)
        if v > best:
            best, best_i = v, i
    return best_i


def threshold_otsu(values: np.ndarray) -> float:
    """Otsu's threshold of ``values`` (float), 256 bins over their range; raises
    ``ValueError`` where skimage's does (values not finite, a range too narrow for 256
    bins). All values equal: that value."""
    a = np.asarray(values).reshape(-1)
    first = a[0]
    if np.all(a == first):
        return first
    lo, hi = a.min(), a.max()
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ValueError(f"autodetected range of [{lo}, {hi}] is not finite")
    edges = np.linspace(lo, hi, NBINS + 1, endpoint=True, dtype=np.result_type(lo, hi, a))
    if np.any(edges[:-1] >= edges[1:]):
        raise ValueError(f"too many bins for data range: cannot create {NBINS} finite-sized bins")
    centres = (edges[:-1] + edges[1:]) / 2.0
    return centres[_otsu_index(a, edges, centres)]
