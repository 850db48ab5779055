"""The ``oetdm plan`` planning problem (DESIGN §5): build, check, plan, answer.

A :class:`Scenario` is the problem in the sample frame (µm, s). The scenario file's JSON
shape is validated in :mod:`daemon.scenario_file` (a pydantic model: the pipeline imports
no validation library); this module builds the problem from its values
(:func:`build_scenario`): it reads the occupancy (``.npy`` or ``.png``, row = y, non-zero
= blocked; cell ``(i, j)`` is the square ``[j, j+1) x [i, i+1)`` times the resolution),
rasterises ``disks`` into it (a cell is blocked when its square meets the disk), clips the
working area to the map and checks every robot's start and goal, all problems in one
:class:`ScenarioError`, per robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan, segment_square_distance
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlanResult, plan_paths
from oetdm.pipeline.planning.prioritized import PlannerOptions
from oetdm.pipeline.scene import cells_touching_disk


class ScenarioError(ValueError):
    """The scenario cannot be planned as given; the message says why."""


@dataclass(frozen=True)
class Scenario:
    """A validated planning problem in the sample frame (µm, s)."""

    blocked: np.ndarray
    resolution_um: float
    robots: tuple[RobotTask, ...]
    speed_um_s: float
    working_area: tuple[float, float, float, float]

    @property
    def obstacles(self) -> ObstacleMap:
        return ObstacleMap(self.blocked, self.resolution_um)

    def grid_problem(self) -> GridProblem:
        """The same problem in cells (the planner's units)."""
        s = 1.0 / self.resolution_um
        agents = tuple(
            AgentSpec(r.id, (r.start[0] * s, r.start[1] * s), (r.goal[0] * s, r.goal[1] * s), r.radius * s)
            for r in self.robots
        )
        wa = tuple(v * s for v in self.working_area)
        return GridProblem(self.blocked, agents, wa)  # type: ignore[arg-type]


def build_scenario(
    occupancy: Path,
    resolution_um: float,
    robots: tuple[RobotTask, ...],
    speed_um_s: float,
    disks: tuple[tuple[float, float, float], ...] = (),
    working_area: tuple[float, float, float, float] | None = None,
) -> Scenario:
    """The problem from validated values (µm, µm/s; ``disks`` as ``(x, y, r)``); raises
    :class:`ScenarioError` for an unreadable occupancy, a working area off the map, or
    robots whose start or goal cannot be used."""
    blocked = read_occupancy(occupancy)
    if disks:
        blocked = rasterise_disks(blocked, disks, resolution_um)
    h, w = blocked.shape
    extent = (0.0, 0.0, w * resolution_um, h * resolution_um)
    area = extent
    if working_area is not None:
        x0, y0, x1, y1 = working_area
        area = (max(x0, 0.0), max(y0, 0.0), min(x1, extent[2]), min(y1, extent[3]))
        if area[2] <= area[0] or area[3] <= area[1]:
            raise ScenarioError("working_area does not overlap the map")
    scenario = Scenario(blocked, resolution_um, robots, speed_um_s, area)
    problems = robot_problems(scenario)
    if problems:
        lines = [f"robot {rid}: {'; '.join(msgs)}" for rid, msgs in problems.items()]
        raise ScenarioError("scenario refused:\n  " + "\n  ".join(lines))
    return scenario


def robot_problems(s: Scenario) -> dict[str, list[str]]:
    """Per robot, the reasons its start or goal cannot be used (exact geometry)."""
    out: dict[str, list[str]] = {}
    x0, y0, x1, y1 = s.working_area
    for r in s.robots:
        for name, (x, y) in (("start", r.start), ("goal", r.goal)):
            if not (x0 + r.radius <= x <= x1 - r.radius and y0 + r.radius <= y <= y1 - r.radius):
                out.setdefault(r.id, []).append(
                    f"{name} disk {[x, y]} not inside the working area {list(s.working_area)}"
                )
            elif _disk_hits_blocked(s, x, y, r.radius):
                out.setdefault(r.id, []).append(f"{name} disk {[x, y]} overlaps a blocked cell")
    robots = list(s.robots)
    for a in range(len(robots)):
        for b in range(a + 1, len(robots)):
            ra, rb = robots[a], robots[b]
            lim = ra.radius + rb.radius
            if math.dist(ra.start, rb.start) < lim:
                out.setdefault(ra.id, []).append(f"start overlaps robot {rb.id} at start")
                out.setdefault(rb.id, []).append(f"start overlaps robot {ra.id} at start")
            if math.dist(ra.goal, rb.goal) < lim:
                out.setdefault(ra.id, []).append(f"goal overlaps the goal of robot {rb.id}")
                out.setdefault(rb.id, []).append(f"goal overlaps the goal of robot {ra.id}")
    return out


def _disk_hits_blocked(s: Scenario, x: float, y: float, r: float) -> bool:
    res = s.resolution_um
    h, w = s.blocked.shape
    i0, i1 = max(0, math.floor((y - r) / res)), min(h, math.floor((y + r) / res) + 1)
    j0, j1 = max(0, math.floor((x - r) / res)), min(w, math.floor((x + r) / res) + 1)
    ii, jj = np.nonzero(s.blocked[i0:i1, j0:j1])
    if ii.size == 0:
        return False
    sx, sy = (jj + j0) * res, (ii + i0) * res
    d = segment_square_distance(x, y, x, y, sx, sy, sx + res, sy + res)
    return bool((d < r).any())


def read_occupancy(path: Path) -> np.ndarray:
    """The blocked cells of an occupancy file (``.npy`` or ``.png``, non-zero = blocked)."""
    if not path.is_file():
        raise ScenarioError(f"occupancy file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ScenarioError(f"cannot read occupancy {path}: {exc}") from None
    elif suffix == ".png":
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ScenarioError(f"cannot read occupancy image {path}")
        if arr.ndim == 3:
            arr = arr.max(axis=2)
    else:
        raise ScenarioError(f"occupancy must be .npy or .png, got {path.name}")
    if arr.ndim != 2 or arr.size == 0 or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ScenarioError(f"occupancy must be a non-empty 2-D numeric array, got shape {arr.shape} {arr.dtype}")
    return np.ascontiguousarray(arr != 0)


def rasterise_disks(blocked: np.ndarray, disks: tuple[tuple[float, float, float], ...], res: float) -> np.ndarray:
    """Block every cell whose square meets one of the disks ``(x, y, r)`` (µm, r > 0)."""
    out = blocked.copy()
    for x, y, r in disks:
        cells = cells_touching_disk(out.shape, res, (0.0, 0.0), x, y, r)
        if cells is not None:
            rows, cols, mask = cells
            out[rows, cols] |= mask
    return out


def plan_scenario(
    s: Scenario, time_limit_s: float = 10.0, options: PlannerOptions | None = None
) -> tuple[dict, PlanResult]:
    """Plan a validated scenario; returns the DESIGN §5 answer and the raw result."""
    opts = options or PlannerOptions()
    opts.time_limit_s = time_limit_s
    result = plan_paths(s.grid_problem(), opts)
    res, tscale = s.resolution_um, s.resolution_um / s.speed_um_s
    paths = {}
    for rid, p in result.paths.items():
        pts = p.points.copy()
        pts[:, 0] *= tscale
        pts[:, 1:] *= res
        task = next(r for r in s.robots if r.id == rid)
        pts[0, 1:] = task.start  # exact endpoints (the planner rounds only through scaling)
        pts[-1, 1:] = task.goal
        paths[rid] = pts
    answer = {
        "paths": {rid: pts.tolist() for rid, pts in paths.items()},
        "failed": dict(result.failed),
        "seconds": result.seconds,
        "sum_of_costs": float(sum(p[-1, 0] for p in paths.values())),
        "makespan": float(max((p[-1, 0] for p in paths.values()), default=0.0)),
    }
    return answer, result


def check_answer(s: Scenario, answer: dict) -> list:
    """Run the independent checker on an answer (failed robots stay at their starts)."""
    paths = {rid: np.asarray(p, float) for rid, p in answer["paths"].items()}
    resting = [r for r in s.robots if r.id in answer["failed"]]
    tasks = [r for r in s.robots if r.id in paths]
    return check_plan(paths, tasks, s.obstacles, s.speed_um_s, s.working_area, robots_at_rest=resting)
