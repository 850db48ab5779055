"""AA-SIPP(m): prioritised planning of many disk robots with re-planning on failure.

Robots are planned one after another; each avoids, in continuous time, the paths of the
robots planned before it (held at their goals forever) and the robots known to be stuck
at their starts. When a robot fails, the rule of AA-SIPP(m) applies: it is moved to the
front of the priority order and everything is planned again. A robot that fails while
first in the order (or whose order was already tried) cannot be planned; it stays at its
start, becomes a static obstacle for the others, and is reported in ``failed``. The
work is limited by a :class:`.budget.Budget` (expansions; re-planning rounds by
``max_attempts``), the wall clock only as an outer guard; when either runs out the
unplanned robots are reported with the reason; robots already planned whose paths would
cross a robot left at its start are withdrawn as well, so the returned paths are always
mutually consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.cspace import (
    Boundary,
    cell_clearance,
    clearance_lattice,
    exact_free_cells,
    segment_is_clear,
)
from oetdm.pipeline.planning.heuristic import goal_distance_field
from oetdm.pipeline.planning.intervals import INF, point_blocked_interval
from oetdm.pipeline.planning.records import AgentSpec, GridProblem
from oetdm.pipeline.planning.reservations import (
    PAIR_MARGIN,
    ReservationTable,
    build_table,
    path_segments,
    static_segment,
)
from oetdm.pipeline.planning.sipp import BAD_START, BUDGET, FOUND, NO_PATH, TIMEOUT, sipp_search

_REASONS = {
    NO_PATH: "no collision-free path exists given the higher-priority robots",
    TIMEOUT: "wall-clock guard fired (time limit reached)",
    BAD_START: "start is not safe at its start time",
    BUDGET: "search budget exhausted (expansions)",
}


#: The 8-connected cost-to-go times this is a lower bound of the any-angle one (cos 22.5°).
H_LOWER = math.cos(math.pi / 8)


@dataclass
class PlannerOptions:
    """Tuning of the planner (cells / unit-speed time).

    ``method``: ``"best"`` (Priority-Based Search and prioritised planning, the better
    answer), ``"pbs"`` (PBS, prioritised planning only when PBS does not plan everyone) or
    ``"prioritized"`` (AA-SIPP(m) alone). Work budgets: ``max_expansions`` for the whole
    call, ``search_expansions`` for one single-robot search, ``max_attempts`` re-planning
    rounds, ``pbs_nodes`` high-level PBS nodes, ``pbs_search_expansions`` one search inside
    PBS. ``"best"`` gives prioritised planning the whole ``max_expansions`` (its answer
    is the floor) and PBS up to ``pbs_share`` of it on top. ``time_limit_s`` is the outer wall-clock
    guard. ``seed`` breaks ties in PBS (answers depend only on instance and options).
    ``pbs_bounded``: in ``"best"``, PBS only looks for something cheaper than prioritised
    planning's answer, on the improvement budget (the default: less CPU); ``False`` runs
    PBS exactly as ``"pbs"`` alone does, so ``best`` returns the better of the two
    answers (never costlier than either alone, unless the guard fires) at the CPU of both.
    ``aside_expansions``: when no method planned every robot, the step-aside layer
    (:mod:`.aside`: robots park off the others' way and come back) gets this many more
    expansions, ``aside_search_expansions`` per search; 0 turns it off.
    ``lattice_step``: every search runs first on the vertices ``lattice_step`` cells apart
    (a quarter of the states for 2) and, when that finds no path, again on every free cell
    centre (the exact lattice: a gap of exactly 2r still passes); 1 searches the fine
    lattice only.
    """

    time_limit_s: float = 10.0
    max_ancestors: int = 4  # 1 = the paper's parent-only any-angle shortcut
    heuristic_weight: float = 1.0  # times the 8-connected cost-to-go
    bucket_size: float = 64.0
    max_attempts: int | None = None  # re-planning rounds; default: number of robots squared
    corridor_halfwidth: int = 2  # cells around the static path searched first; < 0: off
    method: str = "best"
    max_expansions: int = 1_200_000
    search_expansions: int = 400_000
    pbs_nodes: int = 48
    pbs_share: float = 0.5  # PBS's budget as a fraction of max_expansions ("best": on top of it)
    pbs_search_expansions: int = 100_000
    pbs_improve_expansions: int = 100_000  # branch and bound after PBS's first solution
    pbs_improve_search: int = 15_000
    pbs_bounded: bool = True
    aside_expansions: int = 600_000  # the step-aside layer (0: off), on top of the rest
    aside_search_expansions: int = 25_000
    lattice_step: int = 2  # cells between the vertices of the first search; 1: fine only
    seed: int = 0


class MapCache:
    """Clearance, free masks and cost-to-go fields reused across re-planning rounds."""

    def __init__(self, problem: GridProblem, options: PlannerOptions):
        self.problem = problem
        self.options = options
        self.lattice = clearance_lattice(problem.blocked)
        self.clearance = cell_clearance(self.lattice)
        self.boundary = Boundary(problem.blocked)
        self._free: dict[float, np.ndarray] = {}
        self._hfield: dict[str, np.ndarray] = {}
        self._corridor: dict[str, np.ndarray | None] = {}
        self._static_path: dict[str, np.ndarray | None] = {}

    def free(self, radius: float) -> np.ndarray:
        if radius not in self._free:
            self._free[radius] = exact_free_cells(self.clearance, self.boundary, radius, self.problem.area)
        return self._free[radius]

    def hfield(self, agent: AgentSpec) -> np.ndarray:
        if agent.id not in self._hfield:
            self._hfield[agent.id] = self._goal_field(agent) * self.options.heuristic_weight
        return self._hfield[agent.id]

    def for_leg(self, agent: AgentSpec) -> MapCache:
        """A view sharing the map fields but with fresh per-robot fields for ``agent``."""
        leg = object.__new__(MapCache)
        leg.__dict__.update(self.__dict__)
        leg._hfield, leg._corridor, leg._static_path = {}, {}, {}
        return leg

    def clear(self, ax: float, ay: float, bx: float, by: float, radius: float) -> bool:
        """Exact line of sight of a disk of ``radius`` from a to b (cells; for short moves)."""
        return bool(
            segment_is_clear(
                self.lattice,
                self.boundary.row_start,
                self.boundary.cols,
                float(ax),
                float(ay),
                float(bx),
                float(by),
                float(radius),
                True,
            )
        )

    def static_path(self, agent: AgentSpec, budget: Budget) -> np.ndarray | None:
        """The agent's any-angle path ignoring the other robots (None if there is none)."""
        if agent.id not in self._static_path:
            empty = build_table([], self.problem.blocked.shape, self.options.bucket_size)
            status, pts, _ = _search(self, agent, self.free(agent.radius), empty, budget)
            if status in (TIMEOUT, BUDGET):
                return None  # not cached: a later call may finish it
            self._static_path[agent.id] = pts if status == FOUND else None
        return self._static_path[agent.id]

    def corridor(self, agent: AgentSpec, budget: Budget) -> np.ndarray | None:
        """Free cells within ``corridor_halfwidth`` of the agent's static path."""
        if agent.id not in self._corridor:
            pts = self.static_path(agent, budget)
            self._corridor[agent.id] = (
                None
                if pts is None
                else self.free(agent.radius)
                & _path_band(pts, self.problem.blocked.shape, self.options.corridor_halfwidth)
            )
        return self._corridor[agent.id]

    def _goal_field(self, agent: AgentSpec) -> np.ndarray:
        free = self.free(agent.radius)
        h, w = free.shape
        gx, gy = agent.goal
        gi, gj = int(math.floor(gy)), int(math.floor(gx))
        cells, dists = [], []
        for i in range(gi - 1, gi + 2):
            for j in range(gj - 1, gj + 2):
                if 0 <= i < h and 0 <= j < w and free[i, j]:
                    cx, cy = j + 0.5, i + 0.5
                    if self.clear(gx, gy, cx, cy, agent.radius):
                        cells.append(i * w + j)
                        dists.append(math.hypot(cx - gx, cy - gy))
        return goal_distance_field(free, np.asarray(cells, np.int64), np.asarray(dists, np.float64))


def _endpoint_problem(cache: MapCache, agent: AgentSpec) -> str | None:
    """Why the start or goal cannot be used by the planner, or None."""
    x0, y0, x1, y1 = cache.problem.area
    r = agent.radius
    for name, (x, y) in (("start", agent.start), ("goal", agent.goal)):
        if not (x0 + r <= x <= x1 - r and y0 + r <= y <= y1 - r):
            return f"{name} disk leaves the working area"
        if not cache.clear(x, y, x, y, r):
            return f"{name} disk overlaps a blocked cell"
    h = cache.hfield(agent)
    return None if _start_connected(cache, agent, h) else "goal not reachable from start in the static map"


def _start_connected(cache: MapCache, agent: AgentSpec, h: np.ndarray) -> bool:
    sx, sy = agent.start
    free = cache.free(agent.radius)
    hh, ww = free.shape
    si, sj = int(math.floor(sy)), int(math.floor(sx))
    if math.hypot(agent.goal[0] - sx, agent.goal[1] - sy) <= 1.5 and cache.clear(
        sx, sy, agent.goal[0], agent.goal[1], agent.radius
    ):
        return True
    for i in range(si - 1, si + 2):
        for j in range(sj - 1, sj + 2):
            if 0 <= i < hh and 0 <= j < ww and free[i, j] and np.isfinite(h[i * ww + j]):
                if cache.clear(sx, sy, j + 0.5, i + 0.5, agent.radius):
                    return True
    return False


def _reservations(
    agent: AgentSpec, planned: list[tuple[AgentSpec, np.ndarray]], static: list[AgentSpec], shape, bucket: float
) -> ReservationTable:
    rows: list[tuple[float, ...]] = []
    for other, pts in planned:
        rows += path_segments(pts, agent.radius + other.radius + PAIR_MARGIN)
    for other in static:
        rows.append(static_segment(other.start[0], other.start[1], agent.radius + other.radius + PAIR_MARGIN))
    return build_table(rows, shape, bucket)


def _path_band(pts: np.ndarray, shape: tuple[int, int], halfwidth: int) -> np.ndarray:
    """Cells met by the polyline ``pts[:, 1:]`` dilated by ``halfwidth`` cells (uint8 mask)."""
    h, w = shape
    band = np.zeros(shape, np.uint8)
    for (_, ax, ay), (_, bx, by) in zip(pts[:-1], pts[1:]):
        n = max(2, int(math.hypot(bx - ax, by - ay) * 4) + 2)
        xs = np.clip(np.floor(np.linspace(ax, bx, n)).astype(int), 0, w - 1)
        ys = np.clip(np.floor(np.linspace(ay, by, n)).astype(int), 0, h - 1)
        band[ys, xs] = 1
    k = 2 * halfwidth + 1
    return cv2.dilate(band, np.ones((k, k), np.uint8))


def _plan_one(
    cache: MapCache, agent: AgentSpec, planned, static, budget: Budget, cache_key: bool = True, max_arrival: float = INF
) -> tuple[int, np.ndarray, int]:
    """Corridor around the static path first, then the whole free space.

    ``cache_key=False`` for ad-hoc legs whose start or goal differ from the robot's own
    (their cost-to-go field is computed afresh). ``max_arrival``: only paths arriving by
    then are wanted (time units; :func:`.sipp.sipp_search`).
    """
    if not cache_key:
        cache = cache.for_leg(agent)
    table = _reservations(agent, planned, static, cache.problem.blocked.shape, cache.options.bucket_size)
    total = 0
    if cache.options.corridor_halfwidth >= 0 and table.count > 0:
        band = cache.corridor(agent, budget)
        if band is not None:  # the whole map follows: no fine fallback in the band
            status, pts, exp = _search(cache, agent, band, table, budget, max_arrival, fallback=False)
            total += exp
            if status in (FOUND, TIMEOUT, BAD_START) or budget.exhausted:
                return status, pts, total
    status, pts, exp = _search(cache, agent, cache.free(agent.radius), table, budget, max_arrival)
    return status, pts, total + exp


def _search(
    cache: MapCache,
    agent: AgentSpec,
    free: np.ndarray,
    table: ReservationTable,
    budget: Budget,
    max_arrival: float = INF,
    fallback: bool = True,
) -> tuple[int, np.ndarray, int]:
    """One SIPP search within the budget (charged with its expansions): on the coarse
    lattice first (``PlannerOptions.lattice_step``), then, when that proves there is no
    path and ``fallback`` is set, on the fine one. A robot with nobody to avoid (an empty
    table: its static path) is searched on the fine lattice only."""
    step = max(1, int(cache.options.lattice_step))
    if table.count == 0:  # a robot alone (its static path): small, and kept exact
        step = 1
    limit = budget.search_limit()
    status, pts, used = _kernel(cache, agent, free, table, budget, max_arrival, step, limit)
    if step == 1 or status != NO_PATH or not fallback:
        return status, pts, used
    status, pts, fine = _kernel(cache, agent, free, table, budget, max_arrival, 1, limit - used)
    return status, pts, used + fine


def _kernel(
    cache: MapCache,
    agent: AgentSpec,
    free: np.ndarray,
    table: ReservationTable,
    budget: Budget,
    max_arrival: float,
    step: int,
    limit: int,
) -> tuple[int, np.ndarray, int]:
    """One call of :func:`.sipp.sipp_search` on the lattice of ``step`` cells, at most
    ``limit`` expansions."""
    opts = cache.options
    if limit <= 0:
        return BUDGET, np.zeros((0, 3)), 0
    if budget.guard():
        return TIMEOUT, np.zeros((0, 3)), 0
    s_lo, s_hi = agent.start_interval if agent.start_interval is not None else (0.0, math.inf)
    status, pts, expansions = sipp_search(
        cache.lattice,
        cache.boundary.row_start,
        cache.boundary.cols,
        free,
        float(agent.radius),
        float(agent.start[0]),
        float(agent.start[1]),
        float(agent.goal[0]),
        float(agent.goal[1]),
        float(s_lo),
        float(min(s_hi, 1e18)),
        cache.hfield(agent),
        table.segments,
        table.bucket_start,
        table.bucket_items,
        float(table.bucket_size),
        int(table.n_bx),
        int(table.n_by),
        int(opts.max_ancestors),
        int(limit),
        float(budget.deadline),
        float(min(max_arrival, INF)),
        H_LOWER / float(opts.heuristic_weight),
        int(step),
    )
    budget.charge(int(expansions))
    if status == TIMEOUT:
        budget.guard_fired = True
    return int(status), pts, int(expansions)


def _crosses_static(agent: AgentSpec, pts: np.ndarray, other: AgentSpec) -> bool:
    """Does the path of ``agent`` ever overlap ``other`` resting at its start?"""
    rr = agent.radius + other.radius + PAIR_MARGIN
    for t0, t1, ax, ay, wx, wy, _ in path_segments(pts, rr):
        found, _, _ = point_blocked_interval(float(other.start[0]), float(other.start[1]), t0, t1, ax, ay, wx, wy, rr)
        if found:
            return True
    return False


def endpoint_failures(cache: MapCache) -> dict[str, str]:
    """Robots whose start or goal the planner cannot use, with the reason."""
    failed: dict[str, str] = {}
    for a in cache.problem.agents:
        why = _endpoint_problem(cache, a)
        if why:
            failed[a.id] = why
    return failed


def plan_prioritized(
    cache: MapCache, budget: Budget, failed: dict[str, str], order: list[str] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, str], list[str], int]:
    """AA-SIPP(m) over the robots not in ``failed`` (endpoint failures).

    ``order``: initial priorities (ids, highest first); default :func:`conflict_order`.
    Returns ``(paths, failed, order, attempts)``; ``failed`` is a new dict.
    """
    opts = cache.options
    failed = dict(failed)
    agents = {a.id: a for a in cache.problem.agents}
    if order is None:
        order = conflict_order(cache, [agents[i] for i in agents if i not in failed], budget)
    order = [i for i in order if i not in failed]
    tried: set[tuple[str, ...]] = set()
    max_attempts = opts.max_attempts or max(1, len(order) ** 2)
    attempts = 0
    paths: dict[str, np.ndarray] = {}
    best_kept: dict[str, np.ndarray] = {}
    while order:
        attempts += 1
        tried.add(tuple(order))
        static = [agents[i] for i in failed]
        paths = {}
        first_fail: tuple[str, int] | None = None
        for aid in order:
            planned = [(agents[k], paths[k]) for k in paths]
            status, pts, _ = _plan_one(cache, agents[aid], planned, static, budget)
            if status == FOUND:
                paths[aid] = pts
                continue
            first_fail = (aid, status)
            break
        if first_fail is None:
            break
        # the robots planned so far, less those crossing one left at its start: kept
        # in case the work runs out in a later round that gets fewer robots through
        rest = dict(failed, **{k: "" for k in order if k not in paths})
        kept = _withdraw_crossing(dict(paths), agents, rest)
        if len(kept) > len(best_kept):
            best_kept = kept
        aid, status = first_fail
        if status == TIMEOUT or budget.stop():
            why = _REASONS[TIMEOUT] if budget.guard_fired else "work budget exhausted (expansions)"
            failed[aid] = why
            for k in order:
                if k not in paths and k not in failed:
                    failed[k] = f"not planned: {why}"
            break
        new_order = [aid] + [k for k in order if k != aid]
        if order[0] == aid or tuple(new_order) in tried or attempts >= max_attempts:
            parked = _plan_with_parking(cache, agents, aid, [k for k in order if k != aid], failed, budget)
            if parked is not None:
                paths = parked
                break
            failed[aid] = (
                _REASONS[status] if order[0] != aid else ("no collision-free path even with the highest priority")
            )
            order = [k for k in order if k != aid]
        else:
            order = new_order
    paths = _withdraw_crossing(paths, agents, failed)
    if len(best_kept) > len(paths):
        why = next((v for v in failed.values() if v.startswith("not planned")), "not planned")
        paths = best_kept
        failed = {k: failed.get(k, why) for k in agents if k not in paths}
    return paths, failed, order, attempts


def _plan_with_parking(
    cache: MapCache,
    agents: dict[str, AgentSpec],
    aid: str,
    others: list[str],
    failed: dict[str, str],
    budget: Budget,
    n_spots: int = 6,
) -> dict[str, np.ndarray] | None:
    """Rule for robots that fail in every order: first move ``aid`` to a nearby parking
    spot off the others' static paths (highest priority), plan the others around it, then
    plan ``aid`` from the spot to its goal (lowest priority). Returns all paths or None."""
    me = agents[aid]
    static = [agents[i] for i in failed]
    for spot in _parking_spots(cache, me, [agents[i] for i in others], budget, n_spots):
        if budget.stop():
            return None
        leg1 = AgentSpec(aid, me.start, spot, me.radius, me.start_interval)
        status, p1, _ = _plan_one(cache, leg1, [], static, budget, cache_key=False)
        if status != FOUND:
            continue
        paths: dict[str, np.ndarray] = {}
        ok = True
        for k in others:
            planned = [(leg1, p1)] + [(agents[i], paths[i]) for i in paths]
            status, pts, _ = _plan_one(cache, agents[k], planned, static, budget)
            if status != FOUND:
                ok = False
                break
            paths[k] = pts
        if not ok:
            continue
        leg2 = AgentSpec(aid, spot, me.goal, me.radius, (float(p1[-1, 0]), math.inf))
        status, p2, _ = _plan_one(cache, leg2, [(agents[i], paths[i]) for i in paths], static, budget, cache_key=False)
        if status == FOUND:
            paths[aid] = np.vstack([p1, p2[1:]])
            return paths
    return None


def _parking_spots(
    cache: MapCache, me: AgentSpec, others: list[AgentSpec], budget: Budget, n_spots: int
) -> list[tuple[float, float]]:
    """Free cell centres near ``me``'s start, clear of the others' starts and goals,
    preferring those farthest from the others' static paths."""
    free = cache.free(me.radius)
    h, w = free.shape
    r = me.radius
    step = max(1, int(r / 2))
    sx, sy = me.start
    i0, i1 = max(0, int(sy - 8 * r)), min(h, int(sy + 8 * r) + 1)
    j0, j1 = max(0, int(sx - 8 * r)), min(w, int(sx + 8 * r) + 1)
    ii, jj = np.nonzero(free[i0:i1:step, j0:j1:step])
    if ii.size == 0:
        return []
    xs, ys = jj * step + j0 + 0.5, ii * step + i0 + 0.5
    keep = np.ones(xs.shape, bool)
    off_path = np.full(xs.shape, np.inf)
    for o in others:
        rr = r + o.radius + 1.0
        for px, py in (o.start, o.goal):
            keep &= np.hypot(xs - px, ys - py) >= rr
        pts = cache.static_path(o, budget)
        if pts is not None:
            off_path = np.minimum(off_path, _distance_to_polyline(xs, ys, pts))
    xs, ys, off_path = xs[keep], ys[keep], off_path[keep]
    score = np.minimum(off_path, 2.5 * r) * 4.0 - np.hypot(xs - sx, ys - sy)
    spots: list[tuple[float, float]] = []
    for k in np.argsort(-score):
        p = (float(xs[k]), float(ys[k]))
        if all(math.dist(p, q) >= r for q in spots):
            spots.append(p)
        if len(spots) == n_spots:
            break
    return spots


def _distance_to_polyline(xs: np.ndarray, ys: np.ndarray, pts: np.ndarray) -> np.ndarray:
    best = np.full(xs.shape, np.inf)
    segs = list(zip(pts[:-1, 1:3], pts[1:, 1:3])) or [(pts[0, 1:3], pts[0, 1:3])]
    for a, b in segs:
        d = b - a
        den = max(float(d @ d), 1e-12)
        u = np.clip(((xs - a[0]) * d[0] + (ys - a[1]) * d[1]) / den, 0.0, 1.0)
        best = np.minimum(best, np.hypot(xs - a[0] - u * d[0], ys - a[1] - u * d[1]))
    return best


def conflict_order(cache: MapCache, agents: list[AgentSpec], budget: Budget) -> list[str]:
    """Initial priorities from the robots' static paths (highest first).

    A robot whose start lies on another's static path should move first (it clears the
    way); a robot whose goal lies on another's path should move after it (it would block
    it forever). The precedence graph is ordered topologically, cycles broken by the
    fewest unmet precedences, ties by the longest journey first.
    """
    paths = {a.id: cache.static_path(a, budget) for a in agents}
    before: dict[str, set[str]] = {a.id: set() for a in agents}  # ids that must precede
    for a in agents:
        for b in agents:
            pb = paths[b.id]
            if a.id == b.id or pb is None:
                continue
            rr = a.radius + b.radius
            if _near_polyline(a.goal, pb, rr):
                before[a.id].add(b.id)
            if _near_polyline(a.start, pb, rr):
                before[b.id].add(a.id)
    remaining = sorted(
        (a.id for a in agents),
        key=lambda i: -math.dist(next(x for x in agents if x.id == i).start, next(x for x in agents if x.id == i).goal),
    )
    order: list[str] = []
    while remaining:
        pick = min(remaining, key=lambda i: len(before[i] - set(order)))
        order.append(pick)
        remaining.remove(pick)
    return order


def _near_polyline(p: tuple[float, float], pts: np.ndarray, rr: float) -> bool:
    a, b = pts[:-1, 1:3], pts[1:, 1:3]
    d = b - a
    den = np.maximum((d * d).sum(axis=1), 1e-12)
    u = np.clip(((np.asarray(p) - a) * d).sum(axis=1) / den, 0.0, 1.0)
    c = a + d * u[:, None]
    return bool(len(pts) > 1 and (np.hypot(c[:, 0] - p[0], c[:, 1] - p[1]) < rr).any())


def _withdraw_crossing(
    paths: dict[str, np.ndarray], agents: dict[str, AgentSpec], failed: dict[str, str]
) -> dict[str, np.ndarray]:
    """Drop paths that cross a robot left at its start, until none does."""
    changed = True
    while changed:
        changed = False
        for k in list(paths):
            for f in list(failed):
                if _crosses_static(agents[k], paths[k], agents[f]):
                    failed[k] = f"withdrawn: its path crosses robot {f} left at its start"
                    del paths[k]
                    changed = True
                    break
            if changed:
                break
    return paths
