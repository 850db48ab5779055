"""Mask kernels of detection (numba): component statistics, hysteresis, sector contrast.

OpenCV labels the components (``cv2.connectedComponents``); one pass of a kernel over the
label image then gives what numpy and scipy took several full-frame passes for
(``np.bincount`` over the foreground's indices, ``ndimage.find_objects``): on a 2048²
frame ~5 ms instead of ~18 ms per mask. The values are the same (integer sums in float64
are exact).
"""

from __future__ import annotations

import cv2
import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _label_stats(labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    """Per label: ``stats`` (x, y, w, h, area; int64) and the sums of x and y (float64);
    label 0's row holds zeros but its area (the background's pixel count)."""
    h, w = labels.shape
    x0 = np.full(n, w, np.int64)
    y0 = np.full(n, h, np.int64)
    x1 = np.full(n, -1, np.int64)
    y1 = np.full(n, -1, np.int64)
    area = np.zeros(n, np.int64)
    sums = np.zeros((n, 2), np.float64)
    for y in range(h):
        for x in range(w):
            k = labels[y, x]
            area[k] += 1
            if k == 0:
                continue
            sums[k, 0] += x
            sums[k, 1] += y
            if x < x0[k]:
                x0[k] = x
            if x > x1[k]:
                x1[k] = x
            if y < y0[k]:
                y0[k] = y
            if y > y1[k]:
                y1[k] = y
    stats = np.zeros((n, 5), np.int64)
    for k in range(1, n):
        if area[k] > 0:
            stats[k, 0] = x0[k]
            stats[k, 1] = y0[k]
            stats[k, 2] = x1[k] - x0[k] + 1
            stats[k, 3] = y1[k] - y0[k] + 1
    stats[:, 4] = area
    return stats, sums


@nb.njit(cache=True, nogil=True)
def _keep_marked(labels: np.ndarray, marks: np.ndarray, n: int) -> np.ndarray:  # pragma: no cover
    """1 on the pixels of every labelled component (label > 0) holding a nonzero mark."""
    h, w = labels.shape
    keep = np.zeros(n, np.uint8)
    for y in range(h):
        for x in range(w):
            k = labels[y, x]
            if k > 0 and marks[y, x] != 0:
                keep[k] = 1
    out = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            out[y, x] = keep[labels[y, x]]
    return out


@nb.njit(cache=True, nogil=True)
def dark_sectors(win: np.ndarray, ins: np.ndarray, out: np.ndarray, contrast: np.float32) -> int:  # pragma: no cover
    """Sectors ``k`` (masks ``ins[k]``, ``out[k]``: uint8, window-shaped) whose darkest
    ``ins`` pixel plus ``contrast`` is below the median of the ``out`` pixels, all in
    float32 as numpy gives ``win[ins].min() + c < np.median(win[out])`` for a float32
    ``win`` (the median of an even count: the mean of the middle two)."""
    h, w = win.shape
    buf = np.empty(h * w, np.float32)
    good = 0
    for k in range(ins.shape[0]):
        lo = np.float32(np.inf)
        n = 0
        for y in range(h):
            for x in range(w):
                if ins[k, y, x] and win[y, x] < lo:
                    lo = win[y, x]
                if out[k, y, x]:
                    buf[n] = win[y, x]
                    n += 1
        v = np.sort(buf[:n])
        med = v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / np.float32(2.0)
        if lo + contrast < med:
            good += 1
    return good


def as_uint8(mask: np.ndarray) -> np.ndarray:
    """A mask as uint8 (a bool mask viewed, not copied)."""
    m = np.asarray(mask)
    if m.dtype == np.bool_:
        return m.view(np.uint8)
    return m.astype(np.uint8, copy=False)


def component_stats(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Like ``cv2.connectedComponentsWithStats(mask, connectivity=8)``: ``n, labels,
    stats, centroids`` (stats columns x, y, w, h, area, px; label 0's box and centroid
    are zeros), several times faster on full-frame masks."""
    m = as_uint8(mask)
    n, labels = cv2.connectedComponents(m, connectivity=8)
    stats, sums = _label_stats(labels, n)
    cents = sums / np.maximum(stats[:, 4:5], 1).astype(np.float64)
    cents[0] = 0.0
    return n, labels, stats, cents


def hysteresis(low_mask: np.ndarray, high_mask: np.ndarray) -> np.ndarray:
    """Components of ``low_mask`` (8-connected) that contain a ``high_mask`` pixel (uint8)."""
    low = as_uint8(low_mask)
    n, labels = cv2.connectedComponents(low, connectivity=8)
    return _keep_marked(labels, as_uint8(high_mask), n)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Binary fill of enclosed holes (uint8): background not reachable from the border
    (4-connected) becomes foreground."""
    m = np.asarray(mask).astype(np.uint8, copy=False)
    canvas = cv2.copyMakeBorder(m, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    cv2.floodFill(canvas, None, (0, 0), 128, flags=4)
    return (canvas[1:-1, 1:-1] != 128).view(np.uint8)


__all__ = ["as_uint8", "component_stats", "dark_sectors", "fill_holes", "hysteresis"]
