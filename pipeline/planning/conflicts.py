"""Exact first contact between two planned disk motions (cells, unit-speed time).

Paths are rows ``(t, x, y)`` from t = 0, piecewise linear, held at their last row forever.
Between the merged breakpoints of two paths the relative motion is linear, so the closest
approach of every piece is closed-form. Used by the high-level search (:mod:`.pbs`) to
find which robots still collide; the independent checker (:mod:`pipeline.checker`)
verifies the final answer on its own.
"""

from __future__ import annotations

import numpy as np


def _positions(pts: np.ndarray, times: np.ndarray) -> np.ndarray:
    t = pts[:, 0]
    if len(pts) == 1:
        return np.repeat(pts[:1, 1:3], len(times), axis=0)
    x = np.interp(times, t, pts[:, 1])
    y = np.interp(times, t, pts[:, 2])
    return np.stack([x, y], axis=1)


def first_contact(pa: np.ndarray, pb: np.ndarray, rr: float) -> float | None:
    """Earliest time at which the centres come closer than ``rr``, or None."""
    times = np.unique(np.concatenate([pa[:, 0], pb[:, 0]]))
    rel = _positions(pa, times) - _positions(pb, times)
    if len(times) == 1:
        return float(times[0]) if np.hypot(*rel[0]) < rr else None
    p, e = rel[:-1], rel[1:] - rel[:-1]
    ee = (e * e).sum(axis=1)
    u = np.where(ee > 0, np.clip(-(p * e).sum(axis=1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0), 0.0)
    c = p + e * u[:, None]
    bad = np.flatnonzero(np.hypot(c[:, 0], c[:, 1]) < rr)
    if bad.size:
        k = int(bad[0])
        # first time inside the piece where the distance drops below rr
        a, b, cc = ee[k], 2.0 * (p[k] * e[k]).sum(), (p[k] * p[k]).sum() - rr * rr
        s = 0.0
        if cc >= 0.0 and a > 0.0:
            s = max(0.0, (-b - np.sqrt(max(b * b - 4 * a * cc, 0.0))) / (2 * a))
        return float(times[k] + s * (times[k + 1] - times[k]))
    if np.hypot(*rel[-1]) < rr:  # both holding their goals
        return float(times[-1])
    return None
