"""The robot group in one field of view (seed paper III.B): rounds, transits, journeys.

The group lives in one square field of view (3.3 mm), as on the rig where the stage
follows it. A *round* is one planning call: the view is placed over every robot's start
and the round's goals; every robot in view moves — to its target, to a Poisson-disk goal
in the view when it has none (idle), to its place in the shifted formation (transit) or
to its start slot (return) — and is planned with AA-SIPP(m) in the view and checked. When
the group and the round's goals do not fit one view, the group first travels towards them
in transit hops (each robot to the free spot nearest its place in the formation shifted
by the hop); a hop takes the robots nearest the goals that fit one view. A robot that
cannot fit — left behind by a failed leg — is out of view for the round (``out_of_view``):
it cannot be driven and is an obstacle for the others; at the end of a trip the view
fetches the robots left behind, nearest group first.
Robots start every round where the last one left them, so a start can be invalid.
Every robot's leg of every round is a journey. Device frame, µm.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
from oetdm.pipeline.allocation import allocate, assign_in_cluster, fits, poisson_disk_goals
from oetdm.pipeline.path_plan import Mover, PathRequest, check_paths, endpoint_problems, plan_request
from oetdm.pipeline.planning.prioritized import PlannerOptions
from oetdm.sim.harvest_env import Environment, Journey, StudySettings, Task, cached_environment, start_slots
from scipy import ndimage as ndi

Point = tuple[float, float]


def um(p: Point) -> str:
    """A device point as plain numbers: ``(x, y) µm``."""
    return f"({float(p[0]):.0f}, {float(p[1]):.0f}) µm"


def _box_centre(points: list[Point]) -> Point:
    a = np.asarray(points, float).reshape(-1, 2)
    c = (a.min(axis=0) + a.max(axis=0)) / 2
    return float(c[0]), float(c[1])


class GroupRun:
    """``task.n_robots`` robots harvesting one environment, round by round."""

    def __init__(self, s: StudySettings, env: Environment, task: Task):
        self.s, self.env, self.task = s, env, task
        self.m = task.n_robots
        self.slots = start_slots(s, self.m)
        self.pos: dict[int, Point] = dict(enumerate(self.slots))
        self.load = {r: 0 for r in range(self.m)}
        self.blocked = env.blocked.copy()
        self.journeys: list[Journey] = []
        self.round_no = 0
        self.trip = 0
        self.n_cells = self.blocked.shape[0]
        self.view_cells = int(round(s.field_of_view_um / s.resolution_um))
        self.delivered = 0

    # -- the harvest -------------------------------------------------------------
    def run(self) -> list[Journey]:
        s, env = self.s, self.env
        if len(env.targets) == 0:
            return self.journeys
        inner = s.fov_inner_um
        alloc = allocate(
            env.targets,
            np.array([[s.device_um / 2, s.device_um / 2]]),
            self.m,
            (inner, inner),
            s.capacity,
            s.cvrp_time_limit_s,
            seed=self.task.env,
            solution_limit=s.cvrp_solutions,
        )
        for t_no, trip in enumerate(alloc.trips):
            self.trip = t_no
            for c in trip.clusters:
                self._harvest_cluster(list(alloc.clusters[c].members))
            self._return()
            for r in range(self.m):
                if math.dist(self.pos[r], self.slots[r]) < 1e-6:
                    self.delivered += self.load[r]
                    self.load[r] = 0
        return self.journeys

    def _harvest_cluster(self, members: list[int]) -> None:
        """In rounds, each robot to its next target (nearest in turn, up to its room)."""
        room = [self.s.capacity - self.load[r] for r in range(self.m)]
        order = assign_in_cluster(np.array([self.pos[r] for r in range(self.m)]), self.env.targets[members], room)
        for rnd in range(max((len(o) for o in order), default=0)):
            picks = {r: members[order[r][rnd]] for r in range(self.m) if rnd < len(order[r])}
            goals = {r: (float(self.env.targets[k][0]), float(self.env.targets[k][1])) for r, k in picks.items()}
            self._go(goals, "target", picks)

    def _go(self, goals: dict[int, Point], kind: str, picks: dict[int, int] | None = None) -> None:
        """Transit hops while the group and ``goals`` do not fit one view, then the round.
        The group is every robot, or on the way back only the robots not yet home; a hop
        takes the robots nearest the goals that fit one view (the rest stay behind)."""
        if kind == "return":
            goals = {r: g for r, g in goals.items() if math.dist(g, self.pos[r]) > 1e-6}
            members = sorted(goals)
        else:
            members = list(range(self.m))
        if not goals:
            return
        inner = self.s.fov_inner_um
        aim = np.mean(list(goals.values()), axis=0)
        for _ in range(self.s.max_hops):
            group = self._subgroup(members, aim)
            if fits(np.array([self.pos[r] for r in group] + list(goals.values())), (inner, inner)):
                break
            if not self._hop(aim, group):
                break
        self._round(goals, kind, picks or {}, members=members)

    def _return(self) -> None:
        """Every robot back to its start slot: the view fetches the robots left behind,
        nearest group first, while that brings anyone home."""
        for _ in range(self.m):
            away = {r: self.slots[r] for r in range(self.m) if math.dist(self.pos[r], self.slots[r]) > 1e-6}
            if not away:
                return
            before = dict(self.pos)
            self._go(away, "return")
            if all(math.dist(before[r], self.pos[r]) < 1e-6 for r in away):
                return

    def _subgroup(self, members: list[int], aim: np.ndarray) -> list[int]:
        """The robots that travel together: nearest ``aim`` first, while they fit one view
        with room (two robot diameters) to move in."""
        room = self.s.fov_inner_um - 4 * self.s.robot_radius_um
        chosen: list[int] = []
        for r in sorted(members, key=lambda k: (math.dist(self.pos[k], aim), k)):
            if fits(np.array([self.pos[k] for k in chosen + [r]]), (room, room)):
                chosen.append(r)
        return chosen or sorted(members)[:1]

    def _hop(self, aim_at: np.ndarray, members: list[int]) -> bool:
        """One transit round of ``members`` towards ``aim_at`` (µm) as far as one view
        allows; whether any robot moved."""
        s = self.s
        starts = np.array([self.pos[r] for r in members])
        aim = aim_at - starts.mean(axis=0)
        room = s.fov_inner_um - (starts.max(axis=0) - starts.min(axis=0))
        if (room <= 0).any():
            return False
        scale = min([1.0] + [room[d] / abs(aim[d]) for d in (0, 1) if abs(aim[d]) > 1e-9])
        v = aim * scale
        if float(np.hypot(*v)) < s.robot_radius_um:
            return False
        wanted = {r: (float(self.pos[r][0] + v[0]), float(self.pos[r][1] + v[1])) for r in members}
        centre = _box_centre([self.pos[r] for r in members] + list(wanted.values()))
        i0, j0, crop = self._view(centre)
        goals, refused = self._free_spots(wanted, i0, j0, crop)
        before = dict(self.pos)
        self._round(goals, "transit", {}, centre, refused, members)
        return any(math.dist(before[r], self.pos[r]) > 1e-6 for r in members)

    # -- one round ---------------------------------------------------------------
    def _view(self, centre: Point) -> tuple[int, int, np.ndarray]:
        """The view's top-left cell and a copy of its occupancy, the view kept on the device."""
        res, n = self.s.resolution_um, self.view_cells
        i0 = int(np.clip(round(centre[1] / res - n / 2), 0, self.n_cells - n))
        j0 = int(np.clip(round(centre[0] / res - n / 2), 0, self.n_cells - n))
        return i0, j0, self.blocked[i0 : i0 + n, j0 : j0 + n].copy()

    def _in_view(self, p: Point, i0: int, j0: int) -> bool:
        s = self.s
        x0, y0 = j0 * s.resolution_um, i0 * s.resolution_um
        pad = s.robot_radius_um + s.fov_edge_um
        side = s.field_of_view_um - pad
        return (x0 + pad <= p[0] <= x0 + side) and (y0 + pad <= p[1] <= y0 + side)

    def _free_spots(self, wanted: dict[int, Point], i0: int, j0: int, crop: np.ndarray):
        """Per robot, the free spot nearest its wanted point (within the transit search
        radius, in the view, clear of obstacles and of the spots already given)."""
        s = self.s
        res = s.resolution_um
        clear = ndi.distance_transform_edt(~crop) * res
        n = crop.shape[0]
        pad = int(math.ceil((s.robot_radius_um + s.fov_edge_um) / res))
        ok = clear >= s.robot_radius_um + 1.5 * res
        ok[:pad], ok[n - pad :], ok[:, :pad], ok[:, n - pad :] = False, False, False, False
        goals: dict[int, Point] = {}
        refused: dict[int, str] = {}
        w = int(math.ceil(s.transit_search_um / res))
        for r in sorted(wanted, key=lambda k: -math.dist(self.pos[k], wanted[k])):
            cj, ci = wanted[r][0] / res - j0, wanted[r][1] / res - i0
            a0, a1 = max(0, int(ci) - w), min(n, int(ci) + w + 1)
            b0, b1 = max(0, int(cj) - w), min(n, int(cj) + w + 1)
            ii, jj = np.nonzero(ok[a0:a1, b0:b1])
            if ii.size:
                ii, jj = ii + a0, jj + b0
                xs, ys = (jj + 0.5) * res + j0 * res, (ii + 0.5) * res + i0 * res
                d = np.hypot(xs - wanted[r][0], ys - wanted[r][1])
                for gx, gy in goals.values():
                    d[np.hypot(xs - gx, ys - gy) < 2 * s.robot_radius_um + 2 * res] = np.inf
                k = int(np.argmin(d))
                if np.isfinite(d[k]) and d[k] <= s.transit_search_um:
                    goals[r] = (float(xs[k]), float(ys[k]))
                    continue
            refused[r] = f"no free spot for the group within {s.transit_search_um:.0f} µm of {um(wanted[r])}"
        return goals, refused

    def _round(
        self,
        goals: dict[int, Point],
        kind: str,
        picks: dict[int, int],
        centre: Point | None = None,
        refused: dict[int, str] | None = None,
        members: list[int] | None = None,
    ) -> None:
        """Place the view, give idle robots goals, plan every member in view, record a
        journey for each member (the other robots stand still as obstacles)."""
        s, env = self.s, self.env
        res = s.resolution_um
        inner = (s.fov_inner_um, s.fov_inner_um)
        refused = dict(refused or {})
        members = list(range(self.m)) if members is None else members
        if centre is None:
            everyone = [self.pos[r] for r in members] + list(goals.values())
            must = list(goals.values()) + [self.pos[r] for r in goals]
            centre = _box_centre(
                everyone
                if fits(np.array(everyone), inner)
                else must
                if fits(np.array(must), inner)
                else list(goals.values())
            )
        for k in picks.values():  # a cell being collected is not an obstacle
            self._set_region(env.target_ids[k], False)
        i0, j0, crop = self._view(centre)
        ox, oy = j0 * res, i0 * res
        fov = (ox + s.field_of_view_um / 2, oy + s.field_of_view_um / 2)
        outcome: dict[int, tuple[str, str, float]] = {}
        for r in members:
            if not self._in_view(self.pos[r], i0, j0):
                outcome[r] = (
                    "out_of_view",
                    f"start {um(self.pos[r])} outside the field of view centred at {um(fov)}",
                    0.0,
                )
        staying = [r for r in range(self.m) if r in outcome or r in refused or r not in members]
        goals = {r: g for r, g in goals.items() if r not in outcome}
        idle = [r for r in members if r not in outcome and r not in goals and r not in refused]
        if idle and kind == "target":
            taken = [(x - ox, y - oy) for x, y in goals.values()] + [
                (self.pos[r][0] - ox, self.pos[r][1] - oy) for r in staying
            ]
            try:
                pts = poisson_disk_goals(
                    len(idle),
                    (0.0, 0.0, s.field_of_view_um, s.field_of_view_um),
                    s.robot_radius_um + s.fov_edge_um,
                    crop,
                    res,
                    np.array(taken, float).reshape(-1, 2),
                    self._seed(),
                    max_tries=500,
                )
                for r, p in zip(idle, pts):
                    goals[r] = (float(p[0] + ox), float(p[1] + oy))
            except RuntimeError:
                for r in idle:
                    refused[r] = "no Poisson-disk goal fits in the field of view"
        for r, why in refused.items():
            if r not in outcome:
                outcome[r] = ("invalid_goal", why, 0.0)
        kinds = {r: (kind if (kind != "target" or r in picks) else "idle") for r in range(self.m)}
        movers = {r: g for r, g in goals.items() if r not in outcome}
        planned, secs, work = self._plan(crop, ox, oy, movers, [r for r in range(self.m) if r not in movers])
        outcome.update(planned)
        for r, k in picks.items():
            if outcome.get(r, ("",))[0] != "success":
                self._set_region(env.target_ids[k], True)  # not collected: still there
        shown = {r: goals.get(r, self.pos[r]) for r in range(self.m)}
        for r in members:
            o, detail, length = outcome.get(r, ("out_of_view", "", 0.0))
            st, gl = self.pos[r], shown[r]
            self.journeys.append(
                Journey(
                    self.task.dilution,
                    self.task.env,
                    round(env.free_space, 5),
                    self.m,
                    self.trip,
                    self.round_no,
                    r,
                    kinds[r],
                    o,
                    detail[:200],
                    round(st[0], 1),
                    round(st[1], 1),
                    round(gl[0], 1),
                    round(gl[1], 1),
                    round(math.dist(st, gl), 1),
                    round(length, 1),
                    self.load[r],
                    round(fov[0], 1),
                    round(fov[1], 1),
                    work,
                    round(secs, 4),
                )
            )
        for r, (o, _, _) in outcome.items():
            if o == "success":
                self.pos[r] = movers[r]
                if r in picks:
                    self.load[r] += 1
        self.round_no += 1

    def _seed(self) -> int:
        return (self.s.seed * 7919 + self.task.env * 1_000_003 + self.m * 101 + self.round_no) % (2**32)

    def _plan(self, crop: np.ndarray, ox: float, oy: float, goals: dict[int, Point], still: list[int]):
        """AA-SIPP(m) for the robots with goals in the view (its corner at ``(ox, oy)``, device
        µm), the ``still`` ones stamped as obstacles; per robot ``(outcome, detail, path µm)``,
        wall seconds, expansions."""
        s = self.s
        res = s.resolution_um
        origin = (ox, oy)
        area = (ox, oy, ox + crop.shape[1] * res, oy + crop.shape[0] * res)
        grid = crop.copy()
        for r in still:
            _stamp_disk(grid, origin, self.pos[r], s.robot_radius_um, res)
        movers = tuple(Mover(r, self.pos[r], g, s.robot_radius_um) for r, g in goals.items())
        out: dict[int, tuple[str, str, float]] = {}
        if not movers:
            return out, 0.0, 0
        for r, msgs in endpoint_problems(PathRequest(grid, res, movers, s.speed_um_s, area, origin)).items():
            bad_start = any(m.startswith("start") for m in msgs)
            out[r] = (
                "invalid_start" if bad_start else "invalid_goal",
                "; ".join(_plain(m, self.pos[r], goals[r]) for m in msgs),
                0.0,
            )
        for m in movers:
            if m.id in out:
                _stamp_disk(grid, origin, m.start, s.robot_radius_um, res)
        movers = tuple(m for m in movers if m.id not in out)
        if not movers:
            return out, 0.0, 0
        request = PathRequest(grid, res, movers, s.speed_um_s, area, origin)
        t0 = time.perf_counter()
        planned = plan_request(request, s.plan_time_limit_s, PlannerOptions(max_attempts=s.plan_attempts))
        secs = time.perf_counter() - t0
        # cut short by the wall-clock guard: any robot left unplanned might have been planned
        kind = "time_limit" if planned.result.guard_fired else "planning_failure"
        for r, why in planned.failed.items():
            out[r] = (kind, why, 0.0)
        if s.check_plans and planned.paths:
            resting = [m for m in movers if m.id in planned.failed]
            for breach in check_paths(request, planned.paths, [m for m in movers if m.id in planned.paths], resting):
                for r in breach.robots:
                    if r not in out:
                        v = breach.violation
                        out[r] = ("check_failed", f"{v.kind}: {v.detail}", 0.0)
        for r in planned.paths:
            if r not in out:
                out[r] = ("success", "", planned.length_um(r))
        return out, secs, int(planned.result.expansions)

    def _set_region(self, rid: int, value: bool) -> None:
        sl = self.env.slices[rid - 1]
        self.blocked[sl][self.env.labels[sl] == rid] = value


def _plain(msg: str, start: Point, goal: Point) -> str:
    """A planner endpoint message in device coordinates (µm) and plain numbers."""
    at = um(start) if msg.startswith("start") else um(goal)
    what = msg.split(" ", 1)[0]
    if "not inside the working area" in msg:
        return f"{what} {at}: the robot's disk is not inside the field of view"
    if "blocked cell" in msg:
        return f"{what} {at}: the robot's disk overlaps an obstacle"
    if "overlaps robot" in msg or "overlaps the goal of robot" in msg:
        other = msg.rsplit("robot ", 1)[1].split(" ")[0]
        return f"{what} {at}: overlaps robot {other}'s {what}"
    return f"{what} {at}: {msg}"


def _stamp_disk(blocked: np.ndarray, origin: Point, xy: Point, r_um: float, res: float) -> None:
    """Block the cells of a disk at ``xy`` (device µm) on a grid whose corner is at ``origin``."""
    canvas = blocked.view(np.uint8)
    centre = (int(round((xy[0] - origin[0]) / res)), int(round((xy[1] - origin[1]) / res)))
    cv2.circle(canvas, centre, int(math.ceil(r_um / res)) + 1, 1, -1)


def run_task(task: Task, model_json: str, s: StudySettings) -> list[Journey]:
    """All journeys of ``task.n_robots`` robots harvesting one environment."""
    return GroupRun(s, cached_environment(model_json, s, task.dilution, task.env), task).run()
