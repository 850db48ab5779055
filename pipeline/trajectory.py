"""The one trajectory model: a robot's timed poses (sample frame: µm, s, rad).

A :class:`PoseTrack` holds rows ``(t, x, y, θ)``, piecewise linear, held at the last row
afterwards; the mission planner builds them and the pattern scheduler steps along them.
:func:`trajectory_from_path` gives a planner path ``(t, x, y)`` its headings: positions
stay the plan's (every row of the path is a row of the track, so the checker's verdict
holds), and the heading turns the chamber opening towards the direction of travel: the
robot turns while it waits before a move when it can, otherwise during the first part of
the move, never faster than ``max_omega_rad_s``. Turning in place does not change the disk
a robot covers, so headings never affect collisions. After the last move the heading can
be turned to face a target (e.g. the sphere to collect).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseTrack:
    """A robot's planned motion: rows ``(t s, x µm, y µm, θ rad)``, piecewise linear,
    held at the last row afterwards. Headings are interpolated along the shortest arc."""

    rows: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.rows[-1, 0])

    def pose_at(self, t_s: float) -> tuple[float, float, float]:
        """(x, y, θ) at time ``t_s`` (held before the first row and after the last)."""
        r = self.rows
        if t_s <= r[0, 0]:
            return float(r[0, 1]), float(r[0, 2]), float(r[0, 3])
        if t_s >= r[-1, 0]:
            return float(r[-1, 1]), float(r[-1, 2]), float(r[-1, 3])
        k = int(np.searchsorted(r[:, 0], t_s, side="right")) - 1
        t0, t1 = r[k, 0], r[k + 1, 0]
        f = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        x = r[k, 1] + f * (r[k + 1, 1] - r[k, 1])
        y = r[k, 2] + f * (r[k + 1, 2] - r[k, 2])
        return float(x), float(y), float(r[k, 3] + f * _wrap(r[k + 1, 3] - r[k, 3]))

    @property
    def path(self) -> np.ndarray:
        """Rows ``(t, x, y)`` for the checker."""
        return self.rows[:, :3]

    def sample(self, dt_s: float) -> np.ndarray:
        """Rows ``(t, x, y, θ)`` every ``dt_s`` from 0 to the end (inclusive)."""
        if not dt_s > 0:
            raise ValueError("dt_s must be > 0")
        n = int(math.floor(self.duration_s / dt_s + 1e-9)) + 1
        ts = np.arange(n) * dt_s
        if ts[-1] < self.duration_s:
            ts = np.append(ts, self.duration_s)
        return np.array([(float(t), *self.pose_at(float(t))) for t in ts])


def _angle_at(keys: np.ndarray, t: float) -> float:
    if t <= keys[0, 0] or len(keys) == 1:
        return float(keys[0, 1])
    if t >= keys[-1, 0]:
        return float(keys[-1, 1])
    k = int(np.searchsorted(keys[:, 0], t, side="right") - 1)
    t0, a0 = keys[k]
    t1, a1 = keys[k + 1]
    if t1 <= t0:
        return float(a1)
    return float(a0 + _wrap(a1 - a0) * (t - t0) / (t1 - t0))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def trajectory_from_path(
    points: np.ndarray,
    theta0: float,
    max_omega_rad_s: float = math.pi / 2,
    face: tuple[float, float] | None = None,
) -> PoseTrack:
    """Headings for a planned path ``(t, x, y)`` (s, µm) starting at heading ``theta0``.

    ``face``: a point (µm) the chamber opening should face at the end (e.g. the target);
    by default the heading of the last move is kept.
    """
    pts = np.asarray(points, float)
    keys: list[tuple[float, float]] = [(0.0, float(theta0))]
    theta = float(theta0)
    free_since = 0.0  # when the robot last stopped (it may turn from then on)
    for k in range(len(pts) - 1):
        t0, x0, y0 = pts[k]
        t1, x1, y1 = pts[k + 1]
        if math.hypot(x1 - x0, y1 - y0) <= 1e-9:
            continue
        target = math.atan2(y1 - y0, x1 - x0)
        turn = abs(_wrap(target - theta)) / max_omega_rad_s
        start = max(free_since, t0 - turn)  # turn during the wait if there is one
        keys.append((start, theta))
        keys.append((start + turn, theta + _wrap(target - theta)))
        theta = target
        free_since = t1
    if face is not None:
        xe, ye = pts[-1, 1], pts[-1, 2]
        if math.hypot(face[0] - xe, face[1] - ye) > 1e-9:
            target = math.atan2(face[1] - ye, face[0] - xe)
            t_end = max(float(pts[-1, 0]), keys[-1][0])
            keys.append((t_end, theta))
            keys.append((t_end + abs(_wrap(target - theta)) / max_omega_rad_s, theta + _wrap(target - theta)))
    arr = np.array(keys, float)
    arr[:, 0] = np.maximum.accumulate(arr[:, 0])
    times = np.union1d(pts[:, 0], arr[:, 0])
    xs = np.interp(times, pts[:, 0], pts[:, 1])
    ys = np.interp(times, pts[:, 0], pts[:, 2])
    thetas = [_angle_at(arr, float(t)) for t in times]
    return PoseTrack(np.column_stack([times, xs, ys, thetas]))


def trajectories_from_answer(
    answer: dict,
    thetas: dict[str, float] | None = None,
    max_omega_rad_s: float = math.pi / 2,
    faces: dict[str, tuple[float, float]] | None = None,
) -> dict[str, PoseTrack]:
    """One :class:`PoseTrack` per planned robot of an ``oetdm plan`` answer."""
    thetas = thetas or {}
    faces = faces or {}
    return {
        rid: trajectory_from_path(np.asarray(p, float), thetas.get(rid, 0.0), max_omega_rad_s, faces.get(rid))
        for rid, p in answer["paths"].items()
    }
