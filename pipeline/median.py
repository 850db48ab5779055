"""The median of a float array as ``np.median`` gives it, about twice as fast.

``np.median`` partitions about the two middle ranks at once and checks for NaN; one
partition about the upper middle rank and the maximum of the part below it give the same
two order statistics. Detection takes a dozen medians of 65k-262k sampled pixels per
frame (thresholds from a frame's own statistics): ~4.5 -> ~2 ms each on 262k float32.
"""

from __future__ import annotations

import numpy as np


def median(a: np.ndarray) -> np.floating:
    """``np.median(a)`` of a finite float array (same value and dtype; NaN not handled)."""
    v = np.asarray(a).reshape(-1)
    k = v.size // 2
    part = np.partition(v, k)
    hi = part[k]
    if v.size % 2:
        return hi
    return (part[:k].max() + hi) / 2


__all__ = ["median"]
