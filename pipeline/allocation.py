"""Task allocation for harvesting (seed paper II-D; DESIGN §4.3), sample frame µm.

The m robots act as one vehicle of capacity ``Q_s = sum(Q_i)`` because light reaches
only the working area ``A_w``. Targets are grouped by k-means into clusters whose bounding
box fits in the working-area rectangle, split recursively (k-means, k = 2) until each
holds at most ``Q_s``; a CVRP over cluster centroids and one or more depots (OR-Tools)
orders the clusters into trips; inside a cluster robots take their nearest targets in
rounds without sharing one (linear assignment); robots without a target get Poisson-disk
goals clear of obstacles and of each other inside the working area. The paper's
demonstration (pair robots with spheres, swap the spheres) is
:func:`pipeline.mission.choose_swap`; harvesting on the rig, round by round, is
:mod:`pipeline.harvest_rounds`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

DEFAULT_CAPACITY = 8


@dataclass(frozen=True)
class Cluster:
    """Targets (indices into the target array) and their centroid (µm)."""

    members: tuple[int, ...]
    centroid: tuple[float, float]


@dataclass(frozen=True)
class Trip:
    """One tour of the robot group: leave ``depot``, harvest ``clusters`` in order, return."""

    depot: int
    clusters: tuple[int, ...]
    load: int


@dataclass
class Allocation:
    """Clusters, the CVRP trips over them and the total Euclidean tour length (µm)."""

    clusters: list[Cluster]
    trips: list[Trip]
    distance_um: float
    seconds: float = 0.0
    extras: dict = field(default_factory=dict)


def fits(points: np.ndarray, area_size: tuple[float, float]) -> bool:
    """Whether the bounding box of ``points`` fits in a ``(width, height)`` rectangle."""
    if len(points) <= 1:
        return True
    span = points.max(axis=0) - points.min(axis=0)
    return bool(span[0] <= area_size[0] and span[1] <= area_size[1])


def cluster_targets(targets: np.ndarray, capacity: int, area_size: tuple[float, float], seed: int = 0) -> list[Cluster]:
    """K-means clusters of at most ``capacity`` targets whose box fits ``area_size`` (µm)."""
    pts = np.asarray(targets, float).reshape(-1, 2)
    if len(pts) == 0:
        return []
    if capacity < 1:
        raise ValueError("capacity must be >= 1")
    k0 = max(1, math.ceil(len(pts) / capacity))
    out: list[Cluster] = []
    for members in _kmeans_split(pts, np.arange(len(pts)), min(k0, len(pts)), seed):
        out += _split_until_ok(pts, members, capacity, area_size, seed)
    return out


def _kmeans_split(pts: np.ndarray, idx: np.ndarray, k: int, seed: int) -> list[np.ndarray]:
    if k <= 1 or len(idx) <= 1:
        return [idx]
    from sklearn.cluster import KMeans  # here, not at import: scikit-learn takes about 1 s to load

    labels = KMeans(n_clusters=k, n_init=3, random_state=seed).fit_predict(pts[idx])
    groups = [idx[labels == c] for c in range(k)]
    groups = [g for g in groups if len(g)]
    if len(groups) == 1:  # coincident points: split by position
        return [idx[: len(idx) // 2], idx[len(idx) // 2 :]]
    return groups


def _split_until_ok(pts, idx, capacity, area_size, seed) -> list[Cluster]:
    if len(idx) <= capacity and fits(pts[idx], area_size):
        c = pts[idx].mean(axis=0)
        return [Cluster(tuple(int(i) for i in idx), (float(c[0]), float(c[1])))]
    out: list[Cluster] = []
    for part in _kmeans_split(pts, idx, 2, seed):
        out += _split_until_ok(pts, part, capacity, area_size, seed)
    return out


def solve_cvrp(
    clusters: list[Cluster],
    depots: np.ndarray,
    capacity: int,
    time_limit_s: float = 1.0,
    solution_limit: int | None = None,
) -> tuple[list[Trip], float]:
    """Order the clusters into trips of load <= ``capacity`` from and to the depots.

    OR-Tools routing with one vehicle per possible trip at each depot (unused ones cost
    nothing), Euclidean arc costs in µm. First solution: ``SAVINGS`` (Clarke-Wright) —
    the classic construction for capacitated routing from depots, it merges trips while
    the load allows and so starts from few, well-filled tours, which cheapest-arc
    greedy does not; then guided local search until the time limit, or, with
    ``solution_limit``, until that many solutions were found: a budget in work, so the
    trips do not depend on the machine's load (``time_limit_s`` then only guards).
    """
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    depots = np.asarray(depots, float).reshape(-1, 2)
    if not clusters:
        return [], 0.0
    n_d = len(depots)
    nodes = np.vstack([depots, np.array([c.centroid for c in clusters])])
    demand = [0] * n_d + [len(c.members) for c in clusters]
    if max(demand) > capacity:
        raise ValueError("a cluster exceeds the vehicle capacity")
    per_depot = len(clusters)  # enough trips even if every cluster rides alone
    starts = [d for d in range(n_d) for _ in range(per_depot)]
    manager = pywrapcp.RoutingIndexManager(len(nodes), len(starts), starts, starts)
    routing = pywrapcp.RoutingModel(manager)
    dist = np.rint(np.hypot(*(nodes[:, None, :] - nodes[None, :, :]).transpose(2, 0, 1)) * 10).astype(np.int64)

    def arc(i: int, j: int) -> int:
        return int(dist[manager.IndexToNode(i), manager.IndexToNode(j)])

    cb = routing.RegisterTransitCallback(arc)
    routing.SetArcCostEvaluatorOfAllVehicles(cb)
    dcb = routing.RegisterUnaryTransitCallback(lambda i: demand[manager.IndexToNode(i)])
    routing.AddDimensionWithVehicleCapacity(dcb, 0, [capacity] * len(starts), True, "load")
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.SAVINGS
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    if solution_limit is not None:
        if solution_limit < 1:
            raise ValueError(f"solution_limit must be at least 1, got {solution_limit}")
        params.solution_limit = int(solution_limit)
        params.time_limit.FromSeconds(max(60, int(math.ceil(time_limit_s))))
    else:
        params.time_limit.FromMilliseconds(max(1, int(time_limit_s * 1000)))
    sol = routing.SolveWithParameters(params)
    if sol is None:
        raise RuntimeError("CVRP solver found no solution")
    trips: list[Trip] = []
    total = 0.0
    for v in range(len(starts)):
        i = routing.Start(v)
        seq: list[int] = []
        prev = manager.IndexToNode(i)
        length = 0.0
        i = sol.Value(routing.NextVar(i))
        while not routing.IsEnd(i):
            node = manager.IndexToNode(i)
            seq.append(node - n_d)
            length += math.dist(nodes[prev], nodes[node])
            prev = node
            i = sol.Value(routing.NextVar(i))
        if seq:
            length += math.dist(nodes[prev], nodes[starts[v]])
            trips.append(Trip(starts[v], tuple(seq), sum(len(clusters[c].members) for c in seq)))
            total += length
    return trips, total


def allocate(
    targets: np.ndarray,
    depots: np.ndarray,
    n_robots: int,
    area_size: tuple[float, float],
    capacity_per_robot: int = DEFAULT_CAPACITY,
    time_limit_s: float = 1.0,
    seed: int = 0,
    solution_limit: int | None = None,
) -> Allocation:
    """Clusters and CVRP trips for ``n_robots`` acting as one vehicle (µm); k-means seeded
    by ``seed``, the CVRP bounded by ``time_limit_s`` or by ``solution_limit`` solutions."""
    import time

    if capacity_per_robot < 1:
        raise ValueError(f"capacity per robot must be at least 1, got {capacity_per_robot}")
    t = time.perf_counter()
    q_s = capacity_per_robot * n_robots
    clusters = cluster_targets(targets, q_s, area_size, seed)
    trips, dist = solve_cvrp(clusters, depots, q_s, time_limit_s, solution_limit)
    return Allocation(clusters, trips, dist, time.perf_counter() - t)


def assign_in_cluster(
    robots: np.ndarray, targets: np.ndarray, capacity_per_robot: int | list[int] = DEFAULT_CAPACITY
) -> list[list[int]]:
    """Per robot, the ordered targets it collects: in rounds each robot takes its nearest
    remaining target (no two the same; linear assignment on Euclidean distance), moving
    on from there, until targets run out or robots are full. ``capacity_per_robot``: one
    number for all, or each robot's room left (targets already in its chamber count)."""
    pos = np.asarray(robots, float).reshape(-1, 2).copy()
    tg = np.asarray(targets, float).reshape(-1, 2)
    room = (
        [int(c) for c in capacity_per_robot]
        if isinstance(capacity_per_robot, Iterable)
        else [int(capacity_per_robot)] * len(pos)
    )
    if len(room) != len(pos):
        raise ValueError(f"{len(room)} capacities for {len(pos)} robots")
    left = list(range(len(tg)))
    plan: list[list[int]] = [[] for _ in range(len(pos))]
    while left:
        active = [r for r in range(len(pos)) if len(plan[r]) < room[r]]
        if not active:
            break
        cost = np.hypot(*(pos[active][:, None, :] - tg[left][None, :, :]).transpose(2, 0, 1))
        rows, cols = linear_sum_assignment(cost)
        taken = []
        for r, c in zip(rows, cols):
            robot, target = active[r], left[c]
            plan[robot].append(target)
            pos[robot] = tg[target]
            taken.append(target)
        left = [k for k in left if k not in taken]
    return plan


def poisson_disk_goals(
    n: int,
    working_area: tuple[float, float, float, float],
    radius: float,
    blocked: np.ndarray | None = None,
    resolution_um: float = 1.0,
    occupied: np.ndarray | None = None,
    seed: int = 0,
    max_tries: int = 3000,
) -> np.ndarray:
    """``n`` robot centres (µm) by Poisson-disk dart throwing: each disk of ``radius``
    inside the working area, clear of the blocked cells, at least ``2 * radius`` from
    the others and from the ``occupied`` centres. Raises RuntimeError when it cannot."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = working_area
    if x1 - x0 < 2 * radius or y1 - y0 < 2 * radius:
        raise RuntimeError("working area smaller than a robot")
    clear = None
    if blocked is not None and np.asarray(blocked).any():
        clear = ndimage.distance_transform_edt(~np.asarray(blocked, bool)) * resolution_um
    taken = [tuple(p) for p in np.asarray(occupied if occupied is not None else [], float).reshape(-1, 2)]
    out: list[tuple[float, float]] = []
    for _ in range(max_tries):
        if len(out) == n:
            break
        p = (rng.uniform(x0 + radius, x1 - radius), rng.uniform(y0 + radius, y1 - radius))
        if any(math.dist(p, q) < 2 * radius for q in taken + out):
            continue
        if clear is not None:
            i, j = int(p[1] // resolution_um), int(p[0] // resolution_um)
            if not (0 <= i < clear.shape[0] and 0 <= j < clear.shape[1]):
                continue
            # centre-to-centre distance minus the half diagonal bounds the distance to squares
            if clear[i, j] - resolution_um * math.sqrt(2.0) < radius:
                continue
        out.append(p)
    if len(out) < n:
        raise RuntimeError(f"placed only {len(out)} of {n} goals")
    return np.array(out, float).reshape(-1, 2)
