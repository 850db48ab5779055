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


@nb.njit(cache=True, nogil=True)
def _lookup_raster(
    table: np.ndarray, x0: float, y0: float, step: float, mx: np.ndarray, my: np.ndarray, ok: np.ndarray
) -> None:  # pragma: no cover - compiled
    rows, cols, _ = table.shape
    h, w = mx.shape
    for py in range(h):
        gy = (float(py) - y0) / step
        iy = math.floor(gy)
        iyc = min(max(iy, 0), rows - 2)
        fy = gy - iyc
        for px in range(w):
            gx = (float(px) - x0) / step
            ix = math.floor(gx)
            ok[py, px] = ix >= 0 and iy >= 0 and ix < cols - 1 and iy < rows - 1
            ixc = min(max(ix, 0), cols - 2)
            fx = gx - ixc
            top = table[iyc, ixc, 0] * (1 - fx) + table[iyc, ixc + 1, 0] * fx
            bottom = table[iyc + 1, ixc, 0] * (1 - fx) + table[iyc + 1, ixc + 1, 0] * fx
            mx[py, px] = np.float32(top * (1 - fy) + bottom * fy)
            top = table[iyc, ixc, 1] * (1 - fx) + table[iyc, ixc + 1, 1] * fx
            bottom = table[iyc + 1, ixc, 1] * (1 - fx) + table[iyc + 1, ixc + 1, 1] * fx
            my[py, px] = np.float32(top * (1 - fy) + bottom * fy)


def grid_raster(
    table: np.ndarray, origin: tuple[float, float], step: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`grid_lookup` of a two-valued ``table`` at every pixel ``(x, y)`` of an image
    of ``shape`` (rows, cols), as float32 ``(x values, y values, inside)``: the same
    numbers as a look-up of ``np.mgrid`` cast to float32, without the whole-image
    temporaries (a 2048² camera's remap maps in a pass instead of 0.1 s of them)."""
    if table.shape[2] != 2:
        raise ValueError(f"grid_raster needs a table of two values per node, got {table.shape[2]}")
    t = np.ascontiguousarray(table, dtype=np.float64)
    mx = np.empty(shape, np.float32)
    my = np.empty(shape, np.float32)
    ok = np.empty(shape, np.bool_)
    _lookup_raster(t, float(origin[0]), float(origin[1]), float(step), mx, my, ok)
    return mx, my, ok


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
