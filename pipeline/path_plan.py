"""The planning seam in µm: robots as records in, checked paths out, in the caller's frame.

Every caller of the multi-robot planner (a run's stages, :mod:`pipeline.mission`; the
harvest study, :mod:`sim.harvest_group`; ``oetdm plan``, :mod:`pipeline.scenario`) hands
it a :class:`PathRequest`: the blocked cells with the sample point their corner sits at
(``origin_um``), the robots to move (:class:`Mover`, start and goal in µm, ids of the
caller's own type), the speed and the working area in the same frame. The request is
shifted to the grid's corner and scaled to cells once, here, for the planner
(:mod:`pipeline.planning`, grid units); its paths come back in the request's frame
(:class:`PlannedPaths`, ``(t s, x µm, y µm)``), keyed by the caller's ids. The
independent checker reads the same request (:func:`check_paths`): it works in the
request's frame directly, the grid's origin given. No JSON, no string ids to parse back.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np
from oetdm.pipeline.checker import ObstacleMap, RobotTask, Violation, check_plan, segment_square_distance
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, PlanResult, plan_paths

K = TypeVar("K", bound=Hashable)


@dataclass(frozen=True)
class Mover(Generic[K]):
    """A robot to move: ``start`` and ``goal`` centres and disk ``radius_um`` (µm)."""

    id: K
    start: tuple[float, float]
    goal: tuple[float, float]
    radius_um: float


@dataclass(frozen=True)
class PathRequest(Generic[K]):
    """One planning problem in one frame (µm, µm/s). ``blocked[i, j]``: the cell whose
    square is ``[j, j+1) x [i, i+1)`` times ``resolution_um``, shifted by ``origin_um``
    (the sample point of the grid's top-left corner). ``working_area_um``:
    ``(x0, y0, x1, y1)``, every robot disk stays inside."""

    blocked: np.ndarray
    resolution_um: float
    movers: tuple[Mover[K], ...]
    speed_um_s: float
    working_area_um: tuple[float, float, float, float]
    origin_um: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.resolution_um > 0 or not self.speed_um_s > 0:
            raise ValueError(
                f"resolution_um and speed_um_s must be > 0, got {self.resolution_um} and {self.speed_um_s}"
            )
        names = [_name(m.id) for m in self.movers]
        if len(set(names)) != len(names):
            raise ValueError(f"robot ids must be distinct, got {[m.id for m in self.movers]}")

    @property
    def obstacles(self) -> ObstacleMap:
        """The blocked cells where they lie in the request's frame."""
        return ObstacleMap(self.blocked, self.resolution_um, self.origin_um)

    def grid_problem(self) -> GridProblem:
        """The same problem in the planner's units: cells from the grid's corner."""
        ox, oy = self.origin_um
        s = 1.0 / self.resolution_um
        agents = tuple(
            AgentSpec(
                _name(m.id),
                ((m.start[0] - ox) * s, (m.start[1] - oy) * s),
                ((m.goal[0] - ox) * s, (m.goal[1] - oy) * s),
                m.radius_um * s,
            )
            for m in self.movers
        )
        x0, y0, x1, y1 = self.working_area_um
        area = ((x0 - ox) * s, (y0 - oy) * s, (x1 - ox) * s, (y1 - oy) * s)
        return GridProblem(self.blocked, agents, area)


@dataclass(frozen=True)
class PlannedPaths(Generic[K]):
    """The planner's answer in the request's frame: per robot planned, rows ``(t, x, y)``
    (s, µm), piecewise linear from t = 0, resting at the last row; per robot not planned,
    the reason. ``result``: the planner's own record (grid units; seconds, expansions)."""

    paths: dict[K, np.ndarray]
    failed: dict[K, str]
    result: PlanResult = field(repr=False)

    @property
    def seconds(self) -> float:
        """Planning wall time (s, compilation excluded)."""
        return self.result.seconds

    @property
    def sum_of_costs(self) -> float:
        """Sum of the arrival times (s)."""
        return float(sum(p[-1, 0] for p in self.paths.values()))

    @property
    def makespan(self) -> float:
        """The last arrival (s)."""
        return float(max((p[-1, 0] for p in self.paths.values()), default=0.0))

    def length_um(self, robot: K) -> float:
        """How far ``robot``'s path goes (µm)."""
        p = self.paths[robot]
        return float(np.hypot(np.diff(p[:, 1]), np.diff(p[:, 2])).sum())


@dataclass(frozen=True)
class PathBreach(Generic[K]):
    """A rule the independent checker found broken, naming the caller's robots."""

    robots: tuple[K, ...]
    violation: Violation

    def __str__(self) -> str:
        return str(self.violation)


def plan_request(
    request: PathRequest[K], time_limit_s: float = 10.0, options: PlannerOptions | None = None
) -> PlannedPaths[K]:
    """Plan every mover of ``request`` (AA-SIPP(m), :func:`oetdm.pipeline.planning.plan_paths`)
    within ``time_limit_s`` (s, wall); the paths in the request's frame, each starting and
    ending exactly at its mover's start and goal."""
    opts = options or PlannerOptions()
    opts.time_limit_s = time_limit_s
    result = plan_paths(request.grid_problem(), opts)
    by_name = {_name(m.id): m for m in request.movers}
    res, ox, oy = request.resolution_um, *request.origin_um
    tscale = res / request.speed_um_s
    paths: dict[K, np.ndarray] = {}
    for name, planned in result.paths.items():
        mover = by_name[name]
        pts = planned.points.astype(float, copy=True)
        pts[:, 0] *= tscale
        pts[:, 1] = pts[:, 1] * res + ox
        pts[:, 2] = pts[:, 2] * res + oy
        pts[0, 1:] = mover.start  # exact endpoints (the planner rounds only through scaling)
        pts[-1, 1:] = mover.goal
        paths[mover.id] = pts
    failed = {by_name[name].id: why for name, why in result.failed.items()}
    return PlannedPaths(paths, failed, result)


def check_paths(
    request: PathRequest[K],
    paths: dict[K, np.ndarray],
    movers: Sequence[Mover[K]] | None = None,
    at_rest: Sequence[Mover[K]] = (),
) -> list[PathBreach[K]]:
    """The independent checker (:func:`oetdm.pipeline.checker.check_plan`) on ``paths``
    (rows ``(t, x, y)``, s and µm, the request's frame) against the request's map, speed
    and working area; ``movers``: what each path was asked to do (default the request's);
    ``at_rest``: robots standing at their start throughout, obstacles to the others.
    Empty when the plan may run."""
    movers = request.movers if movers is None else tuple(movers)
    known = {_name(m.id): m.id for m in [*movers, *at_rest]}
    violations = check_plan(
        {_name(k): np.asarray(p, float) for k, p in paths.items()},
        [_task(m) for m in movers],
        request.obstacles,
        request.speed_um_s,
        request.working_area_um,
        robots_at_rest=[_task(m) for m in at_rest],
    )
    return [PathBreach(tuple(known[r] for r in v.robots if r in known), v) for v in violations]


def endpoint_problems(request: PathRequest[K]) -> dict[K, list[str]]:
    """Per robot, why its start or goal cannot be used (exact geometry): a disk not
    inside the working area, on a blocked cell, or overlapping another robot's."""
    out: dict[K, list[str]] = {}
    x0, y0, x1, y1 = request.working_area_um
    for m in request.movers:
        r = m.radius_um
        for name, (x, y) in (("start", m.start), ("goal", m.goal)):
            if not (x0 + r <= x <= x1 - r and y0 + r <= y <= y1 - r):
                out.setdefault(m.id, []).append(
                    f"{name} disk {[x, y]} not inside the working area {list(request.working_area_um)}"
                )
            elif _disk_hits_blocked(request, x, y, r):
                out.setdefault(m.id, []).append(f"{name} disk {[x, y]} overlaps a blocked cell")
    movers = list(request.movers)
    for a in range(len(movers)):
        for b in range(a + 1, len(movers)):
            ma, mb = movers[a], movers[b]
            lim = ma.radius_um + mb.radius_um
            if math.dist(ma.start, mb.start) < lim:
                out.setdefault(ma.id, []).append(f"start overlaps robot {mb.id} at start")
                out.setdefault(mb.id, []).append(f"start overlaps robot {ma.id} at start")
            if math.dist(ma.goal, mb.goal) < lim:
                out.setdefault(ma.id, []).append(f"goal overlaps the goal of robot {mb.id}")
                out.setdefault(mb.id, []).append(f"goal overlaps the goal of robot {ma.id}")
    return out


def _disk_hits_blocked(request: PathRequest, x: float, y: float, r: float) -> bool:
    """Whether the disk of radius ``r`` at ``(x, y)`` (µm) meets a blocked cell's square."""
    res = request.resolution_um
    ox, oy = request.origin_um
    h, w = request.blocked.shape
    lx, ly = x - ox, y - oy
    i0, i1 = max(0, math.floor((ly - r) / res)), min(h, math.floor((ly + r) / res) + 1)
    j0, j1 = max(0, math.floor((lx - r) / res)), min(w, math.floor((lx + r) / res) + 1)
    ii, jj = np.nonzero(request.blocked[i0:i1, j0:j1])
    if ii.size == 0:
        return False
    sx, sy = (jj + j0) * res, (ii + i0) * res
    d = segment_square_distance(lx, ly, lx, ly, sx, sy, sx + res, sy + res)
    return bool((d < r).any())


def _name(robot: Hashable) -> str:
    """The planner's and the checker's name for a robot."""
    return str(robot)


def _task(m: Mover) -> RobotTask:
    return RobotTask(_name(m.id), m.start, m.goal, m.radius_um)
