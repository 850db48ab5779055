"""The ``oetdm plan`` scenario (DESIGN §5): load, validate, plan, answer.

Scenario JSON (sample frame, µm, s)::

    {"map": {"resolution_um": 5.0, "occupancy": "grid.npy" | "grid.png", "disks": [[x, y, r], ...]},
     "robots": [{"id": "r0", "start": [x, y], "goal": [x, y], "radius": 100.0}, ...],
     "speed_um_s": 65.0, "working_area": [x0, y0, x1, y1]}

``occupancy`` is relative to the scenario file, row = y, non-zero = blocked; cell
``(i, j)`` is the square ``[j, j+1) x [i, i+1)`` times the resolution; ``disks`` are
rasterised into it (a cell is blocked when its square meets the disk). Every problem
found while loading is collected and raised in one :class:`ScenarioError`, per robot.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan, segment_square_distance
from oetdm.pipeline.jsonlimits import JSONDepthError, loads_limited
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


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises :class:`ScenarioError`."""
    path = Path(path)
    try:
        data = loads_limited(path.read_text())
    except JSONDepthError as exc:
        raise ScenarioError(f"scenario {path} is not a usable JSON document: {exc}") from None
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"scenario {path} is not valid JSON: {exc}") from None
    return parse_scenario(data, path.parent)


def parse_scenario(data: object, base_dir: Path) -> Scenario:
    """Validate a decoded scenario whose files are relative to ``base_dir``."""
    if not isinstance(data, dict):
        raise ScenarioError("scenario must be a JSON object")
    m = data.get("map")
    if not isinstance(m, dict):
        raise ScenarioError("'map' must be an object with 'resolution_um' and 'occupancy'")
    res = _positive(m.get("resolution_um"), "map.resolution_um")
    blocked = _read_occupancy(m.get("occupancy"), base_dir)
    if "disks" in m:
        blocked = _rasterise_disks(blocked, m["disks"], res)
    speed = _positive(data.get("speed_um_s"), "speed_um_s")
    h, w = blocked.shape
    extent = (0.0, 0.0, w * res, h * res)
    area = extent
    if data.get("working_area") is not None:
        area = _rect(data["working_area"])
        area = (max(area[0], 0.0), max(area[1], 0.0), min(area[2], extent[2]), min(area[3], extent[3]))
        if area[2] <= area[0] or area[3] <= area[1]:
            raise ScenarioError("working_area does not overlap the map")
    robots = _robots(data.get("robots"))
    scenario = Scenario(blocked, res, robots, speed, area)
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


def _positive(v: object, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ScenarioError(f"{name} must be a positive number, got {v!r}")
    return float(v)


def _point(v: object, name: str) -> tuple[float, float]:
    if (
        not isinstance(v, (list, tuple))
        or len(v) != 2
        or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)
    ):
        raise ScenarioError(f"{name} must be [x, y] in µm, got {v!r}")
    return (float(v[0]), float(v[1]))


def _rect(v: object) -> tuple[float, float, float, float]:
    if (
        not isinstance(v, (list, tuple))
        or len(v) != 4
        or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
    ):
        raise ScenarioError(f"working_area must be [x0, y0, x1, y1] in µm, got {v!r}")
    x0, y0, x1, y1 = (float(c) for c in v)
    if not (x1 > x0 and y1 > y0):
        raise ScenarioError(f"working_area must have x1 > x0 and y1 > y0, got {v!r}")
    return (x0, y0, x1, y1)


def _robots(v: object) -> tuple[RobotTask, ...]:
    if not isinstance(v, list) or not v:
        raise ScenarioError("'robots' must be a non-empty list")
    out, seen = [], set()
    for k, r in enumerate(v):
        if not isinstance(r, dict):
            raise ScenarioError(f"robots[{k}] must be an object")
        rid = r.get("id", k)
        if not isinstance(rid, (str, int)) or isinstance(rid, bool):
            raise ScenarioError(f"robots[{k}].id must be a string or integer")
        rid = str(rid)
        if rid in seen:
            raise ScenarioError(f"robot id {rid!r} appears twice")
        seen.add(rid)
        out.append(
            RobotTask(
                rid,
                _point(r.get("start"), f"robot {rid}: start"),
                _point(r.get("goal"), f"robot {rid}: goal"),
                _positive(r.get("radius"), f"robot {rid}: radius"),
            )
        )
    return tuple(out)


def _read_occupancy(name: object, base_dir: Path) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise ScenarioError("map.occupancy must be a file name (.npy or .png)")
    path = base_dir / name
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


def _rasterise_disks(blocked: np.ndarray, disks: object, res: float) -> np.ndarray:
    """Block every cell whose square meets one of the disks (µm)."""
    if not isinstance(disks, list):
        raise ScenarioError("map.disks must be a list of [x, y, r]")
    out = blocked.copy()
    for k, d in enumerate(disks):
        if (
            not isinstance(d, (list, tuple))
            or len(d) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in d)
            or d[2] <= 0
        ):
            raise ScenarioError(f"map.disks[{k}] must be [x, y, r] with r > 0, got {d!r}")
        cells = cells_touching_disk(out.shape, res, (0.0, 0.0), *(float(c) for c in d))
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
