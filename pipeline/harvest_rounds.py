"""Harvesting in the field of view: targets to depots in rounds, one or several per trip.

The order comes from the seed paper's allocation (k-means clusters, CVRP trips from the
depots; :mod:`pipeline.allocation`), the robots acting as one vehicle of capacity
``n_robots × capacity``. With one target per robot (``capacity=1``, the daemon's harvest
today) a round is a swap-like mission (collect, transport, release; :mod:`pipeline.mission`)
whose drops are free *slots* near the round's depot, so the targets already delivered
there are never pushed. With several (:func:`next_trip`), each robot collects up to
``capacity`` targets of one CVRP trip in the order the route gives (its chamber holds
them), one collect stage per target, then all robots carry their cargo to one release
slot each and release it together (:func:`trip_stages`). Sample frame, µm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from oetdm.pipeline.allocation import allocate
from oetdm.pipeline.mission import MissionError, SwapTask
from oetdm.pipeline.scene import OccupancyGrid
from scipy.ndimage import distance_transform_edt
from scipy.optimize import linear_sum_assignment

Point = tuple[float, float]


@dataclass(frozen=True)
class HarvestItem:
    """One target to bring to depot ``depot`` (an index into the run's depots); ``trip``:
    the CVRP trip that carries it (the items of one trip travel together)."""

    target: int
    depot: int
    trip: int = 0


@dataclass(frozen=True)
class CargoTrip:
    """One robot's trip: collect ``targets`` in order (at ``picks``, µm), carry them all to
    ``drop`` near depot ``depot`` and release them there."""

    robot: int
    targets: tuple[int, ...]
    picks: tuple[Point, ...]
    depot: int
    drop: Point | None = None


def harvest_order(
    targets: list[tuple[float, float]],
    depots: list[tuple[float, float]],
    n_robots: int,
    area_size_um: tuple[float, float],
    seed: int = 0,
    capacity: int = 1,
    solution_limit: int | None = None,
) -> list[HarvestItem]:
    """Every target with its depot and trip, in the order the CVRP trips visit them (the
    robots act as one vehicle of capacity ``n_robots × capacity``; ``capacity=1``: one
    target each per trip). ``solution_limit`` bounds the CVRP's search in solutions
    instead of time, so the order does not depend on the machine's load."""
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"harvest: capacity must be a whole number of targets per robot, at least 1; got {capacity!r}")
    if n_robots < 1:
        raise ValueError(f"harvest: at least one robot is needed, got {n_robots}")
    if not targets:
        return []
    alloc = allocate(
        np.asarray(targets, float),
        np.asarray(depots, float),
        n_robots,
        area_size_um,
        capacity_per_robot=int(capacity),
        seed=seed,
        solution_limit=solution_limit,
    )
    return [
        HarvestItem(int(m), trip.depot, k)
        for k, trip in enumerate(alloc.trips)
        for c in trip.clusters
        for m in alloc.clusters[c].members
    ]


def next_trip(
    queue: list[HarvestItem],
    robots: dict[int, Point],
    targets: dict[int, Point],
    capacity: int,
    min_separation_um: float,
    seats: dict[int, Point] | None = None,
) -> list[CargoTrip]:
    """The robots' next trip: targets of the queue's first trip (same depot), in queue
    order, each robot up to ``capacity``. They are handed out in collect stages: in each,
    :func:`next_round` takes the first waiting targets robots can sit on all at once
    (pairwise ``min_separation_um`` apart), one per robot with room, and robots take them
    by least total distance from where they stand (after their last pick). ``seats``:
    where a robot's centre stops to collect each target (µm; default the target itself),
    the points that must lie apart and that distances are measured to. Targets that do
    not fit wait for a later trip. Robots with nothing to collect get no trip."""
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"harvest: capacity must be a whole number of targets per robot, at least 1; got {capacity!r}")
    if not queue or not robots:
        return []
    head = queue[0]
    waiting = [it for it in queue if it.trip == head.trip and it.depot == head.depot]
    at = {k: (float(p[0]), float(p[1])) for k, p in robots.items()}
    taken: dict[int, list[int]] = {k: [] for k in robots}
    while waiting:
        free = sorted(k for k in robots if len(taken[k]) < capacity)
        if not free:
            break
        sit = targets if seats is None else seats
        items = next_round(waiting, sit, len(free), min_separation_um)
        cost = np.array([[math.dist(at[k], sit[it.target]) for it in items] for k in free])
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols):
            k, tid = free[r], items[c].target
            taken[k].append(tid)
            at[k] = sit[tid]
        chosen = {items[c].target for c in cols}
        waiting = [it for it in waiting if it.target not in chosen]
    return [CargoTrip(k, tuple(ts), tuple(targets[t] for t in ts), head.depot) for k, ts in sorted(taken.items()) if ts]


def place_drops(trips: list[CargoTrip], slots: list[Point]) -> list[CargoTrip]:
    """Each trip's release point: a slot of its own (see :func:`depot_slots`), the robot
    whose last pick is farthest from the slots choosing first, the nearest to its last
    pick. Raises :class:`MissionError` when there are fewer slots than trips."""
    if len(slots) < len(trips):
        raise MissionError(f"harvest: {len(slots)} release points for {len(trips)} robots with cargo")
    left = list(slots)
    out: dict[int, CargoTrip] = {}
    for t in sorted(trips, key=lambda t: -min(math.dist(t.picks[-1], p) for p in slots)):
        best = min(left, key=lambda p: math.dist(p, t.picks[-1]))
        left.remove(best)
        out[t.robot] = CargoTrip(t.robot, t.targets, t.picks, t.depot, best)
    return [out[t.robot] for t in trips]


def trip_stages(trips: list[CargoTrip]) -> list[dict[int, tuple[int | None, Point]]]:
    """The stages of a trip, in order: per stage, robot -> ``(target, goal)``. Stage k
    collects every robot's k-th target (robots with fewer hold still, keeping their
    cargo); the last stage takes every robot to its drop (``target`` None), where it
    releases all it carries. Every trip needs its drop (:func:`place_drops`)."""
    missing = [t.robot for t in trips if t.drop is None]
    if missing:
        raise MissionError(f"harvest: robot(s) {missing} have no release point yet")
    stages: list[dict[int, tuple[int | None, Point]]] = [
        {t.robot: (t.targets[k], t.picks[k]) for t in trips if k < len(t.targets)}
        for k in range(max((len(t.targets) for t in trips), default=0))
    ]
    if trips:
        stages.append({t.robot: (None, t.drop) for t in trips if t.drop is not None})  # none is missing
    return stages


def next_round(
    queue: list[HarvestItem], targets: dict[int, tuple[float, float]], n_robots: int, min_separation_um: float
) -> list[HarvestItem]:
    """The first items of ``queue`` (in order) that robots can sit on all at once: at most
    ``n_robots``, their targets pairwise at least ``min_separation_um`` apart. The rest
    wait for a later round."""
    chosen: list[HarvestItem] = []
    for item in queue:
        if len(chosen) == n_robots:
            break
        p = targets[item.target]
        if all(math.dist(p, targets[c.target]) >= min_separation_um for c in chosen):
            chosen.append(item)
    return chosen


def depot_slots(
    depot_um: tuple[float, float],
    n: int,
    keep_clear: list[tuple[float, float, float]],
    occupancy: OccupancyGrid,
    area_um: tuple[float, float, float, float],
    robot_radius_um: float,
    min_separation_um: float,
    spacing_um: float | None = None,
    max_distance_um: float = 1500.0,
) -> list[tuple[float, float]]:
    """``n`` release points near a depot, nearest first, on a hexagonal lattice
    (``spacing_um``, default a robot radius and a quarter): a robot centred on one (plus
    a margin) is inside the working area and clear of debris, outside every disk
    ``(x, y, r)`` of ``keep_clear`` (targets already there, robots standing by), and the
    points are ``min_separation_um`` apart (the robots release all at once). Raises
    :class:`MissionError` when fewer fit."""
    res = occupancy.resolution_um
    clearance = distance_transform_edt(~occupancy.blocked.astype(bool)) * res
    spacing = spacing_um or 1.25 * robot_radius_um
    x0, y0, x1, y1 = area_um
    need = robot_radius_um + 5.0
    rings = int(max_distance_um // spacing) + 1
    lattice = [
        (depot_um[0] + spacing * (i + 0.5 * (j % 2)), depot_um[1] + spacing * j * math.sqrt(3) / 2)
        for j in range(-rings, rings + 1)
        for i in range(-rings, rings + 1)
    ]
    lattice.sort(key=lambda p: math.dist(p, depot_um))
    slots: list[tuple[float, float]] = []
    for p in lattice:
        if len(slots) == n or math.dist(p, depot_um) > max_distance_um:
            break
        if not (x0 + need <= p[0] <= x1 - need and y0 + need <= p[1] <= y1 - need):
            continue
        r, c = occupancy.cell_of(*p)
        if not (0 <= r < clearance.shape[0] and 0 <= c < clearance.shape[1]) or clearance[r, c] < need + res:
            continue
        if any(math.dist(p, (x, y)) < r for x, y, r in keep_clear):
            continue
        if any(math.dist(p, q) < min_separation_um for q in slots):
            continue
        slots.append(p)
    if len(slots) < n:
        raise MissionError(
            f"harvest: only {len(slots)} of {n} free release points within "
            f"{max_distance_um:.0f} µm of the depot at ({depot_um[0]:.0f}, {depot_um[1]:.0f}) µm"
        )
    return slots


def assign_round(
    robots: dict[int, tuple[float, float]], picks: dict[int, tuple[float, float]], drops: dict[int, tuple[float, float]]
) -> list[SwapTask]:
    """Robots to this round's targets (``picks``: target id -> point) by least total
    distance, one each; ``drops``: target id -> its release point. Robots left over wait."""
    rids, tids = sorted(robots), sorted(picks)
    if not tids:
        return []
    cost = np.array([[math.dist(robots[k], picks[t]) for t in tids] for k in rids])
    rows, cols = linear_sum_assignment(cost)
    return [SwapTask(rids[r], tids[c], picks[tids[c]], drops[tids[c]]) for r, c in zip(rows, cols)]


def follow_targets(
    known: dict[int, tuple[float, float]], seen: list[tuple[float, float]], within_um: float = 250.0
) -> tuple[dict[int, tuple[float, float]], set[int]]:
    """Known targets matched to the ones seen now, one to one by least total distance
    (a robot passing close by can push a target a robot's width). Returns every known
    target's position (one with no match within ``within_um`` keeps its last: it may be
    hidden) and the ids that were matched."""
    ids = sorted(known)
    out = dict(known)
    matched: set[int] = set()
    if not ids or not seen:
        return out, matched
    cost = np.array([[math.dist(known[i], q) for q in seen] for i in ids])
    rows, cols = linear_sum_assignment(np.minimum(cost, 10 * within_um))
    for r, c in zip(rows, cols):
        if cost[r, c] <= within_um:
            out[ids[r]] = (float(seen[c][0]), float(seen[c][1]))
            matched.add(ids[r])
    return out, matched


def find_on_the_way(
    pick: tuple[float, float], drop: tuple[float, float], seen: list[tuple[float, float]], within_um: float = 250.0
) -> tuple[float, float] | None:
    """A target that slipped out on the way from ``pick`` to ``drop``: the seen point
    nearest the straight line between them, if within ``within_um`` of it (µm)."""
    p, q = np.asarray(pick, float), np.asarray(drop, float)
    d = q - p
    best, best_dist = None, within_um
    for point in seen:
        x = np.asarray(point, float)
        f = 0.0 if not d.any() else float(np.clip(np.dot(x - p, d) / np.dot(d, d), 0.0, 1.0))
        dist = float(np.hypot(*(x - (p + f * d))))
        if dist <= best_dist:
            best, best_dist = (float(x[0]), float(x[1])), dist
    return best


def targets_near(
    targets: dict[int, tuple[float, float]], points: list[tuple[float, float]], within_um: float = 25.0
) -> list[int]:
    """The id of the target nearest each point (µm), for targets chosen by where they are
    rather than by a detection's ids. Raises :class:`MissionError` naming the point when no
    target lies within ``within_um`` of it, or when two points pick the same target."""
    chosen: list[int] = []
    for x, y in points:
        if not targets:
            raise MissionError(f"harvest: no target in view to pick at ({x:.0f}, {y:.0f}) µm")
        best = min(targets, key=lambda i: math.dist(targets[i], (x, y)))
        gap = math.dist(targets[best], (x, y))
        if gap > within_um:
            raise MissionError(
                f"harvest: no target within {within_um:g} µm of ({x:.0f}, {y:.0f}) µm "
                f"(the nearest is {gap:.0f} µm away)"
            )
        if best in chosen:
            raise MissionError(f"harvest: ({x:.0f}, {y:.0f}) µm picks target {best} a second time")
        chosen.append(best)
    return chosen
