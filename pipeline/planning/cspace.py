"""The configuration space of a disk robot on an occupancy grid.

The clearance lattice holds the exact Euclidean distance (cells) from every point of
the half-cell lattice (cell corners, edge midpoints, centres) to the union of the *closed
squares* of the blocked cells: an exact distance transform whose sources are the lattice
points of the blocked squares (seen from a lattice point, the nearest point of a union of
grid squares is always one of those: a corner or a perpendicular foot at an edge
midpoint). The field is 1-Lipschitz, so a point ``p`` has clearance at least
``lattice[f] - |p - f|`` (and at most ``lattice[f] + |p - f|``) for its nearest lattice
point ``f``: this gives a sphere-tracing line-of-sight test that certifies most of a
segment quickly. Where the bound is too close to the radius to decide, the test falls
back to the exact distance (float64) between that piece of the segment and the closed
squares of the *boundary* blocked cells (:class:`Boundary`), so clearance is exact:
touching is allowed (distance = radius, as the independent checker allows it) and a gap
of exactly 2r is passable. No path the tests accept brings a disk closer than its radius
(less ``TOUCH_TOL``) to a blocked square.
"""

from __future__ import annotations

import math

import cv2
import numba as nb
import numpy as np

#: Half the cell diagonal plus a little: a cell whose centre has clearance >= r + this is
#: clear for a disk of radius r at every point of the closed cell (used by generators).
CELL_MARGIN = 0.75
#: Smallest certified step of the line-of-sight tracer (cells); closer than this to the
#: inflated obstacles the tracer hands over to the exact piece test.
TRACE_MIN_STEP = 0.02
#: Length (cells) of the pieces checked exactly where the tracer stalls.
EXACT_PIECE = 0.5
#: A disk may come this much (cells) closer than its radius to a blocked square: rounding
#: only; the checker allows 1e-6 µm.
TOUCH_TOL = 1.0e-9
#: Clearance assigned when the grid holds no blocked cell (cells).
NO_OBSTACLE = 1.0e7


def clearance_lattice(blocked: np.ndarray) -> np.ndarray:
    """Exact distance (cells, float32) from every half-cell lattice point to the blocked squares.

    Entry ``[m, n]`` is the point ``(x, y) = (n / 2, m / 2)`` cells: corners, edge
    midpoints and centres of all cells; shape ``(2H + 1, 2W + 1)``.
    """
    blocked = np.asarray(blocked, bool)
    h, w = blocked.shape
    if not blocked.any():
        return np.full((2 * h + 1, 2 * w + 1), NO_OBSTACLE, np.float32)
    fine = np.ones((2 * h + 1, 2 * w + 1), np.uint8)
    fine[1::2, 1::2][blocked] = 0
    fine = cv2.erode(fine, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=1)
    dist = cv2.distanceTransform(fine, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.ascontiguousarray(dist * 0.5, dtype=np.float32)


def cell_clearance(lattice: np.ndarray) -> np.ndarray:
    """Clearance at the cell centres from a :func:`clearance_lattice` (cells)."""
    return np.ascontiguousarray(lattice[1::2, 1::2])


def clearance_field(blocked: np.ndarray) -> np.ndarray:
    """Exact distance (cells, float32) from every cell centre to the blocked squares."""
    return cell_clearance(clearance_lattice(blocked))


def centre_bounds(area: tuple[float, float, float, float], radius: float) -> tuple[float, float, float, float]:
    """Rectangle where a disk centre keeps the whole disk inside ``area`` (cells)."""
    x0, y0, x1, y1 = area
    return (x0 + radius, y0 + radius, x1 - radius, y1 - radius)


class Boundary:
    """Blocked cells with a free 4-neighbour, by row (CSR): ``row_start[i]:row_start[i+1]``
    index the sorted columns ``cols`` of row ``i``. The nearest blocked point seen from any
    point of the grid lies on one of these squares."""

    def __init__(self, blocked: np.ndarray):
        b = np.asarray(blocked, bool)
        pad = np.pad(b, 1, constant_values=True)
        free_nb = (~pad[:-2, 1:-1]) | (~pad[2:, 1:-1]) | (~pad[1:-1, :-2]) | (~pad[1:-1, 2:])
        ii, jj = np.nonzero(b & free_nb)  # row-major: rows sorted, columns sorted
        self.row_start = np.zeros(b.shape[0] + 1, np.int64)
        np.add.at(self.row_start, ii + 1, 1)
        self.row_start = np.cumsum(self.row_start)
        self.cols = np.ascontiguousarray(jj, np.int64)


def free_cells(clearance: np.ndarray, radius: float, area: tuple[float, float, float, float]) -> np.ndarray:
    """Cells whose centre is a valid position for a disk of ``radius`` (uint8 mask).

    The centre's exact clearance must be at least the radius (touching allowed) and the
    disk inside ``area``; moves between cells are still checked with :func:`segment_is_clear`.
    """
    h, w = clearance.shape
    cx0, cy0, cx1, cy1 = centre_bounds(area, radius)
    xs = np.arange(w) + 0.5
    ys = np.arange(h) + 0.5
    inside = ((ys >= cy0) & (ys <= cy1))[:, None] & ((xs >= cx0) & (xs <= cx1))[None, :]
    # float32 lattice: a centre within rounding of the radius is decided by the exact test
    return np.ascontiguousarray((clearance >= radius + 1e-3) & inside, dtype=np.uint8)


def exact_free_cells(
    clearance: np.ndarray, boundary: Boundary, radius: float, area: tuple[float, float, float, float]
) -> np.ndarray:
    """:func:`free_cells` plus the centres whose float32 clearance is within rounding of
    the radius, decided in float64 by :func:`exact_point_clearance` (uint8 mask)."""
    free = free_cells(clearance, radius, area)
    h, w = clearance.shape
    cx0, cy0, cx1, cy1 = centre_bounds(area, radius)
    ii, jj = np.nonzero((clearance >= radius - 1e-3) & (clearance < radius + 1e-3))
    for i, j in zip(ii.tolist(), jj.tolist()):
        x, y = j + 0.5, i + 0.5
        if (
            cx0 <= x <= cx1
            and cy0 <= y <= cy1
            and exact_point_clearance(boundary.row_start, boundary.cols, x, y, radius + 1.0) >= radius - TOUCH_TOL
        ):
            free[i, j] = 1
    return free


@nb.njit(cache=True, nogil=True)
def point_clearance_bound(lattice, x, y):
    """Lower bound of the clearance (cells) at point (x, y) from the nearest lattice
    point (at most 0.36 cells off); -1 outside the grid."""
    h2, w2 = lattice.shape
    n = int(math.floor(2.0 * x + 0.5))
    m = int(math.floor(2.0 * y + 0.5))
    if x < 0.0 or y < 0.0 or m >= h2 or n >= w2:
        return -1.0
    return lattice[m, n] - math.hypot(x - 0.5 * n, y - 0.5 * m)


@nb.njit(cache=True, nogil=True)
def _segment_box_distance(ax, ay, bx, by, x0, y0, x1, y1):
    """Exact distance from segment a-b to the closed box [x0, x1] x [y0, y1]."""
    dx = bx - ax
    dy = by - ay
    lo = 0.0
    hi = 1.0
    meets = True
    for k in range(2):
        d = dx if k == 0 else dy
        a = ax if k == 0 else ay
        blo = x0 if k == 0 else y0
        bhi = x1 if k == 0 else y1
        if abs(d) < 1e-300:
            if a < blo or a > bhi:
                meets = False
        else:
            t1 = (blo - a) / d
            t2 = (bhi - a) / d
            lo = max(lo, min(t1, t2))
            hi = min(hi, max(t1, t2))
    if meets and lo <= hi:
        return 0.0
    best = math.inf
    for k in range(2):
        px = ax if k == 0 else bx
        py = ay if k == 0 else by
        ex = max(max(x0 - px, px - x1), 0.0)
        ey = max(max(y0 - py, py - y1), 0.0)
        best = min(best, math.hypot(ex, ey))
    den = dx * dx + dy * dy
    for k in range(4):
        cx = x0 if k % 2 == 0 else x1
        cy = y0 if k < 2 else y1
        u = 0.0
        if den > 0.0:
            u = min(max(((cx - ax) * dx + (cy - ay) * dy) / den, 0.0), 1.0)
        best = min(best, math.hypot(cx - ax - u * dx, cy - ay - u * dy))
    return best


@nb.njit(cache=True, nogil=True)
def exact_segment_clearance(row_start, cols, ax, ay, bx, by, limit):
    """Exact distance (cells, float64) from segment a-b to the boundary blocked squares,
    capped at ``limit`` (squares farther than that are not visited)."""
    h = row_start.shape[0] - 1
    i0 = max(int(math.floor(min(ay, by) - limit)) - 1, 0)
    i1 = min(int(math.floor(max(ay, by) + limit)) + 1, h - 1)
    j0 = int(math.floor(min(ax, bx) - limit)) - 1
    j1 = int(math.floor(max(ax, bx) + limit)) + 1
    best = limit
    cx = 0.5 * (ax + bx)
    cy = 0.5 * (ay + by)
    reach = limit + 0.5 * math.hypot(bx - ax, by - ay) + 1.5  # squares farther are not needed
    for i in range(i0, i1 + 1):
        a = row_start[i]
        b = row_start[i + 1]
        if a == b:
            continue
        dy = max(abs(i + 0.5 - cy) - 0.5, 0.0)
        if dy > reach:
            continue
        half = math.sqrt(reach * reach - dy * dy)
        lo = max(j0, int(math.floor(cx - half)))
        hi = min(j1, int(math.floor(cx + half)))
        k = a + np.searchsorted(cols[a:b], lo)
        while k < b and cols[k] <= hi:
            j = cols[k]
            d = _segment_box_distance(ax, ay, bx, by, float(j), float(i), j + 1.0, i + 1.0)
            if d < best:
                best = d
            k += 1
    return best


@nb.njit(cache=True, nogil=True)
def exact_point_clearance(row_start, cols, x, y, limit):
    """Exact distance (cells) from point (x, y) to the boundary blocked squares, capped."""
    return exact_segment_clearance(row_start, cols, x, y, x, y, limit)


@nb.njit(cache=True, nogil=True)
def segment_is_clear(lattice, row_start, cols, ax, ay, bx, by, radius, exact):
    """True when every point of segment a-b is certified at clearance >= radius.

    Sphere tracing: at each point the clearance bound minus the radius is a distance the
    tracer may advance with every skipped point certified (1-Lipschitz field). Where that
    step falls below ``TRACE_MIN_STEP`` the segment is refused if even the upper bound is
    below the radius, or if ``exact`` is False (conservative: used for the long any-angle
    shortcuts); with ``exact`` the next ``EXACT_PIECE`` of the segment is decided by
    :func:`exact_segment_clearance`, so touching passes (used for moves between
    neighbouring vertices, the start and the goal: a gap of exactly 2r is passable).
    """
    length = math.hypot(bx - ax, by - ay)
    ux = 0.0
    uy = 0.0
    if length > 0.0:
        ux = (bx - ax) / length
        uy = (by - ay) / length
    s = 0.0
    h2, w2 = lattice.shape
    while True:
        px = ax + ux * s
        py = ay + uy * s
        step = point_clearance_bound(lattice, px, py) - radius
        if step < TRACE_MIN_STEP:
            if px < 0.0 or py < 0.0 or px > 0.5 * (w2 - 1) or py > 0.5 * (h2 - 1):
                return False
            n = int(math.floor(2.0 * px + 0.5))
            m = int(math.floor(2.0 * py + 0.5))
            if not exact or lattice[m, n] + math.hypot(px - 0.5 * n, py - 0.5 * m) < radius - 1e-3:
                return False
            e = min(s + EXACT_PIECE, length)
            d = exact_segment_clearance(row_start, cols, px, py, ax + ux * e, ay + uy * e, radius + 1.0)
            if d < radius - TOUCH_TOL:
                return False
            if e >= length:
                return True
            s = e
            continue
        if s >= length:
            return True
        s = min(s + step, length)
