"""Continuous-time collision intervals between disks on constant-velocity segments.

A *reservation segment* is a row ``(t0, t1, ax, ay, wx, wy, R)``: another robot at
``(ax, ay) + (wx, wy) * (t - t0)`` for ``t`` in ``[t0, t1]`` (``t1`` may be ``INF`` for a
robot holding its goal), ``R`` the centre distance below which the two disks overlap
(sum of radii plus a small margin). Units: cells and unit-speed time.

- :func:`point_blocked_interval`: when a robot *resting* at a point overlaps the segment
  (a quadratic in t).
- :func:`departure_blocked_interval`: the exact set of departure times for which a
  straight move ``p -> q`` at unit speed overlaps the segment. In the plane of
  (time into the move s, absolute time t) the overlap set is an ellipse (or a strip)
  intersected with the rectangle ``[0, tau] x [t0, t1]``, a convex set; the departure time
  is ``t - s``, a linear function, so the blocked departures form one interval whose ends
  are reached at a rectangle corner, on an edge where the quadratic vanishes, or at a
  tangent point of the ellipse. All candidates are evaluated in closed form. This
  replaces the fixed waiting step of the original AA-SIPP(m) by the exact earliest
  collision-free departure.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

INF = 1.0e18
#: Times beyond this are "never" (INF minus a finite duration rounds to about INF).
NEVER = 0.5 * INF
_TINY = 1.0e-12


@nb.njit(cache=True, nogil=True)
def _roots(a, b, c):
    """Real roots of a t^2 + b t + c (a > 0): (count, r1, r2) with r1 <= r2."""
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return 0, 0.0, 0.0
    sq = math.sqrt(disc)
    if b >= 0.0:
        q = -0.5 * (b + sq)
    else:
        q = -0.5 * (b - sq)
    r1 = q / a
    r2 = c / q if q != 0.0 else r1
    if r1 > r2:
        r1, r2 = r2, r1
    return 2, r1, r2


@nb.njit(cache=True, nogil=True)
def point_blocked_interval(qx, qy, t0, t1, ax, ay, wx, wy, rr):
    """Closed time interval when a disk resting at q overlaps a reservation segment.

    Returns ``(found, lo, hi)``.
    """
    ex = qx - ax + wx * t0
    ey = qy - ay + wy * t0
    a = wx * wx + wy * wy
    c = ex * ex + ey * ey - rr * rr
    if a < _TINY:
        if c <= 0.0:
            return True, t0, t1
        return False, 0.0, 0.0
    b = -2.0 * (ex * wx + ey * wy)
    n, r1, r2 = _roots(a, b, c)
    if n == 0:
        return False, 0.0, 0.0
    lo = max(r1, t0)
    hi = min(r2, t1)
    if lo > hi:
        return False, 0.0, 0.0
    return True, lo, hi


@nb.njit(cache=True, nogil=True)
def departure_blocked_interval(px, py, qx, qy, tau, t0, t1, ax, ay, wx, wy, rr):
    """Departure times for which the move p -> q (duration tau) overlaps a segment.

    Returns ``(found, lo, hi)``: every departure in ``[lo, hi]`` collides (closure of the
    exact set), every other departure is clear of this segment.
    """
    if tau > 0.0:
        ux = (qx - px) / tau
        uy = (qy - py) / tau
    else:
        ux = 0.0
        uy = 0.0
    cx = px - ax + wx * t0
    cy = py - ay + wy * t0
    r2 = rr * rr
    fmin = INF * 10.0
    fmax = -INF * 10.0
    # corners of [0, tau] x [t0, t1]
    for k in range(2):
        s = 0.0 if k == 0 else tau
        for m in range(2):
            t = t0 if m == 0 else t1
            dx = cx + ux * s - wx * t
            dy = cy + uy * s - wy * t
            if dx * dx + dy * dy <= r2:
                f = t - s
                fmin = min(fmin, f)
                fmax = max(fmax, f)
    # edges s = const: |E - W t|^2 = R^2
    aw = wx * wx + wy * wy
    if aw > _TINY:
        for k in range(2):
            s = 0.0 if k == 0 else tau
            ex = cx + ux * s
            ey = cy + uy * s
            n, ra, rb = _roots(aw, -2.0 * (ex * wx + ey * wy), ex * ex + ey * ey - r2)
            if n > 0:
                for t in (ra, rb):
                    if t0 <= t <= t1:
                        fmin = min(fmin, t - s)
                        fmax = max(fmax, t - s)
    # edges t = const: |F + u s|^2 = R^2
    au = ux * ux + uy * uy
    if au > _TINY:
        for m in range(2):
            t = t0 if m == 0 else t1
            fx = cx - wx * t
            fy = cy - wy * t
            n, ra, rb = _roots(au, 2.0 * (fx * ux + fy * uy), fx * fx + fy * fy - r2)
            if n > 0:
                for s in (ra, rb):
                    if 0.0 <= s <= tau:
                        fmin = min(fmin, t - s)
                        fmax = max(fmax, t - s)
    # tangent points: D = C + u s - W t with D perpendicular to (u - W), |D| = R
    det = wx * uy - ux * wy
    vx = ux - wx
    vy = uy - wy
    vn = math.hypot(vx, vy)
    if abs(det) > _TINY and vn > _TINY:
        nx = -vy / vn
        ny = vx / vn
        for sign in (-1.0, 1.0):
            dx = sign * rr * nx - cx
            dy = sign * rr * ny - cy
            s = (-dx * wy + wx * dy) / det
            t = (ux * dy - uy * dx) / det
            if 0.0 <= s <= tau and t0 <= t <= t1:
                fmin = min(fmin, t - s)
                fmax = max(fmax, t - s)
    if fmin > fmax:
        return False, 0.0, 0.0
    return True, fmin, fmax


@nb.njit(cache=True, nogil=True)
def sort_intervals(lo, hi, count):
    """Sort the first ``count`` intervals by start, in place (insertion sort: counts are small)."""
    for k in range(1, count):
        a = lo[k]
        b = hi[k]
        m = k - 1
        while m >= 0 and lo[m] > a:
            lo[m + 1] = lo[m]
            hi[m + 1] = hi[m]
            m -= 1
        lo[m + 1] = a
        hi[m + 1] = b


@nb.njit(cache=True, nogil=True)
def complement_into(lo, hi, count, horizon, out_lo, out_hi, at):
    """Write the safe intervals (complement in ``[0, horizon]`` of ``count`` closed blocked
    intervals, sorted in place) to ``out_*[at:]``; returns how many were written."""
    sort_intervals(lo, hi, count)
    t = 0.0
    n = 0
    for k in range(count):
        if lo[k] > t:
            out_lo[at + n] = t
            out_hi[at + n] = lo[k]
            n += 1
        if hi[k] > t:
            t = hi[k]
        if t >= NEVER:
            break
    if t < NEVER:
        out_lo[at + n] = t
        out_hi[at + n] = horizon
        n += 1
    return n


@nb.njit(cache=True, nogil=True)
def complement_intervals(lo, hi, count, horizon):
    """Safe intervals as new arrays (see :func:`complement_into`)."""
    out_lo = np.empty(count + 1, np.float64)
    out_hi = np.empty(count + 1, np.float64)
    n = complement_into(lo.copy(), hi.copy(), count, horizon, out_lo, out_hi, 0)
    return out_lo[:n], out_hi[:n]


@nb.njit(cache=True, nogil=True)
def earliest_clear_time(lo, hi, count, t_from):
    """Smallest t >= t_from outside every closed blocked interval (may be their end)."""
    t = t_from
    moved = True
    while moved:
        moved = False
        for k in range(count):
            if lo[k] <= t < hi[k]:
                t = hi[k]
                moved = True
    return t
