"""Independent safety check of a multi-robot plan (sample frame: µm, s).

Written apart from the planner and sharing none of its geometry: robot-robot clearance
is the exact closest approach of the two piecewise-linear motions over every piece
between their merged breakpoints (and after both have stopped); robot-obstacle
clearance is the exact distance between each swept centre segment and the closed squares
of the blocked cells (not the planner's inflated map); plus the speed limit, the start
and goal positions, the time format and the working area (the whole disk inside). Two
robots that start closer than touching (pressed together, or measured so) may only move
apart until they are clear, and must not touch again.

:func:`check_plan` returns a list of :class:`Violation`; an empty list means the plan may
run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KINDS = ("format", "start", "goal", "speed", "working_area", "obstacle", "robot")


@dataclass(frozen=True)
class Violation:
    """One broken rule: ``kind`` (see ``KINDS``), robots involved, time (s), detail."""

    kind: str
    robots: tuple[str, ...]
    time_s: float
    detail: str


@dataclass(frozen=True)
class RobotTask:
    """What a robot was asked to do: centre start and goal (µm) and disk radius (µm)."""

    id: str
    start: tuple[float, float]
    goal: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class ObstacleMap:
    """Blocked cells: ``blocked[i, j]`` is the square [j, j+1) x [i, i+1) times the resolution."""

    blocked: np.ndarray
    resolution_um: float
    origin_um: tuple[float, float] = (0.0, 0.0)

    @property
    def extent_um(self) -> tuple[float, float, float, float]:
        h, w = self.blocked.shape
        x0, y0 = self.origin_um
        return (x0, y0, x0 + w * self.resolution_um, y0 + h * self.resolution_um)


def check_plan(
    paths: dict[str, np.ndarray],
    tasks: list[RobotTask],
    obstacles: ObstacleMap,
    speed_um_s: float,
    working_area: tuple[float, float, float, float] | None = None,
    tol_um: float = 1e-6,
    robots_at_rest: list[RobotTask] | None = None,
) -> list[Violation]:
    """All violations of the plan ``paths`` (id -> rows ``(t, x, y)``, µm and s).

    ``robots_at_rest``: robots without a path that stay at their start forever (e.g.
    the ones the planner could not move); they count as obstacles for the others.
    """
    area = working_area if working_area is not None else obstacles.extent_um
    by_id = {t.id: t for t in tasks}
    out: list[Violation] = []
    motions: dict[str, np.ndarray] = {}
    for rid, pts in paths.items():
        pts = np.asarray(pts, float)
        task = by_id.get(rid)
        if task is None:
            out.append(Violation("format", (rid,), 0.0, "path for an unknown robot"))
            continue
        problems = _format_violations(rid, pts)
        out += problems
        if problems:
            continue
        motions[rid] = pts
        out += _endpoint_violations(task, pts, tol_um)
        out += _speed_violations(rid, pts, speed_um_s)
        out += _area_violations(task, pts, area, tol_um)
        out += _obstacle_violations(task, pts, obstacles, tol_um)
    for rest in robots_at_rest or []:
        motions[rest.id] = np.array([[0.0, rest.start[0], rest.start[1]]])
        by_id[rest.id] = rest
    ids = sorted(motions)
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            ra, rb = by_id[ids[a]].radius, by_id[ids[b]].radius
            v = _pair_violation(ids[a], ids[b], motions[ids[a]], motions[ids[b]], ra + rb, tol_um)
            if v is not None:
                out.append(v)
    return out


def _format_violations(rid: str, pts: np.ndarray) -> list[Violation]:
    if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
        return [Violation("format", (rid,), 0.0, "path must be a non-empty list of [t, x, y]")]
    if not np.all(np.isfinite(pts[:, :3])):
        return [Violation("format", (rid,), 0.0, "non-finite values")]
    if abs(pts[0, 0]) > 1e-9:
        return [Violation("format", (rid,), float(pts[0, 0]), "path must begin at t = 0")]
    dt = np.diff(pts[:, 0])
    if np.any(dt < 0):
        k = int(np.argmax(dt < 0))
        return [Violation("format", (rid,), float(pts[k, 0]), "times decrease")]
    return []


def _endpoint_violations(task: RobotTask, pts: np.ndarray, tol: float) -> list[Violation]:
    out = []
    if math.hypot(pts[0, 1] - task.start[0], pts[0, 2] - task.start[1]) > tol:
        out.append(
            Violation("start", (task.id,), 0.0, f"path begins at {pts[0, 1:3].tolist()}, start is {list(task.start)}")
        )
    if math.hypot(pts[-1, 1] - task.goal[0], pts[-1, 2] - task.goal[1]) > tol:
        out.append(
            Violation(
                "goal",
                (task.id,),
                float(pts[-1, 0]),
                f"path ends at {pts[-1, 1:3].tolist()}, goal is {list(task.goal)}",
            )
        )
    return out


def _speed_violations(rid: str, pts: np.ndarray, speed: float) -> list[Violation]:
    dt = np.diff(pts[:, 0])
    dist = np.hypot(np.diff(pts[:, 1]), np.diff(pts[:, 2]))
    limit = speed * dt * (1.0 + 1e-9) + 1e-9
    bad = np.flatnonzero(dist > limit)
    out = []
    for k in bad[:1]:
        v = dist[k] / dt[k] if dt[k] > 0 else math.inf
        out.append(Violation("speed", (rid,), float(pts[k, 0]), f"{v:.6g} µm/s > {speed:g} µm/s ({len(bad)} pieces)"))
    return out


def _area_violations(task: RobotTask, pts: np.ndarray, area, tol: float) -> list[Violation]:
    x0, y0, x1, y1 = area
    r = task.radius - tol
    x, y = pts[:, 1], pts[:, 2]
    bad = np.flatnonzero((x - r < x0) | (x + r > x1) | (y - r < y0) | (y + r > y1))
    if bad.size == 0:
        return []
    k = int(bad[0])
    return [
        Violation("working_area", (task.id,), float(pts[k, 0]), f"disk at {pts[k, 1:3].tolist()} leaves {list(area)}")
    ]


def _boundary_cells(blocked: np.ndarray) -> np.ndarray:
    """(i, j) of blocked cells with a free 4-neighbour inside the grid."""
    b = np.asarray(blocked, bool)
    pad = np.pad(b, 1, constant_values=True)
    free_nb = (~pad[:-2, 1:-1]) | (~pad[2:, 1:-1]) | (~pad[1:-1, :-2]) | (~pad[1:-1, 2:])
    return np.argwhere(b & free_nb)


def _obstacle_violations(task: RobotTask, pts: np.ndarray, obs: ObstacleMap, tol: float) -> list[Violation]:
    res = obs.resolution_um
    ox, oy = obs.origin_um
    h, w = obs.blocked.shape
    # a centre inside a blocked cell (possibly deep inside an obstacle)
    j = np.floor((pts[:, 1] - ox) / res).astype(int)
    i = np.floor((pts[:, 2] - oy) / res).astype(int)
    inside = (i >= 0) & (j >= 0) & (i < h) & (j < w)
    hit = np.zeros(len(pts), bool)
    hit[inside] = obs.blocked[i[inside], j[inside]]
    if hit.any():
        k = int(np.argmax(hit))
        return [Violation("obstacle", (task.id,), float(pts[k, 0]), "centre inside a blocked cell")]
    cells = _boundary_cells(obs.blocked)
    if cells.size == 0:
        return []
    order = np.argsort(cells[:, 0], kind="stable")
    cells = cells[order]
    rows = cells[:, 0]
    segs = [(pts[k], pts[k + 1]) for k in range(len(pts) - 1)] or [(pts[0], pts[0])]
    r = task.radius
    for p, q in segs:
        ax, ay, bx, by = p[1], p[2], q[1], q[2]
        lo_i = math.floor((min(ay, by) - r - oy) / res) - 1
        hi_i = math.floor((max(ay, by) + r - oy) / res) + 1
        a, b = np.searchsorted(rows, [lo_i, hi_i + 1])
        cand = cells[a:b]
        lo_j = math.floor((min(ax, bx) - r - ox) / res) - 1
        hi_j = math.floor((max(ax, bx) + r - ox) / res) + 1
        cand = cand[(cand[:, 1] >= lo_j) & (cand[:, 1] <= hi_j)]
        if cand.size == 0:
            continue
        sx0 = ox + cand[:, 1] * res
        sy0 = oy + cand[:, 0] * res
        d = segment_square_distance(ax, ay, bx, by, sx0, sy0, sx0 + res, sy0 + res)
        k = int(np.argmin(d))
        if d[k] < r - tol:
            return [
                Violation(
                    "obstacle",
                    (task.id,),
                    float(p[0]),
                    f"disk comes {d[k]:.6g} µm from blocked cell {cand[k].tolist()} (radius {r:g} µm)",
                )
            ]
    return []


def segment_square_distance(
    ax: float, ay: float, bx: float, by: float, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray
) -> np.ndarray:
    """Exact distances from segment a-b to the closed boxes [x0, x1] x [y0, y1]."""
    dx, dy = bx - ax, by - ay
    # slab test: does the segment meet the box?
    t_lo = np.zeros_like(x0)
    t_hi = np.ones_like(x0)
    meets = np.ones(x0.shape, bool)
    for d, a, lo, hi in ((dx, ax, x0, x1), (dy, ay, y0, y1)):
        if abs(d) < 1e-300:
            meets &= (a >= lo) & (a <= hi)
        else:
            t1 = (lo - a) / d
            t2 = (hi - a) / d
            t_lo = np.maximum(t_lo, np.minimum(t1, t2))
            t_hi = np.minimum(t_hi, np.maximum(t1, t2))
    meets &= t_lo <= t_hi
    best = np.minimum(_point_box(ax, ay, x0, y0, x1, y1), _point_box(bx, by, x0, y0, x1, y1))
    for cx, cy in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)):
        best = np.minimum(best, _point_segment(cx, cy, ax, ay, bx, by))
    return np.where(meets, 0.0, best)


def _point_box(px: float, py: float, x0, y0, x1, y1) -> np.ndarray:
    ddx = np.maximum(np.maximum(x0 - px, px - x1), 0.0)
    ddy = np.maximum(np.maximum(y0 - py, py - y1), 0.0)
    return np.hypot(ddx, ddy)


def _point_segment(px: np.ndarray, py: np.ndarray, ax: float, ay: float, bx: float, by: float) -> np.ndarray:
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    if den <= 0.0:
        return np.hypot(px - ax, py - ay)
    u = np.clip(((px - ax) * dx + (py - ay) * dy) / den, 0.0, 1.0)
    return np.hypot(px - ax - u * dx, py - ay - u * dy)


def _positions_at(pts: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Centre (x, y) at each time; before 0 at the start, after the end at the last point."""
    t = pts[:, 0]
    if len(pts) == 1:
        return np.repeat(pts[:1, 1:3], len(times), axis=0)
    # right-continuous interpolation, robust to repeated times
    k = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2)
    ta, tb = t[k], t[k + 1]
    span = tb - ta
    u = np.where(span > 0, (times - ta) / np.where(span > 0, span, 1.0), 1.0)
    u = np.clip(u, 0.0, 1.0)
    xy = pts[k, 1:3] + (pts[k + 1, 1:3] - pts[k, 1:3]) * u[:, None]
    xy[times >= t[-1]] = pts[-1, 1:3]
    return xy


def _pair_violation(ia: str, ib: str, pa: np.ndarray, pb: np.ndarray, rr: float, tol: float) -> Violation | None:
    """Earliest overlap of two disks (centre distance < rr - tol), or None. A pair that
    starts overlapping must move apart (its distance never shrinking) until clear."""
    times = np.unique(np.concatenate([pa[:, 0], pb[:, 0]]))
    da = _positions_at(pa, times)
    db = _positions_at(pb, times)
    rel = da - db
    d0 = float(np.hypot(*rel[0]))
    if len(times) == 1:
        return (
            None
            if d0 >= rr - tol
            else Violation("robot", (ia, ib), float(times[0]), f"centres {d0:.6g} µm apart < {rr:g} µm")
        )
    p, q = rel[:-1], rel[1:]
    e = q - p
    ee = np.einsum("ij,ij->i", e, e)
    u = np.where(ee > 0, np.clip(-np.einsum("ij,ij->i", p, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0), 0.0)
    closest = p + e * u[:, None]
    dmin = np.hypot(closest[:, 0], closest[:, 1])
    dmin = np.minimum(dmin, np.hypot(q[:, 0], q[:, 1]))  # covers the final hold too
    first = 0
    if d0 < rr - tol:
        clear = np.flatnonzero(np.hypot(q[:, 0], q[:, 1]) >= rr - tol)
        first = int(clear[0]) + 1 if clear.size else len(u)
        shrinks = np.hypot(closest[:, 0], closest[:, 1]) < np.hypot(p[:, 0], p[:, 1]) - tol
        closer = np.flatnonzero(shrinks[:first])  # the distance shrinks within that piece
        if closer.size:
            k = int(closer[0])
            return Violation(
                "robot", (ia, ib), float(times[k]), f"start in contact ({d0:.6g} µm < {rr:g} µm) and move closer"
            )
        if not clear.size:
            return Violation(
                "robot", (ia, ib), float(times[0]), f"start in contact ({d0:.6g} µm < {rr:g} µm) and never apart"
            )
    bad = first + np.flatnonzero(dmin[first:] < rr - tol)
    if bad.size == 0:
        return None
    k = int(bad[0])
    t_hit = float(times[k] + u[k] * (times[k + 1] - times[k]))
    return Violation("robot", (ia, ib), t_hit, f"centres {dmin[k]:.6g} µm apart < {rr:g} µm")
