"""Priority-Based Search (PBS) over the SIPP kernel, for the few robots of this rig.

PBS (Ma, Harabor, Stuckey, Li, Koenig 2019) searches the space of *priority orderings*
instead of fixing one: the root plans every robot alone; a node whose paths still collide
is split on its earliest collision between robots a and b into a child with a above b and
one with b above a. A child re-plans the lower robot and, in topological order, every
robot below it whose path now collides with one above it, each against exactly the
robots above it (in continuous time, :func:`.prioritized._plan_one`). Depth-first; the
child that agrees with :func:`.prioritized.conflict_order` (a robot whose goal lies on
the other's way goes below it) is generated and searched first, the other only when
that subtree fails (a child whose lower robot is walled in by a goal held forever costs
a search of the whole map, so children are generated lazily). It finds orders that the AA-SIPP(m) re-planning rule never tries,
and keeps robots that do not interact unordered, which lowers the sum of costs.

Limited by work only: ``PlannerOptions.pbs_nodes`` high-level nodes, its share of the
expansions and a smaller cap per search (``pbs_search_expansions``); the caller falls
back to prioritised planning when it returns None. Once a solution is found, the search
goes on as branch and bound (a node costing at least the best solution is cut) within
``pbs_improve_expansions``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.conflicts import first_contact
from oetdm.pipeline.planning.intervals import INF
from oetdm.pipeline.planning.prioritized import MapCache, _plan_one, conflict_order
from oetdm.pipeline.planning.records import AgentSpec
from oetdm.pipeline.planning.reservations import PAIR_MARGIN
from oetdm.pipeline.planning.sipp import FOUND

K = TypeVar("K")


@dataclass
class _Node:
    above: frozenset[tuple[str, str]]  # (higher, lower) pairs
    paths: dict[str, np.ndarray]
    cost: float


@dataclass
class PBSStats:
    """What the high-level search did: nodes generated, and whether it finished."""

    nodes: int = 0
    solved: bool = False


def _higher(above: frozenset[tuple[str, str]], ids: list[str]) -> dict[str, set[str]]:
    """Transitive closure: the robots above each robot."""
    direct: dict[str, set[str]] = {i: set() for i in ids}
    for hi, lo in above:
        direct[lo].add(hi)
    return reach(direct)


def reach(graph: Mapping[K, Iterable[K]]) -> dict[K, set[K]]:
    """Every node's set of nodes reachable from it along ``graph``'s edges (node -> its
    successors), itself only when it lies on a cycle."""
    out: dict[K, set[K]] = {}
    for node in graph:
        seen: set[K] = set()
        todo = list(graph[node])
        while todo:
            x = todo.pop()
            if x not in seen:
                seen.add(x)
                todo += graph[x]
        out[node] = seen
    return out


def _collides(a: AgentSpec, pa: np.ndarray, b: AgentSpec, pb: np.ndarray) -> float | None:
    return first_contact(pa, pb, a.radius + b.radius + 0.5 * PAIR_MARGIN)


def _earliest_collision(
    agents: dict[str, AgentSpec], paths: dict[str, np.ndarray], rank: dict[str, int]
) -> tuple[str, str] | None:
    best: tuple[float, int, int, str, str] | None = None
    ids = sorted(paths, key=rank.__getitem__)
    for x in range(len(ids)):
        for y in range(x + 1, len(ids)):
            a, b = ids[x], ids[y]
            t = _collides(agents[a], paths[a], agents[b], paths[b])
            if t is not None:
                key = (t, rank[a], rank[b], a, b)
                if best is None or key < best:
                    best = key
    return None if best is None else (best[3], best[4])


def _update(
    cache: MapCache,
    agents: dict[str, AgentSpec],
    paths: dict[str, np.ndarray],
    above: frozenset[tuple[str, str]],
    moved: str,
    static: list[AgentSpec],
    budget: Budget,
    bound: float = INF,
) -> dict[str, np.ndarray] | None:
    """Re-plan ``moved`` and the robots below it that collide with a robot above them.

    ``bound``: only a node cheaper than this sum of costs is wanted; as re-planning never
    makes a robot arrive earlier, each search may stop once its robot cannot arrive by
    ``bound`` minus the others' arrivals (None then, as for a robot that cannot be planned).
    """
    ids = list(paths)
    higher = _higher(above, ids)
    below = [k for k in ids if k == moved or moved in higher[k]]
    below.sort(key=lambda k: (len(higher[k]), k))  # topological: fewer above first
    new = dict(paths)
    for k in below:
        if k != moved and not any(_collides(agents[k], new[k], agents[j], new[j]) is not None for j in higher[k]):
            continue
        planned = [(agents[j], new[j]) for j in sorted(higher[k])]
        cap = bound - (_cost(new) - float(new[k][-1, 0])) - 1e-9
        status, pts, _ = _plan_one(cache, agents[k], planned, static, budget, max_arrival=cap)
        if status != FOUND:
            return None
        new[k] = pts
    return new


def _cost(paths: dict[str, np.ndarray]) -> float:
    return float(sum(p[-1, 0] for p in paths.values()))


def plan_pbs(
    cache: MapCache, budget: Budget, failed: dict[str, str], stats: PBSStats | None = None, bound: float = float("inf")
) -> dict[str, np.ndarray] | None:
    """Collision-free paths for every robot not in ``failed`` (they rest at their starts),
    or None when PBS runs out of nodes or budget, cannot plan a robot at the root, or finds
    nothing cheaper than ``bound`` (sum of costs of an answer already known: nodes at
    least that costly are cut from the start)."""
    stats = stats if stats is not None else PBSStats()
    opts = cache.options
    agents = {a.id: a for a in cache.problem.agents if a.id not in failed}
    static = [a for a in cache.problem.agents if a.id in failed]
    order = np.random.default_rng(opts.seed).permutation(len(agents))
    rank = {aid: int(order[k]) for k, aid in enumerate(sorted(agents))}
    root: dict[str, np.ndarray] = {}
    for aid in sorted(agents, key=rank.__getitem__):
        if static:
            status, found, _ = _plan_one(cache, agents[aid], [], static, budget)
            pts = found if status == FOUND else None
        else:
            pts = cache.static_path(agents[aid], budget)
        if pts is None:
            return None
        root[aid] = pts
    preferred = {aid: k for k, aid in enumerate(conflict_order(cache, list(agents.values()), budget))}
    # entries: a node to expand, or a child still to generate (parent, higher, lower)
    stack: list = [_Node(frozenset(), root, _cost(root))]
    stats.nodes = 1
    best: _Node | None = None
    best_cost = bound
    work = budget
    if bound < float("inf"):  # an answer is known: only improve it, on a small budget
        work = budget.sub(opts.pbs_improve_expansions, opts.pbs_improve_search)
    while stack and not work.stop():
        entry = stack.pop()
        if isinstance(entry, tuple):
            parent, hi, lo = entry
            if stats.nodes >= opts.pbs_nodes or parent.cost >= best_cost - 1e-9:
                continue  # children cost at least their parent
            stats.nodes += 1
            above = parent.above | {(hi, lo)}
            paths = _update(cache, agents, parent.paths, above, lo, static, work, best_cost)
            if paths is not None:
                stack.append(_Node(above, paths, _cost(paths)))
            continue
        if entry.cost >= best_cost - 1e-9:
            continue
        pair = _earliest_collision(agents, entry.paths, rank)
        if pair is None:
            stats.solved = True
            best, best_cost = entry, entry.cost
            if work is budget:  # the first solution: improve it, as above
                work = budget.sub(opts.pbs_improve_expansions, opts.pbs_improve_search)
            continue
        a, b = pair if preferred[pair[0]] <= preferred[pair[1]] else pair[::-1]
        higher = _higher(entry.above, list(agents))
        for hi, lo in ((b, a), (a, b)):  # the preferred child is generated first
            if lo not in higher[hi]:  # else the order would make a cycle
                stack.append((entry, hi, lo))
    if work is not budget:
        budget.settle(work)
    return None if best is None else best.paths
