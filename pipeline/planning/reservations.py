"""Reservations: the constant-velocity segments of higher-priority robots, bucketed.

:class:`ReservationTable` holds the segment rows used by :mod:`.intervals` and a coarse
grid of square buckets (CSR layout). A segment is listed in every bucket whose square
comes within ``R`` of the segment's swept points, so a query at a point (or over the
bounding box of a move) sees every segment that can touch it and, in the usual case of
robots far apart, none at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from oetdm.pipeline.planning.intervals import INF

#: Extra centre distance (cells) added to every pair's sum of radii.
PAIR_MARGIN = 1.0e-3


@dataclass(frozen=True)
class ReservationTable:
    """Segments ``(t0, t1, ax, ay, wx, wy, R)`` and their bucket index (cells, time units)."""

    segments: np.ndarray  # (M, 7) float64
    bucket_size: float
    n_bx: int
    n_by: int
    bucket_start: np.ndarray  # (n_bx * n_by + 1,) int64
    bucket_items: np.ndarray  # int64 segment ids

    @property
    def count(self) -> int:
        return int(self.segments.shape[0])


def path_segments(points: np.ndarray, rr: float) -> list[tuple[float, ...]]:
    """Rows for a path ``(t, x, y)`` held at its last point forever; ``rr``: overlap distance."""
    rows: list[tuple[float, ...]] = []
    for k in range(len(points) - 1):
        t0, x0, y0 = points[k]
        t1, x1, y1 = points[k + 1]
        dt = t1 - t0
        if dt <= 0.0:
            continue
        rows.append((t0, t1, x0, y0, (x1 - x0) / dt, (y1 - y0) / dt, rr))
    t_end, xe, ye = points[-1]
    rows.append((t_end, INF, xe, ye, 0.0, 0.0, rr))
    return rows


def static_segment(x: float, y: float, rr: float) -> tuple[float, ...]:
    """A robot that never moves from (x, y)."""
    return (0.0, INF, x, y, 0.0, 0.0, rr)


def build_table(
    rows: list[tuple[float, ...]], grid_shape: tuple[int, int], bucket_size: float = 64.0
) -> ReservationTable:
    """Bucket the rows over a grid of ``grid_shape`` (rows, cols) cells."""
    h, w = grid_shape
    n_bx = max(1, math.ceil(w / bucket_size))
    n_by = max(1, math.ceil(h / bucket_size))
    segs = np.asarray(rows, np.float64).reshape(-1, 7)
    lists: list[list[int]] = [[] for _ in range(n_bx * n_by)]
    half_diag = bucket_size * math.sqrt(0.5)
    bx_c = (np.arange(n_bx) + 0.5) * bucket_size
    by_c = (np.arange(n_by) + 0.5) * bucket_size
    cx, cy = np.meshgrid(bx_c, by_c)
    for k, (t0, t1, ax, ay, wx, wy, rr) in enumerate(segs):
        dur = 0.0 if t1 >= INF else t1 - t0
        bx, by = ax + wx * dur, ay + wy * dur
        near = _distance_to_segment(cx, cy, ax, ay, bx, by) <= rr + half_diag
        for b in np.flatnonzero(near.ravel()):
            lists[b].append(k)
    start = np.zeros(n_bx * n_by + 1, np.int64)
    start[1:] = np.cumsum([len(x) for x in lists])
    items = np.fromiter((k for x in lists for k in x), np.int64, count=int(start[-1]))
    return ReservationTable(segs, float(bucket_size), n_bx, n_by, start, items)


def _distance_to_segment(px: np.ndarray, py: np.ndarray, ax: float, ay: float, bx: float, by: float) -> np.ndarray:
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    if den <= 0.0:
        return np.hypot(px - ax, py - ay)
    u = np.clip(((px - ax) * dx + (py - ay) * dy) / den, 0.0, 1.0)
    return np.hypot(px - (ax + u * dx), py - (ay + u * dy))
