"""Bilinear look-up in a table of a smooth mapping sampled on a regular grid (numba).

The optics' camera -> DMD table (:meth:`sim.optics.OpticalMapping.camera_to_dmd_fast`) and
the calibration's (:class:`pipeline.patterns.GridMapping`) map some 30 000 points a
physics step and a few thousand a painted frame; as numpy expressions their gathers and
temporaries cost far more than the arithmetic. The kernel does the same float64
operations in the same order as those expressions did, so the results are the same to
the bit. Compiled with ``cache=True`` (the machine code is kept beside the sources).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _lookup(
    table: np.ndarray, x0: float, y0: float, step: float, q: np.ndarray, out: np.ndarray, ok: np.ndarray
) -> None:  # pragma: no cover - compiled
    rows, cols, dims = table.shape
    for i in range(q.shape[0]):
        gx = (q[i, 0] - x0) / step
        gy = (q[i, 1] - y0) / step
        ix = math.floor(gx)
        iy = math.floor(gy)
        ok[i] = ix >= 0 and iy >= 0 and ix < cols - 1 and iy < rows - 1
        ixc = min(max(ix, 0), cols - 2)
        iyc = min(max(iy, 0), rows - 2)
        fx = gx - ixc
        fy = gy - iyc
        for d in range(dims):
            top = table[iyc, ixc, d] * (1 - fx) + table[iyc, ixc + 1, d] * fx
            bottom = table[iyc + 1, ixc, d] * (1 - fx) + table[iyc + 1, ixc + 1, d] * fx
            out[i, d] = top * (1 - fy) + bottom * fy


def grid_lookup(
    table: np.ndarray, origin: tuple[float, float], step: float, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear values of ``table`` (rows, cols, dims; node ``(r, c)`` at input point
    ``origin + step * (c, r)``) at points ``xy`` (..., 2): ``(values (..., dims), inside
    (...))``, ``inside`` False where a point lies outside the table (its value is then
    extrapolated from the nearest cell and should be replaced)."""
    q = np.asarray(xy, float)
    flat = np.ascontiguousarray(q.reshape(-1, 2))
    dims = table.shape[2]
    out = np.empty((len(flat), dims))
    ok = np.empty(len(flat), np.bool_)
    _lookup(table, float(origin[0]), float(origin[1]), float(step), flat, out, ok)
    return out.reshape(*q.shape[:-1], dims), ok.reshape(q.shape[:-1])


def contiguous_table(table: np.ndarray) -> np.ndarray:
    """``table`` as the kernel takes it (C-contiguous float64), compiled or loaded once
    here so the first look-up of a run does not pay for it."""
    t = np.ascontiguousarray(table, dtype=np.float64)
    grid_lookup(t, (0.0, 0.0), 1.0, np.zeros((1, 2)))
    return t
