"""Step aside and come back: prioritised planning over *legs*, for instances where a robot
must leave its start (or stay off its goal) for a while so that another can pass.

Prioritised planning (and PBS above it) gives each robot one path from its start to its
goal, held there forever. Where robot B's start and goal both lie on A's way (B must leave
first and arrive last), or where two robots swap ends through one lane, no priority order
works: the robot that goes first blocks the other for good. This layer splits such robots
into two legs: start → a parking spot off the others' ways (found on the configuration-space
grid), then spot → goal. Legs are ordered by the precedences their static paths imply
(a leg whose start lies on another's path goes before it, one whose goal lies on another's
path goes after it; a robot's first leg before its second), and planned one after another
with the same SIPP kernel: a robot whose first leg is planned is held at its spot forever
for the legs planned before its second leg, which then leaves the spot no earlier than the
first arrived. Each robot's answer is one continuous path (its legs joined), checked like
any other by :mod:`pipeline.checker`.

Which robots to split: all sets of up to ``max_parkers`` robots, tried in order of the
precedence cycles left after splitting (fewest first), then the number of robots split,
then the detour; within a split set, the AA-SIPP(m) re-planning rule (a failing leg moves
to the front, a second leg only as far as just behind its first) for a few rounds.
Deterministic, and limited by work only (the budget it is given; the wall clock only as
the outer guard).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import cv2
import numpy as np
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.pbs import reach
from oetdm.pipeline.planning.prioritized import MapCache, _near_polyline, _plan_one, _search
from oetdm.pipeline.planning.records import AgentSpec
from oetdm.pipeline.planning.reservations import build_table
from oetdm.pipeline.planning.sipp import FOUND

#: A spot's cost for each other robot's static path it touches, times r + r' (cells).
TOUCH_COST = 4.0

Leg = tuple[str, int]  # (robot id, 0 = the whole way, 1 = start -> spot, 2 = spot -> goal)


def plan_step_aside(
    cache: MapCache,
    budget: Budget,
    failed: dict[str, str],
    max_parkers: int = 3,
    max_runs: int = 8,
    set_rounds: int = 3,
) -> dict[str, np.ndarray] | None:
    """Paths for every robot not in ``failed`` (they rest at their starts), some of them
    stepping aside to a parking spot and coming back, or None when no tried split works
    within the budget."""
    agents = {a.id: a for a in cache.problem.agents if a.id not in failed}
    static = [a for a in cache.problem.agents if a.id in failed]
    if len(agents) < 2:
        return None
    paths = {}
    for aid, a in agents.items():
        pts = cache.static_path(a, budget)
        if pts is None:
            return None
        paths[aid] = pts
    spots: dict[str, tuple[float, float]] = {}
    legs: dict[Leg, AgentSpec] = {(aid, 0): a for aid, a in agents.items()}
    leg_paths: dict[Leg, np.ndarray] = {(aid, 0): paths[aid] for aid in agents}
    detour: dict[str, float] = {}
    for aid, a in agents.items():
        taken = [(spots[k], agents[k].radius) for k in spots]
        found = _parking_spot(cache, a, [agents[k] for k in agents if k != aid], paths, taken)
        if found is None:
            continue
        spot, extra = found
        one = AgentSpec(aid, a.start, spot, a.radius, a.start_interval)
        two = AgentSpec(aid, spot, a.goal, a.radius)
        p1, p2 = _static(cache, one, budget), _static(cache, two, budget)
        if p1 is None or p2 is None:
            continue
        spots[aid], detour[aid] = spot, extra
        legs[(aid, 1)], legs[(aid, 2)] = one, two
        leg_paths[(aid, 1)], leg_paths[(aid, 2)] = p1, p2
    if budget.stop():
        return None
    views = {leg: cache.for_leg(spec) for leg, spec in legs.items() if leg[1] != 0}
    length = {leg: float(p[-1, 0]) for leg, p in leg_paths.items()}

    def order_for(split: frozenset[str]) -> list[Leg]:
        chosen = _legs_of(agents, split)
        return _leg_order(chosen, _precedences(chosen, legs, leg_paths), length)

    tried: set[tuple[frozenset[str], tuple[Leg, ...]]] = set()

    def attempt(split: frozenset[str], order: list[Leg], rounds: int, grow: bool):
        """Runs from ``order``: a failing leg is promoted, or (``grow``) a failing robot
        not yet split is split; (paths or None, the last split)."""
        for _ in range(rounds):
            if budget.stop() or (split, tuple(order)) in tried:
                return None, split
            tried.add((split, tuple(order)))
            done, failing = _run_legs(cache, views, agents, legs, order, static, budget)
            if failing is None:
                return done, split
            if grow and failing[1] == 0 and failing[0] in spots and len(split) < max_parkers:
                split = split | {failing[0]}  # the robot that fails steps aside from now on
                order = order_for(split)
            else:
                order = _promote(order, failing)
        return None, split

    # first: split the robots that fail, one at a time
    done, _ = attempt(frozenset(), order_for(frozenset()), max_runs, True)
    if done is not None:
        return done
    # then: every set of up to max_parkers robots, fewest precedence cycles left first
    sets = []
    for size in range(1, min(max_parkers, len(spots)) + 1):
        for split in itertools.combinations(sorted(spots), size):
            chosen = _legs_of(agents, set(split))
            cyclic = _cyclic_edges(_precedences(chosen, legs, leg_paths))
            sets.append((cyclic, size, sum(detour[k] for k in split), split))
    for *_, split in sorted(sets):
        done, _ = attempt(frozenset(split), order_for(frozenset(split)), set_rounds, False)
        if done is not None or budget.stop():
            return done
    return None


def _legs_of(agents: dict[str, AgentSpec], split: frozenset[str] | set[str]) -> list[Leg]:
    out: list[Leg] = []
    for aid in agents:
        out += [(aid, 1), (aid, 2)] if aid in split else [(aid, 0)]
    return out


def _precedences(
    chosen: list[Leg], legs: dict[Leg, AgentSpec], leg_paths: dict[Leg, np.ndarray]
) -> dict[Leg, set[Leg]]:
    """For each leg, the legs that should be planned (go) before it.

    A leg whose start lies on another robot's leg path goes before that leg; one whose goal
    lies on it goes after it (spots are chosen off the others' paths and add no rule); a
    robot's first leg precedes its second.
    """
    before: dict[Leg, set[Leg]] = {leg: set() for leg in chosen}
    for a in chosen:
        if a[1] == 2:
            before[a].add((a[0], 1))
        sa = legs[a]
        for b in chosen:
            if a[0] == b[0]:
                continue
            rr = sa.radius + legs[b].radius
            pb = leg_paths[b]
            if a[1] in (0, 1) and _near_polyline(sa.start, pb, rr):
                before[b].add(a)
            if a[1] in (0, 2) and _near_polyline(sa.goal, pb, rr):
                before[a].add(b)
    return before


def _cyclic_edges(before: dict[Leg, set[Leg]]) -> int:
    """Precedences that lie on a cycle (both ends in one strongly connected component)."""
    after = reach(before)
    return sum(1 for a in before for b in before[a] if a in after[b])


def _leg_order(chosen: list[Leg], before: dict[Leg, set[Leg]], length: dict[Leg, float]) -> list[Leg]:
    """Topological order, cycles broken by the fewest unmet precedences (ties: the longest
    leg first); a second leg never before its first."""
    remaining = sorted(chosen, key=lambda leg: (-length[leg], leg))
    placed: set[Leg] = set()
    order: list[Leg] = []
    while remaining:

        def unmet(leg: Leg) -> float:
            if leg[1] == 2 and (leg[0], 1) not in placed:
                return math.inf
            return len(before[leg] - placed)

        pick = min(remaining, key=unmet)
        order.append(pick)
        placed.add(pick)
        remaining.remove(pick)
    return order


def _promote(order: list[Leg], failing: Leg) -> list[Leg]:
    """The re-planning rule on legs: the failing leg to the front, a second leg just
    behind its first."""
    rest = [leg for leg in order if leg != failing]
    if failing[1] != 2:
        return [failing] + rest
    k = rest.index((failing[0], 1))
    return rest[: k + 1] + [failing] + rest[k + 1 :]


def _run_legs(
    cache: MapCache,
    views: dict[Leg, MapCache],
    agents: dict[str, AgentSpec],
    legs: dict[Leg, AgentSpec],
    order: list[Leg],
    static: list[AgentSpec],
    budget: Budget,
) -> tuple[dict[str, np.ndarray], Leg | None]:
    """Plan the legs in ``order``; (paths, None) when all are found, else (paths so far,
    the failing leg)."""
    paths: dict[str, np.ndarray] = {}
    for leg in order:
        aid, k = leg
        spec = legs[leg]
        if k == 2:
            spec = replace(spec, start_interval=(float(paths[aid][-1, 0]), math.inf))
        planned = [(agents[j], p) for j, p in paths.items() if j != aid]
        status, pts, _ = _plan_one(views.get(leg, cache), spec, planned, static, budget)
        if status != FOUND:
            return paths, leg
        paths[aid] = np.vstack([paths[aid], pts[1:]]) if k == 2 else pts
    return paths, None


def _static(cache: MapCache, leg: AgentSpec, budget: Budget) -> np.ndarray | None:
    """A leg's path ignoring the other robots (None if there is none or the work ran out)."""
    view = cache.for_leg(leg)
    empty = build_table([], cache.problem.blocked.shape, cache.options.bucket_size)
    status, pts, _ = _search(view, leg, cache.free(leg.radius), empty, budget)
    return pts if status == FOUND else None


def _parking_spot(
    cache: MapCache,
    me: AgentSpec,
    others: list[AgentSpec],
    paths: dict[str, np.ndarray],
    taken: list[tuple[tuple[float, float], float]],
) -> tuple[tuple[float, float], float] | None:
    """A free cell centre for ``me`` to wait at, and its way start → spot → goal (cells,
    8-connected on the free cells): clear of the others' starts and goals and of the spots
    ``taken`` (centre, radius), the shortest way plus ``TOUCH_COST`` × (r + r') for every
    other robot's static path it touches."""
    free = cache.free(me.radius).astype(bool)
    h, w = free.shape
    to_goal = cache.hfield(me).reshape(h, w) / cache.options.heuristic_weight
    from_start = cache.for_leg(me)._goal_field(AgentSpec(me.id, me.goal, me.start, me.radius)).reshape(h, w)
    ok = free & np.isfinite(to_goal) & np.isfinite(from_start)
    yy, xx = np.mgrid[0:h, 0:w]
    xs, ys = xx + 0.5, yy + 0.5
    touches = np.zeros((h, w), np.float64)
    for o in others:
        rr = me.radius + o.radius + 1.0
        for px, py in (o.start, o.goal):
            ok &= np.hypot(xs - px, ys - py) >= rr
        mask = np.full((h, w), 255, np.uint8)
        pts = paths[o.id]
        poly = np.round(pts[:, 1:3] - 0.5).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [poly], False, 0, 1)
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        touches += (dist < rr) * (me.radius + o.radius)
    for (px, py), r in taken:
        ok &= np.hypot(xs - px, ys - py) >= me.radius + r + 1.0
    if not ok.any():
        return None
    extra = from_start + to_goal  # the way through the spot
    key = np.where(ok, touches * TOUCH_COST + extra, np.inf)
    k = int(np.argmin(key))
    i, j = divmod(k, w)
    return (j + 0.5, i + 0.5), float(extra[i, j])
