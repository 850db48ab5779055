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

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from oetdm.pipeline.checker import ObstacleMap, RobotTask, Violation
from oetdm.pipeline.path_plan import Mover, PathRequest, check_paths, endpoint_problems, plan_request
from oetdm.pipeline.planning import PlannerOptions, PlanResult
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

    def request(self) -> PathRequest[str]:
        """The same problem for the planning seam (:mod:`pipeline.path_plan`; the map's
        corner at the origin)."""
        movers = tuple(Mover(r.id, r.start, r.goal, r.radius) for r in self.robots)
        return PathRequest(self.blocked, self.resolution_um, movers, self.speed_um_s, self.working_area)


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
    return endpoint_problems(s.request())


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
    """Plan a validated scenario through the planning seam; returns the DESIGN §5 answer
    (``oetdm plan``'s JSON) and the planner's raw result."""
    planned = plan_request(s.request(), time_limit_s, options)
    answer = {
        "paths": {rid: pts.tolist() for rid, pts in planned.paths.items()},
        "failed": dict(planned.failed),
        "seconds": planned.seconds,
        "sum_of_costs": planned.sum_of_costs,
        "makespan": planned.makespan,
    }
    return answer, planned.result


def check_answer(s: Scenario, answer: dict) -> list[Violation]:
    """Run the independent checker on an answer (failed robots stay at their starts)."""
    request = s.request()
    paths = {rid: np.asarray(p, float) for rid, p in answer["paths"].items()}
    resting = [m for m in request.movers if m.id in answer["failed"]]
    tasks = [m for m in request.movers if m.id in paths]
    return [b.violation for b in check_paths(request, paths, tasks, at_rest=resting)]
