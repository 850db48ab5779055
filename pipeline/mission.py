"""From a seen scene to the stages a run executes: the paper's microsphere swap.

Each robot collects a sphere, carries it to where another robot's sphere lay, and puts
it down; the stages (collect, transport, release) are barriers. Every stage is planned
with AA-SIPP(m) on the occupancy grid (debris, plus the spheres not being moved), its
paths are checked by the independent checker, and turned into pose tracks whose heading
faces the chamber opening along the final approach, so the target enters the slot.
Release backs each robot straight out along its heading, so the sphere leaves through
the slot while an annulus holds it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from oetdm.pipeline.mission_errors import MissionError, NoRunIn
from oetdm.pipeline.path_plan import Mover, PathRequest, check_paths, plan_request
from oetdm.pipeline.scene import OccupancyGrid, cells_touching_disk
from oetdm.pipeline.trajectory import PoseTrack


def with_headings(path: np.ndarray, theta0: float, theta1: float, turn_rad_s: float) -> PoseTrack:
    """Add headings to a ``(t, x, y)`` path: turn from ``theta0`` to ``theta1`` at no more
    than ``turn_rad_s`` from the start (while moving), then hold ``theta1``."""
    path = np.asarray(path, float)
    dth = (theta1 - theta0 + math.pi) % (2 * math.pi) - math.pi
    t_turn = abs(dth) / turn_rad_s
    times = np.union1d(path[:, 0], [min(t_turn, path[-1, 0])] if t_turn > 0 else [])
    xs = np.interp(times, path[:, 0], path[:, 1])
    ys = np.interp(times, path[:, 0], path[:, 2])
    frac = np.clip(times / t_turn, 0.0, 1.0) if t_turn > 0 else np.ones_like(times)
    rows = np.stack([times, xs, ys, theta0 + frac * dth], axis=1)
    if t_turn > path[-1, 0]:  # a short path: finish turning in place at the goal
        rows = np.vstack([rows, [t_turn, xs[-1], ys[-1], theta0 + dth]])
    return PoseTrack(rows)


def _angle_diff(a: float, b: float) -> float:
    """``a - b`` wrapped to [-π, π)."""
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def turn_then_follow(path: np.ndarray, theta0: float, theta1: float, turn_s: float) -> PoseTrack:
    """Turn in place from ``theta0`` to ``theta1`` over ``turn_s`` seconds, then follow
    the ``(t, x, y)`` path (shifted by ``turn_s``) holding ``theta1``."""
    path = np.asarray(path, float)
    x0, y0 = path[0, 1:]
    theta1 = theta0 + _angle_diff(theta1, theta0)
    head = np.array([[0.0, x0, y0, theta0]])
    body = np.column_stack([path[:, 0] + turn_s, path[:, 1:], np.full(len(path), theta1)])
    return PoseTrack(np.vstack([head, body]) if turn_s > 0 else body)


@dataclass
class StagePlan:
    """One stage of a run: a track per robot and the targets held by annuli (µm).

    ``hold_until_arrival``: robot id -> point its annulus holds until the robot arrives
    (collect). ``hold_always``: points held for the whole stage (release).
    ``sprite_value``: the robots' light (1-255); dimmer light pulls a robot towards its
    trap with less force, so a trap that jumps (a late frame) cannot jerk it.
    """

    name: str
    tracks: dict[int, PoseTrack]
    hold_until_arrival: dict[int, tuple[float, float]] = field(default_factory=dict)
    hold_always: list[tuple[float, float]] = field(default_factory=list)
    settle_s: float = 0.5
    sprite_value: int = 255

    @property
    def duration_s(self) -> float:
        return max((t.duration_s for t in self.tracks.values()), default=0.0)


@dataclass(frozen=True)
class SwapTask:
    """Robot ``robot`` collects the target at ``pick`` and releases it at ``drop`` (µm).

    ``sit_offset_um``: from the pick to where the robot's centre stops to collect it (µm;
    (0, 0): on the pick). Off the pick, the run-in heads from that point towards the pick,
    so the target ends in the chamber ahead of the centre (:func:`pick_offsets`): a
    robot can then collect a target it could not sit centred on (debris, another target
    or the working area's edge a few µm too near)."""

    robot: int
    target: int
    pick: tuple[float, float]
    drop: tuple[float, float]
    sit_offset_um: tuple[float, float] = (0.0, 0.0)

    @property
    def sit(self) -> tuple[float, float]:
        """Where the robot's centre stops to collect (µm): the pick plus the offset."""
        return (self.pick[0] + self.sit_offset_um[0], self.pick[1] + self.sit_offset_um[1])

    @property
    def sit_heading(self) -> float | None:
        """The run-in's heading (rad) an offset sit needs (from the sit towards the pick),
        or None when the robot sits on the pick (any heading)."""
        dx, dy = self.sit_offset_um
        return None if dx == 0.0 and dy == 0.0 else math.atan2(-dy, -dx)


@dataclass(frozen=True)
class MissionSettings:
    """Speeds (µm/s, rad/s), clearances (µm) and planner limits of a mission."""

    speed_um_s: float = 65.0
    turn_rad_s: float = 0.8
    target_clearance_um: float = 6.0
    robot_margin_um: float = 10.0  # planned robots keep this much more apart than touching
    run_in_factor: float = 1.3  # straight run-in before a drop, robot radii (> 1 + target/robot)
    plan_time_limit_s: float = 20.0
    #: the robots' light while they carry (1-255). Dimmer light bounds the dash after a trap
    #: that jumped (tests/bench/bench_carry.py), but it also weakens the torque that turns
    #: the robot with its sprite: at 160 robots on the simulated rig fell a tooth (60°)
    #: behind a turn in transport and pushed their target out sideways when they backed
    #: out of the drop. The default is full light.
    carry_sprite_value: int = 255


def blocked_with_targets(occupancy: OccupancyGrid, targets: list[tuple[float, float, float]]) -> np.ndarray:
    """The occupancy grid with target disks ``(x, y, r)`` µm added as obstacles (every
    cell whose square a disk reaches)."""
    blocked = occupancy.blocked.astype(bool).copy()
    for x, y, r in targets:
        cells = cells_touching_disk(blocked.shape, occupancy.resolution_um, occupancy.origin_um, x, y, r)
        if cells is not None:
            rows, cols, mask = cells
            blocked[rows, cols] |= mask
    return blocked


def _plan_stage(
    name: str,
    starts: dict[int, tuple[float, float]],
    goals: dict[int, tuple[float, float]],
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    radius_um: float,
    area: tuple[float, float, float, float],
    s: MissionSettings,
) -> dict[int, np.ndarray]:
    """Plan and check one stage. Robots are planned a little larger than they are, so a
    robot lagging its trap does not touch its neighbour; where that fails for some robots
    (a start or goal too near debris for the margin, say), smaller margins are tried for
    those robots only: the others keep theirs, so two planned disks still keep at least
    the larger of their two margins apart. Before, every robot's margin fell to zero at
    once, and two robots planned to touch in transport ran into each other (unseen seed
    502, 5 robots: one held back by the other, lost, the pair left out)."""
    from scipy.ndimage import distance_transform_edt

    steps = sorted({s.robot_margin_um, s.robot_margin_um / 2, 0.0}, reverse=True)
    margin = {k: 0 for k in starts}  # index into ``steps`` per robot
    free: np.ndarray | None = None  # distance to debris, µm: only once a plan has failed

    def cramped(k: int) -> bool:
        """Whether robot ``k``'s start or goal is too near debris for its present margin
        (a cell's half diagonal allowed for: the planner tests disks against squares)."""
        nonlocal free
        if free is None:
            free = distance_transform_edt(~blocked.astype(bool)) * occupancy.resolution_um
        need = radius_um + steps[margin[k]] + occupancy.resolution_um * 0.71
        return min(_clearance_at(free, occupancy, starts[k]), _clearance_at(free, occupancy, goals[k])) < need

    while True:
        movers = tuple(Mover(k, starts[k], goals[k], radius_um + steps[margin[k]]) for k in sorted(starts))
        planned = plan_request(_request(blocked, occupancy, movers, s.speed_um_s, area), s.plan_time_limit_s)
        if not planned.failed:
            _check(name, planned.paths, movers, blocked, occupancy, s.speed_um_s, area)
            return planned.paths
        smaller = [k for k in planned.failed if margin[k] + 1 < len(steps)]
        # the robots cramped at an end first: the others' failures often follow from theirs
        shrink = [k for k in smaller if cramped(k)] or smaller
        if not shrink:
            why = "; ".join(f"robot {k}: {v}" for k, v in planned.failed.items())
            raise MissionError(f"{name}: planning failed ({why})", robots=tuple(planned.failed))
        for k in shrink:
            margin[k] += 1


def _request(
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    movers: Sequence[Mover[int]],
    speed: float,
    area: tuple[float, float, float, float],
) -> PathRequest[int]:
    """The planning seam's request for a stage: ``blocked`` laid where the occupancy grid lies."""
    return PathRequest(blocked, occupancy.resolution_um, tuple(movers), speed, area, occupancy.origin_um)


def _check(
    name: str,
    paths: dict[int, np.ndarray],
    movers: Sequence[Mover[int]],
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    speed: float,
    area,
) -> None:
    """The independent checker on sample-frame paths; refuses the stage on any breach."""
    breaches = check_paths(_request(blocked, occupancy, movers, speed, area), paths)
    if breaches:
        first = "; ".join(str(b) for b in breaches[:3])
        raise MissionError(f"{name}: the independent checker refused the plan ({first})")


def plan_swap(
    robots: dict[int, tuple[float, float, float]],
    tasks: list[SwapTask],
    other_targets: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    working_area_um: tuple[float, float, float, float],
    robot_radius_um: float,
    target_radius_um: float,
    settings: MissionSettings | None = None,
    from_stage: str = "collect",
    carrying: frozenset[int] | set[int] = frozenset(),
) -> list[StagePlan]:
    """The checked stages of a swap. ``robots``: id -> (x, y, θ) µm/rad, sample frame;
    ``other_targets``: targets not moved, ``(x, y, r)`` µm, kept clear of.
    ``from_stage="transport"`` re-plans from robots that already carry their targets
    (after a robot was lost and caught again): transport and release only. ``carrying``:
    in a collect re-planned mid-transport, the robots that still hold their target (their
    pick is where they stand); they stand still through the collect, obstacles to the
    robots collecting again, and carry on in transport."""
    if from_stage not in ("collect", "transport"):
        raise MissionError(f"cannot re-plan from the {from_stage} stage")
    s = settings or MissionSettings()
    clear = [(x, y, r + s.target_clearance_um) for x, y, r in other_targets]
    moving = [(t.pick[0], t.pick[1], target_radius_um + s.target_clearance_um) for t in tasks]
    by_robot = {t.robot: t for t in tasks}
    if set(by_robot) != set(robots):
        raise MissionError("every robot needs exactly one swap task")

    starts = {k: (p[0], p[1]) for k, p in robots.items()}
    picks = {k: by_robot[k].sit for k in robots}  # where each robot stands once it collected
    if from_stage == "transport":
        return _plan_transport_release(
            starts,
            {k: p[2] for k, p in robots.items()},
            by_robot,
            clear,
            occupancy,
            working_area_um,
            robot_radius_um,
            s,
        )
    collect, collect_heading = _plan_collect(
        robots, tasks, clear, moving, occupancy, working_area_um, robot_radius_um, target_radius_um, s, carrying
    )
    return [collect] + _plan_transport_release(
        picks, collect_heading, by_robot, clear, occupancy, working_area_um, robot_radius_um, s
    )


def plan_collect(
    robots: dict[int, tuple[float, float, float]],
    tasks: list[SwapTask],
    other_targets: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    working_area_um: tuple[float, float, float, float],
    robot_radius_um: float,
    target_radius_um: float,
    settings: MissionSettings | None = None,
    carrying: frozenset[int] | set[int] = frozenset(),
) -> StagePlan:
    """One checked collect stage on its own, for trips of several targets: each robot not
    in ``carrying`` collects its task's pick by a straight run-in, whatever its chamber
    already holds (the targets collected before ride in it, as in transport); the robots
    in ``carrying`` hold still where they stand (their pick), obstacles to the others.
    ``robots``: id -> (x, y, θ) µm/rad, one task each; ``other_targets``: ``(x, y, r)``
    µm, targets not moved now, kept clear of."""
    s = settings or MissionSettings()
    by_robot = {t.robot: t for t in tasks}
    if set(by_robot) != set(robots) or len(by_robot) != len(tasks):
        raise MissionError("collect: every robot needs exactly one task")
    clear = [(x, y, r + s.target_clearance_um) for x, y, r in other_targets]
    moving = [
        (t.pick[0], t.pick[1], target_radius_um + s.target_clearance_um) for t in tasks if t.robot not in carrying
    ]
    collect, _ = _plan_collect(
        robots, tasks, clear, moving, occupancy, working_area_um, robot_radius_um, target_radius_um, s, carrying
    )
    return collect


def _plan_collect(
    robots: dict[int, tuple[float, float, float]],
    tasks: list[SwapTask],
    clear: list[tuple[float, float, float]],
    moving: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    working_area_um: tuple[float, float, float, float],
    robot_radius_um: float,
    target_radius_um: float,
    s: MissionSettings,
    carrying: frozenset[int] | set[int],
) -> tuple[StagePlan, dict[int, float]]:
    """The checked collect stage and each robot's heading at its end: the robots not in
    ``carrying`` turn, go to their run-in starts and run straight in over their picks;
    those in ``carrying`` stand still. ``clear``: targets kept clear of, ``moving``: the
    picks (x, y, r) µm, each an obstacle to every robot but its own."""
    starts = {k: (p[0], p[1]) for k, p in robots.items()}
    picks = {t.robot: t.pick for t in tasks}
    sits = {t.robot: t.sit for t in tasks}
    headings = {t.robot: h for t in tasks if (h := t.sit_heading) is not None}
    held = {k: robots[k] for k in sorted(carrying) if k in robots}
    if len(held) == len(robots):
        raise MissionError("collect: every robot already carries its target")
    collecting = {k: p for k, p in robots.items() if k not in held}
    # Collect: every moved target but the robot's own blocks the way; a robot's own
    # target is cleared from the map so its chamber can close over it.
    blocked_collect = occupancy.blocked.astype(bool).copy()
    # Whatever the map shows inside a robot's own disk is the robot itself (a halo, a
    # touching fibre): it may always move off where it stands.
    for x, y, _ in robots.values():
        _clear_disk(blocked_collect, occupancy, (x, y), robot_radius_um + 2 * occupancy.resolution_um, to=False)
    # A robot that still carries its target waits where it stands, in the others' way.
    for x, y, _ in held.values():
        _clear_disk(blocked_collect, occupancy, (x, y), robot_radius_um, to=True)
    # The targets go in after: one beside a robot's start keeps what clearance it has, so
    # the robot sets off round it, not through it (its own target lay 108 µm from a robot,
    # inside the 100 + 11 µm it is kept clear by, was dropped from the map, and the robot
    # ran over it: seed 591, 5 robots, in real time).
    blocked_collect |= blocked_with_targets(
        occupancy, kept_clear_of(clear + moving, starts.values(), robot_radius_um, occupancy.resolution_um)
    )
    # The robots find their way to the run-in starts with every target in the way; only the
    # straight run-in may then close a chamber over its own target.
    blocked_run_in = blocked_collect.copy()
    for t in tasks:
        if t.robot in collecting:
            _clear_disk(blocked_run_in, occupancy, t.pick, target_radius_um + s.target_clearance_um)
    collect_paths, collect_heading = _plan_with_run_in(
        "collect",
        {k: starts[k] for k in collecting},
        {k: sits[k] for k in collecting},
        blocked_collect,
        occupancy,
        robot_radius_um,
        working_area_um,
        s,
        final_blocked=blocked_run_in,
        headings={k: h for k, h in headings.items() if k in collecting},
    )
    # Turn in place first, every robot for as long as the slowest turn, so the slot faces
    # the target all along the approach; shifting every path by the same time keeps the
    # plan collision-free.
    turn_s = max(abs(_angle_diff(collect_heading[k], robots[k][2])) / s.turn_rad_s for k in collecting)
    tracks = {k: turn_then_follow(collect_paths[k], robots[k][2], collect_heading[k], turn_s) for k in collecting}
    for k, (x, y, th) in held.items():
        tracks[k] = PoseTrack(np.array([[0.0, x, y, th]]))
        collect_heading[k] = th
    return StagePlan(
        "collect", dict(sorted(tracks.items())), hold_until_arrival={k: picks[k] for k in collecting}
    ), collect_heading


def _plan_transport_release(
    starts, headings, by_robot, clear, occupancy, working_area_um, robot_radius_um: float, s: MissionSettings
) -> list[StagePlan]:
    """Transport (the moved targets ride in chambers; the others still block) and release."""
    robots = sorted(starts)
    picks = starts
    collect_heading = headings
    drops = {k: by_robot[k].drop for k in robots}
    blocked_transport = blocked_with_targets(
        occupancy, _away_from(clear, list(picks.values()) + list(drops.values()), robot_radius_um)
    )
    for x, y in picks.values():  # as in collect: a robot may always leave where it stands
        _clear_disk(blocked_transport, occupancy, (x, y), robot_radius_um + 2 * occupancy.resolution_um, to=False)
    # Targets at a drop do not close its run-in, debris does. (In a first swap plan every
    # drop is also a pick and was cleared just above; re-planned from robots caught
    # mid-route, the picks moved, and a target beside a drop refused every run-in.)
    for x, y in drops.values():
        _clear_disk(blocked_transport, occupancy, (x, y), robot_radius_um + 2 * occupancy.resolution_um)
    full, drop_heading = _plan_with_run_in(
        "transport", picks, drops, blocked_transport, occupancy, robot_radius_um, working_area_um, s
    )
    transport = StagePlan(
        "transport",
        {k: with_headings(full[k], collect_heading[k], drop_heading[k], s.turn_rad_s) for k in robots},
        sprite_value=s.carry_sprite_value,
    )
    # Release backs out along the run-in line, so the target leaves through the slot and
    # the move checks as its mirror did.
    run_in_s = s.run_in_factor * robot_radius_um / s.speed_um_s
    approach = {k: tuple(full[k][-2, 1:]) for k in robots}
    back = {k: np.array([[0.0, *drops[k]], [run_in_s, *approach[k]]]) for k in robots}
    _check(
        "release",
        back,
        [Mover(k, drops[k], approach[k], robot_radius_um) for k in robots],
        blocked_transport,
        occupancy,
        s.speed_um_s,
        working_area_um,
    )
    release = StagePlan(
        "release",
        {k: PoseTrack(np.column_stack([back[k], np.full(2, drop_heading[k])])) for k in robots},
        hold_always=[drops[k] for k in sorted(drops)],
    )
    return [transport, release]


def _plan_with_run_in(
    name: str,
    starts,
    ends,
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    radius_um: float,
    area,
    s: MissionSettings,
    final_blocked: np.ndarray | None = None,
    headings: dict[int, float] | None = None,
) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """Plan every robot to a point ``run_in_factor`` radii before its end, then (all at
    once, after the last arrives) straight into the end. The straight run-in is what lets
    a target enter, or leave, a chamber through its slot. ``final_blocked``: the map the
    run-ins are checked against (default ``blocked``); ``headings``: robot -> the one
    run-in heading (rad) it may take (an offset sit). Returns checked ``(t, x, y)`` paths
    and each run-in's heading."""
    final_blocked = blocked if final_blocked is None else final_blocked
    run_in = s.run_in_factor * radius_um
    approach = _approach_points(
        ends, run_in, final_blocked, occupancy, radius_um, area, starts, stage=name, headings=headings
    )
    # A robot may start at the edge of the working area (its trap holds it there, or it
    # was caught again where it had been knocked to): the plan's area takes in every start.
    area = _including_disks(area, starts.values(), radius_um + s.robot_margin_um)
    # Robots that stand pressed together (or are measured so) first step straight apart:
    # the planner cannot start a robot inside another's disk.
    apart = moved_apart(starts, radius_um, 2 * s.robot_margin_um, blocked, occupancy, area)
    paths = _plan_stage(name, apart, {k: approach[k][0] for k in starts}, blocked, occupancy, radius_um, area, s)
    if apart != starts:
        step_s = max(math.dist(starts[k], apart[k]) for k in starts) / s.speed_um_s
        paths = {k: np.vstack([[[0.0, *starts[k]]], paths[k] + [step_s, 0.0, 0.0]]) for k in starts}
    arrive = max(p[-1, 0] for p in paths.values())
    run_in_s = run_in / s.speed_um_s
    full = {k: np.vstack([paths[k], [[arrive, *approach[k][0]], [arrive + run_in_s, *ends[k]]]]) for k in starts}
    _check(
        name,
        full,
        [Mover(k, starts[k], ends[k], radius_um) for k in starts],
        final_blocked,
        occupancy,
        s.speed_um_s,
        area,
    )
    return full, {k: approach[k][1] for k in starts}


def moved_apart(
    starts: dict[int, tuple[float, float]],
    radius_um: float,
    gap_um: float,
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    area: tuple[float, float, float, float],
) -> dict[int, tuple[float, float]]:
    """Where robots standing closer than touching plus half ``gap_um`` (µm) should step to
    first: each such pair pushed apart along the line of their centres until ``gap_um``
    separates their disks, a robot that cannot move (debris within half ``gap_um`` of its
    disk, the working area's edge) leaving the whole step to the other. The others keep their starts. Raises
    :class:`MissionError` when a pair cannot be parted."""
    from scipy.ndimage import distance_transform_edt

    pos = {k: np.asarray(p, float) for k, p in starts.items()}
    need, near = 2 * radius_um + gap_um, 2 * radius_um + gap_um / 2
    pressed = [(a, b) for a in sorted(pos) for b in sorted(pos) if a < b and np.hypot(*(pos[a] - pos[b])) < near]
    if not pressed:
        return dict(starts)
    free = distance_transform_edt(~blocked.astype(bool)) * occupancy.resolution_um

    def fits(k: int, p: np.ndarray) -> bool:
        inside = (
            area[0] + radius_um <= p[0] <= area[2] - radius_um and area[1] + radius_um <= p[1] <= area[3] - radius_um
        )
        line = [pos[k] + f * (p - pos[k]) for f in np.linspace(0.25, 1.0, 4)]
        return inside and all(_clearance_at(free, occupancy, q) >= radius_um + gap_um / 2 for q in line)

    for _ in range(50):  # a few rounds settle a cluster of three or four
        moved = False
        for a, b in [(a, b) for a in sorted(pos) for b in sorted(pos) if a < b]:
            d = pos[b] - pos[a]
            dist = float(np.hypot(*d))
            if dist >= need - 1e-6 or (dist >= near and (a, b) not in pressed):
                continue
            unit = d / dist if dist > 1e-9 else np.array([1.0, 0.0])
            short = need - dist
            for share_a in (0.5, 0.0, 1.0):
                pa, pb = pos[a] - unit * short * share_a, pos[b] + unit * short * (1 - share_a)
                ok_a = share_a == 0.0 or fits(a, pa)
                ok_b = share_a == 1.0 or fits(b, pb)
                if ok_a and ok_b:
                    pos[a], pos[b], moved = pa, pb, True
                    break
            else:
                raise MissionError(
                    f"robots {a} and {b} stand {dist - 2 * radius_um:.0f} µm apart "
                    f"and cannot step apart (debris or the edge of the working area)",
                    robots=(a, b),  # a swap can go on without them (each stands, an obstacle)
                )
        if not moved:
            break
    return {k: (float(p[0]), float(p[1])) for k, p in pos.items()}


def spots_aside(
    start: tuple[float, float],
    keep_clear: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    area: tuple[float, float, float, float],
    radius_um: float,
    margin_um: float = 10.0,
) -> list[tuple[float, float]]:
    """Where a robot (``radius_um``) that has nothing left to do could stand out of the
    others' way, nearest ``start`` first (``start`` itself when it is such a point): points
    of a half-radius lattice whose disk, grown
    by ``margin_um``, stays inside ``area``, clear of debris, and clear of every
    ``keep_clear`` disk ``(x, y, r)`` µm (what the others still need: their run-ins and
    the room round them, the robots, the targets)."""
    res = occupancy.resolution_um
    free = clearance_map(occupancy)
    grow = radius_um + margin_um
    step = radius_um / 2
    xs = np.arange(area[0] + grow, area[2] - grow + 1e-9, step)
    ys = np.arange(area[1] + grow, area[3] - grow + 1e-9, step)
    if not len(xs) or not len(ys):
        return []
    gx, gy = (np.append(a.ravel(), v) for a, v in zip(np.meshgrid(xs, ys), start))  # and where it is
    ok = np.ones(gx.shape, bool)
    for x, y, r in keep_clear:
        ok &= np.hypot(gx - x, gy - y) >= r + grow
    spots = [
        (float(x), float(y)) for x, y in zip(gx[ok], gy[ok]) if _clearance_at(free, occupancy, (x, y)) >= grow + res
    ]
    return sorted(spots, key=lambda p: math.dist(p, start))  # stable: ties keep lattice order


def plan_move_aside(
    name: str,
    robot: int,
    pose: tuple[float, float, float],
    standing: dict[int, tuple[float, float, float]],
    keep_clear: list[tuple[float, float, float]],
    obstacles: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    area: tuple[float, float, float, float],
    radius_um: float,
    settings: MissionSettings | None = None,
    sprite_value: int = 255,
    tries: int = 4,
) -> StagePlan | None:
    """One stage in which ``robot`` (at ``pose``) moves to the nearest spot out of the
    others' way (:func:`spots_aside` with ``keep_clear``), planned round the ``standing``
    robots and the ``obstacles`` (targets, ``(x, y, r)`` µm), heading along its way; the
    others stand still. None when it stands out of the way already. Raises
    :class:`MissionError` when none of the ``tries`` nearest spots can be reached."""
    s = settings or MissionSettings()
    start = (pose[0], pose[1])
    blocked = blocked_with_targets(
        occupancy, _away_from(obstacles, [start], radius_um) + [(x, y, radius_um) for x, y, _ in standing.values()]
    )
    _clear_disk(blocked, occupancy, start, radius_um + 2 * occupancy.resolution_um, to=False)
    spots = spots_aside(start, keep_clear, occupancy, area, radius_um, s.robot_margin_um)
    if spots and spots[0] == start:
        return None
    why = "no free spot in the working area"
    for spot in spots[:tries]:
        try:
            path = _plan_stage(
                name,
                {robot: start},
                {robot: spot},
                blocked,
                occupancy,
                radius_um,
                _including_disks(area, [start], radius_um + s.robot_margin_um),
                s,
            )[robot]
        except MissionError as exc:
            why = str(exc)
            continue
        heading = math.atan2(spot[1] - start[1], spot[0] - start[0])
        tracks = {k: PoseTrack(np.array([[0.0, *p]])) for k, p in standing.items()}
        tracks[robot] = with_headings(path, pose[2], heading, s.turn_rad_s)
        return StagePlan(name, dict(sorted(tracks.items())), sprite_value=sprite_value)
    raise MissionError(f"{name}: robot {robot} cannot move out of the way ({why})", robots=(robot,))


def _including_disks(area, centres, radius: float) -> tuple[float, float, float, float]:
    """The smallest rectangle holding ``area`` and every disk of ``radius`` at ``centres``."""
    x0, y0, x1, y1 = area
    for x, y in centres:
        x0, y0 = min(x0, x - radius), min(y0, y - radius)
        x1, y1 = max(x1, x + radius), max(y1, y + radius)
    return (x0, y0, x1, y1)


def kept_clear_of(
    disks: list[tuple[float, float, float]], points, radius_um: float, cell_um: float, gap_um: float = 0.5
) -> list[tuple[float, float, float]]:
    """The disks ``(x, y, r)`` µm to block on a grid of ``cell_um`` cells, each shrunk so
    that no cell it reaches comes within ``radius_um + gap_um`` of a robot standing at one
    of ``points`` (a robot may always stand where it stands); a disk left without a radius
    lies under a robot's footprint and is dropped (the robot cannot keep clear of it)."""
    pts = np.asarray(list(points), float).reshape(-1, 2)
    reach = cell_um * math.sqrt(2)  # a reached cell's farthest point from the disk
    out = []
    for x, y, r in disks:
        if len(pts):
            nearest = float(np.min(np.hypot(pts[:, 0] - x, pts[:, 1] - y)))
            r = min(r, nearest - radius_um - gap_um - reach)
        if r > 0:
            out.append((x, y, r))
    return out


def _away_from(disks: list[tuple[float, float, float]], points, radius_um: float) -> list:
    """The disks that do not touch a robot standing at one of ``points``: a target already
    under a robot's footprint cannot be an obstacle to it (the robot pushes it aside)."""
    pts = np.asarray(list(points), float).reshape(-1, 2)
    return [d for d in disks if not len(pts) or np.min(np.hypot(*(pts - d[:2]).T)) >= radius_um + d[2]]


def _clear_disk(blocked: np.ndarray, occupancy: OccupancyGrid, xy, r: float, to: bool | None = None) -> None:
    """Reset the cells a disk reaches (as :func:`blocked_with_targets` marks them) to the
    debris map (``to=None``) or to ``to``."""
    cells = cells_touching_disk(blocked.shape, occupancy.resolution_um, occupancy.origin_um, xy[0], xy[1], r)
    if cells is None:
        return
    rows, cols, mask = cells
    value = occupancy.blocked[rows, cols].astype(bool) if to is None else np.full(mask.shape, to)
    window = blocked[rows, cols]
    window[mask] = value[mask]


def _approach_points(
    drops: dict[int, tuple[float, float]],
    run_in_um: float,
    blocked: np.ndarray,
    occupancy: OccupancyGrid,
    clearance_um: float,
    area: tuple[float, float, float, float],
    starts=None,
    directions: int = 24,
    stage: str = "transport",
    headings: dict[int, float] | None = None,
) -> dict[int, tuple[tuple[float, float], float]]:
    """For each end point, the point ``run_in_um`` before it and the heading of the run-in:
    of the directions whose run-in line is clear of obstacles and whose start keeps the
    robot inside the working area, the one whose start lies farthest from the other
    robots' ends and run-in starts (up to a robot's reach), and nearest the robot's own
    start (``starts``: id -> (x, y)), so it need not go round its target. Every robot runs
    in at once, in the same time: no two run-ins may bring their robots (``clearance_um``
    in radius) closer than touching on the way; the best-scored choice that keeps them
    apart is taken. ``headings``: robot -> its only allowed heading (rad)."""
    from scipy.ndimage import distance_transform_edt

    res = occupancy.resolution_um
    free = distance_transform_edt(~blocked.astype(bool)) * res
    angles = np.arange(directions) * (2 * math.pi / directions)
    options: dict[int, list[tuple[tuple[float, float], float]]] = {}
    for k in sorted(drops):
        x, y = drops[k]
        options[k] = []
        for th in [headings[k]] if headings and k in headings else angles:
            line = [(x - f * run_in_um * math.cos(th), y - f * run_in_um * math.sin(th)) for f in np.linspace(0, 1, 9)]
            if any(_clearance_at(free, occupancy, p) < clearance_um + res for p in line):
                continue
            start = line[-1]
            if (
                area[0] + clearance_um <= start[0] <= area[2] - clearance_um
                and area[1] + clearance_um <= start[1] <= area[3] - clearance_um
            ):
                options[k].append((start, float(th)))
        if not options[k]:
            end = "pick" if stage == "collect" else "drop"
            raise NoRunIn(f"{stage}: no clear straight run-in to the {end} at ({x:.0f}, {y:.0f}) µm", robots=(k,))

    def score(k: int, start, chosen) -> float:
        others = [drops[j] for j in drops if j != k] + [chosen[j][0] for j in chosen]
        value = min(min((math.dist(start, o) for o in others), default=math.inf), 4 * clearance_um)
        return value - (0.5 * math.dist(start, starts[k]) if starts is not None else 0.0)

    order = sorted(drops)
    need = 2 * clearance_um + res
    budget = [20000]  # choices tried before giving up (24 directions, a handful of robots)

    def search(chosen: dict) -> dict | None:
        if len(chosen) == len(order):
            return chosen
        k = order[len(chosen)]
        for start, th in sorted(options[k], key=lambda o: -score(k, o[0], chosen)):
            budget[0] -= 1
            if budget[0] < 0:
                return None
            if all(run_ins_apart(start, drops[k], chosen[j][0], drops[j], need) for j in chosen):
                found = search({**chosen, k: (start, th)})
                if found is not None:
                    return found
        return None

    found = search({})
    if found is None:
        raise NoRunIn(f"{stage}: no straight run-ins keep robots {order} apart as they run in together")
    return found


def run_ins_apart(a0, a1, b0, b1, need_um: float) -> bool:
    """Whether two robots moving straight from ``a0`` to ``a1`` and from ``b0`` to ``b1``
    (µm) at once, over the same time, keep their centres at least ``need_um`` apart."""
    d0 = np.subtract(a0, b0, dtype=float)
    dv = np.subtract(a1, a0, dtype=float) - np.subtract(b1, b0, dtype=float)
    vv = float(dv @ dv)
    f = 0.0 if vv < 1e-12 else min(max(-float(d0 @ dv) / vv, 0.0), 1.0)
    return float(np.hypot(*(d0 + f * dv))) >= need_um


def clear_step(
    start,
    end,
    others,
    radius_um: float,
    occupancy: OccupancyGrid,
    area: tuple[float, float, float, float],
    gap_um: float = 10.0,
) -> bool:
    """Whether one robot (``radius_um``) may move straight from ``start`` to ``end`` (µm)
    while the robots at ``others`` stand still: clear of debris, at least ``gap_um``
    from every other robot's disk, and inside ``area`` all the way."""
    free = clearance_map(occupancy)
    a, b = np.asarray(start, float), np.asarray(end, float)
    n = max(2, int(math.dist(a, b) / occupancy.resolution_um) + 2)
    for p in (a + f * (b - a) for f in np.linspace(0.0, 1.0, n)):
        if not (
            area[0] + radius_um <= p[0] <= area[2] - radius_um and area[1] + radius_um <= p[1] <= area[3] - radius_um
        ):
            return False
        if _clearance_at(free, occupancy, p) < radius_um + occupancy.resolution_um:
            return False
        if any(math.dist(p, o) < 2 * radius_um + gap_um for o in others):
            return False
    return True


def _clearance_at(free: np.ndarray, occupancy: OccupancyGrid, xy) -> float:
    i, j = occupancy.cell_of(*xy)
    if not (0 <= i < free.shape[0] and 0 <= j < free.shape[1]):
        return 0.0
    return float(free[i, j])


def working_area_from_calibration(
    dmd_to_camera, dmd_shape: tuple[int, int], camera, margin_um: float = 0.0
) -> tuple[float, float, float, float]:
    """The sample rectangle the projector reaches and the camera sees (µm), from the
    calibration's DMD -> camera mapping: the inner bound of the DMD's distorted outline."""
    dh, dw = dmd_shape
    n = 64
    top = dmd_to_camera(np.stack([np.linspace(0, dw - 1, n), np.zeros(n)], 1))
    bottom = dmd_to_camera(np.stack([np.linspace(0, dw - 1, n), np.full(n, dh - 1)], 1))
    left = dmd_to_camera(np.stack([np.zeros(n), np.linspace(0, dh - 1, n)], 1))
    right = dmd_to_camera(np.stack([np.full(n, dw - 1), np.linspace(0, dh - 1, n)], 1))
    ch, cw = camera.sensor_shape
    x0 = max(float(left[:, 0].max()), 0.0)
    x1 = min(float(right[:, 0].min()), cw - 1.0)
    y0 = max(float(top[:, 1].max()), 0.0)
    y1 = min(float(bottom[:, 1].min()), ch - 1.0)
    a = camera.camera_to_sample(np.array([x0, y0]))
    b = camera.camera_to_sample(np.array([x1, y1]))
    return (float(a[0]) + margin_um, float(a[1]) + margin_um, float(b[0]) - margin_um, float(b[1]) - margin_um)


def reachable_targets(
    targets: list[tuple[float, float]],
    occupancy: OccupancyGrid,
    robot_radius_um: float,
    working_area_um: tuple[float, float, float, float],
    margin_um: float = 5.0,
    target_keepout_um: float = 12.0,
    run_in_um: float = 0.0,
    directions: int = 24,
) -> list[int]:
    """Indices of targets a robot can sit centred on: its disk (plus a margin) inside the
    working area, clear of every blocked cell, and clear of the other targets by their
    keep-out radius (the target's radius plus the clearance planning keeps from it). With
    ``run_in_um`` (µm), also a straight run-in of that length, in one of ``directions``,
    as clear: the way a chamber closes over a target, or brings one to this place; a
    target deep in a pile (a depot's) has none."""
    clear_at = _sit_test(targets, occupancy, robot_radius_um, working_area_um, margin_um, target_keepout_um)
    angles = np.arange(directions) * (2 * math.pi / directions)
    return [
        i
        for i, (x, y) in enumerate(np.asarray(targets, float).reshape(-1, 2))
        if clear_at(i, x, y)
        and (run_in_um <= 0 or any(_run_in_clear(clear_at, i, x, y, th, run_in_um) for th in angles))
    ]


#: why a robot cannot sit on a target, as :func:`sit_problems` names each
EDGE, DEBRIS, NEIGHBOUR, RUN_IN = "edge", "debris", "target", "run-in"


def pick_offsets(
    targets: list[tuple[float, float]],
    occupancy: OccupancyGrid,
    robot_radius_um: float,
    working_area_um: tuple[float, float, float, float],
    max_offset_um: float,
    run_in_um: float,
    margin_um: float = 5.0,
    target_keepout_um: float = 12.0,
    directions: int = 24,
    step_um: float = 4.0,
) -> dict[int, tuple[float, float]]:
    """The targets a robot can collect, index -> the sit offset (µm, from the target to
    where the robot's centre stops; see :attr:`SwapTask.sit_offset_um`). (0, 0) where
    :func:`reachable_targets` finds the target with ``run_in_um``; otherwise the smallest
    offset, up to ``max_offset_um`` in ``step_um`` steps, in one of ``directions``, whose
    sit passes the same tests (margin, keep-out, working area) with a clear straight
    run-in heading at the target, so the target ends ``|offset|`` ahead of the centre in
    the chamber. Of several directions at that offset, the one with the most room from
    debris. The tests are those of :func:`reachable_targets`, applied to the robot's
    centre instead of the target: nothing is allowed nearer the robot than before."""
    free = clearance_map(occupancy)
    clear_at = _sit_test(targets, occupancy, robot_radius_um, working_area_um, margin_um, target_keepout_um, free)
    angles = np.arange(directions) * (2 * math.pi / directions)
    steps = np.arange(step_um, max_offset_um + 1e-9, step_um).tolist() if step_um > 0 else []
    if max_offset_um > 0 and (not steps or steps[-1] < max_offset_um - 1e-9):
        steps.append(max_offset_um)
    out: dict[int, tuple[float, float]] = {}
    for i, (x, y) in enumerate(np.asarray(targets, float).reshape(-1, 2)):
        if clear_at(i, x, y) and any(_run_in_clear(clear_at, i, x, y, th, run_in_um) for th in angles):
            out[i] = (0.0, 0.0)
            continue
        for d in steps:
            fits = [
                (_clearance_at(free, occupancy, sit), (sit[0] - x, sit[1] - y))
                for th in angles
                for sit in [(x - d * math.cos(th), y - d * math.sin(th))]
                if clear_at(i, *sit) and _run_in_clear(clear_at, i, *sit, th, run_in_um)
            ]
            if fits:
                out[i] = max(fits)[1]
                break
    return out


def sit_problems(
    targets: list[tuple[float, float]],
    i: int,
    occupancy: OccupancyGrid,
    robot_radius_um: float,
    working_area_um: tuple[float, float, float, float],
    margin_um: float = 5.0,
    target_keepout_um: float = 12.0,
    clearance_um: np.ndarray | None = None,
) -> list[str]:
    """Why a robot cannot sit centred on target ``i`` (as :func:`reachable_targets` tests
    it): :data:`EDGE` (the working area's edge), :data:`DEBRIS`, :data:`NEIGHBOUR`
    (another target); :data:`RUN_IN` when it could sit there but no straight run-in is
    clear. Empty when none applies. ``clearance_um``: :func:`clearance_map` of
    ``occupancy``, when the caller asks about several targets."""
    x, y = np.asarray(targets, float).reshape(-1, 2)[i]
    need = robot_radius_um + margin_um
    x0, y0, x1, y1 = working_area_um
    out = []
    if not (x0 + need <= x <= x1 - need and y0 + need <= y <= y1 - need):
        out.append(EDGE)
    anywhere = (-math.inf, -math.inf, math.inf, math.inf)
    if not _sit_test([(x, y)], occupancy, robot_radius_um, anywhere, margin_um, 0.0, clearance_um)(0, x, y):
        out.append(DEBRIS)
    others = [p for j, p in enumerate(targets) if j != i]
    if others and float(np.min(np.hypot(*(np.asarray(others, float) - (x, y)).T))) < need + target_keepout_um:
        out.append(NEIGHBOUR)
    return out or [RUN_IN]


def _sit_test(
    targets: list[tuple[float, float]],
    occupancy: OccupancyGrid,
    robot_radius_um: float,
    working_area_um: tuple[float, float, float, float],
    margin_um: float,
    target_keepout_um: float,
    clearance_um: np.ndarray | None = None,
):
    """``clear_at(i, x, y)``: whether a robot centred at (x, y) µm is inside the working
    area, clear of debris by ``margin_um``, and clear of every target but ``i`` by
    ``target_keepout_um`` more. ``clearance_um``: :func:`clearance_map` of ``occupancy``
    (made here when not given)."""
    res = occupancy.resolution_um
    clearance = clearance_map(occupancy) if clearance_um is None else clearance_um
    x0, y0, x1, y1 = working_area_um
    need = robot_radius_um + margin_um
    pts = np.asarray(targets, float).reshape(-1, 2)

    def clear_at(i: int, x: float, y: float) -> bool:
        if not (x0 + need <= x <= x1 - need and y0 + need <= y <= y1 - need):
            return False
        r, c = occupancy.cell_of(x, y)
        if not (0 <= r < clearance.shape[0] and 0 <= c < clearance.shape[1]):
            return False
        if clearance[r, c] < need + res:  # cell-centre distance is within a cell of exact
            return False
        if i not in others_of:  # asked for many points round each target
            others_of[i] = np.delete(pts, i, axis=0)
        others = others_of[i]
        return not len(others) or np.min(np.hypot(*(others - (x, y)).T)) >= need + target_keepout_um

    others_of: dict[int, np.ndarray] = {}
    return clear_at


def clearance_map(occupancy: OccupancyGrid) -> np.ndarray:
    """Each cell's distance (µm) to the nearest blocked cell of ``occupancy``."""
    from scipy.ndimage import distance_transform_edt

    return distance_transform_edt(~occupancy.blocked.astype(bool)) * occupancy.resolution_um


def _run_in_clear(clear_at, i: int, x: float, y: float, th: float, run_in_um: float) -> bool:
    """Whether a robot's straight run-in heading ``th`` (rad) to (x, y) µm, ``run_in_um``
    long, passes ``clear_at`` all along (as densely as the planner checks it)."""
    return run_in_um <= 0 or all(
        clear_at(i, x - f * run_in_um * math.cos(th), y - f * run_in_um * math.sin(th))
        for f in np.linspace(0.125, 1.0, 8)
    )


def choose_swap(
    robots: dict[int, tuple[float, float, float]],
    targets: list[tuple[float, float]],
    candidates: list[int],
    min_separation_um: float,
    min_robots: int | None = None,
) -> list[SwapTask]:
    """The seed paper's demonstration: pair each robot with a target (nearest overall,
    one each, the chosen targets at least ``min_separation_um`` apart so robots can sit on
    all of them at once) and send every target to the next one's place, round the robots
    in order of angle about their centroid so routes cross as little as possible.

    With ``min_robots`` (≥ 2), a scene with fewer such targets than robots is swapped by
    as many robots as there are targets (those nearest them, at least ``min_robots``);
    the robots left over get no task. Without it every robot must have one."""
    from scipy.optimize import linear_sum_assignment

    ids = sorted(robots)
    need = len(ids) if min_robots is None else min(len(ids), max(2, min_robots))  # a lone robot: itself
    pool = list(candidates)
    while True:
        if len(pool) < need:
            at_least = "" if need == len(ids) else "at least "
            raise MissionError(
                f"need {at_least}{need} reachable targets {min_separation_um:.0f} µm apart "
                f"for {len(ids)} robots, found {len(pool)}"
            )
        cost = np.array([[math.dist(robots[k][:2], targets[c]) for c in pool] for k in ids])
        rows, cols = linear_sum_assignment(cost)
        chosen = [(cost[r, c], pool[c], ids[r]) for r, c in zip(rows, cols)]
        clash = _first_clash(chosen, targets, min_separation_um)
        if clash is None:
            break
        pool.remove(clash)
    picks = {k: c for _, c, k in chosen}
    ids = sorted(picks)  # every robot, or those nearest the targets when they are short
    centre = np.mean([targets[picks[k]] for k in ids], axis=0)
    ring = sorted(ids, key=lambda k: math.atan2(targets[picks[k]][1] - centre[1], targets[picks[k]][0] - centre[0]))
    tasks = []
    for n, k in enumerate(ring):
        nxt = ring[(n + 1) % len(ring)]
        tasks.append(SwapTask(k, picks[k], tuple(targets[picks[k]]), tuple(targets[picks[nxt]])))
    return tasks


def _first_clash(chosen, targets, min_sep: float):
    """The costlier target of the first pair closer than ``min_sep``, or None."""
    for i in range(len(chosen)):
        for j in range(i + 1, len(chosen)):
            if math.dist(targets[chosen[i][1]], targets[chosen[j][1]]) < min_sep:
                return max(chosen[i], chosen[j])[1]
    return None
