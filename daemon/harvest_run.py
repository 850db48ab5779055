"""The ``harvest`` task on a rig: bring the targets in view to depots, round by round.

The order is the seed paper's allocation (clusters and CVRP trips from the depots); each
round every robot collects at most one target and releases it at a free point near the
round's depot (:mod:`pipeline.harvest_rounds`), planned, checked and executed exactly
as a swap's stages are (collect, transport, release), closed loop included. Between
rounds the rig looks again: robots are caught where they stand and targets that drifted
are followed.

With ``capacity`` above 1 a robot collects several targets in one *trip* (its chamber
holds them): the CVRP's vehicle has ``robots × capacity`` room, :func:`next_trip` hands
each robot up to ``capacity`` targets of one CVRP trip in the route's order, and the trip
runs as one collect stage per pick (a robot with cargo collects its next target with the
others riding in its chamber; a robot with no pick at that stage stands still), the rig
looking again after each, then one transport of every robot to its own release point
near the depot, and one release of everything each carries. The cargo watch covers
every carried target, in the trip's collects as in its transport.

A target no robot can sit centred on (another target, debris or the working area's edge
a few µm too near) is collected from a *sit* up to :attr:`Stages.max_sit_offset_um` off
its centre, the run-in heading at it so it ends ahead of the robot's centre in the
chamber (``SwapTask.sit_offset_um``); a target left out because other targets lie too
near is looked at again after every round or trip, and booked skipped only if it never
becomes reachable.
"""

from __future__ import annotations

import math
import time
from functools import partial

import structlog
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run_log import NotDelivered, Planned, Replanned, RoundsDone, Scored, Skipped, TripPlanned
from oetdm.daemon.stages import Stages, _match_robots, _match_robots_px, _to_segment, _unclaimed
from oetdm.daemon.state import State
from oetdm.pipeline.harvest_rounds import (
    CargoTrip,
    HarvestItem,
    assign_round,
    depot_slots,
    find_on_the_way,
    follow_targets,
    harvest_order,
    next_round,
    next_trip,
    place_drops,
    targets_near,
)
from oetdm.pipeline.mission import (
    DEBRIS,
    EDGE,
    NEIGHBOUR,
    RUN_IN,
    MissionError,
    NoRunIn,
    SwapTask,
    clearance_map,
    sit_problems,
)
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid, Scene

log = structlog.get_logger(__name__)

#: trip numbers of the targets freed mid-run (apart from the CVRP's 0, 1, … and retries' -1, -2, …)
_FREED_TRIPS = 1_000_000

#: how each reason :func:`sit_problems` gives reads in a Skipped record
_TOO_NEAR = {EDGE: "the edge of the working area", DEBRIS: "debris", NEIGHBOUR: "another target"}


def _why_left(problems: list[str], max_offset_um: float) -> str:
    """A left-out target's Skipped reason, from :func:`sit_problems`."""
    if problems == [RUN_IN]:
        return "no robot can reach it: no clear straight run-in to it"
    near = ", ".join(_TOO_NEAR[p] for p in problems if p in _TOO_NEAR)
    return f"no robot can sit on it, centred or up to {max_offset_um:.0f} µm off ({near} too near)"


class HarvestRun:
    """Targets to depots, a plan for ``engine``: ``await engine.run(HarvestRun(engine, depots))``.
    ``depots_um``: sample-frame points (µm); ``target_ids``: the ids of the targets to
    bring (as the run's own detection numbers them), or ``near_um``: points (µm) whose
    nearest targets, within ``pick_within_um``, to bring; neither: every target a robot
    can reach. ``capacity``: targets one robot collects per trip (1: one per round). Each
    round's stages run on :class:`~oetdm.daemon.stages.Stages`, as a swap's do."""

    retries = 2  # times a target that did not arrive is collected again
    pick_within_um = 25.0  # how far from a ``near`` point its target may have drifted

    def __init__(
        self,
        engine: RunEngine,
        depots_um: list[tuple[float, float]],
        target_ids: list[int] | None = None,
        near_um: list[tuple[float, float]] | None = None,
        capacity: int = 1,
    ):
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(
                f"harvest: capacity must be a whole number of targets per robot, at least 1; got {capacity!r}"
            )
        if not depots_um:
            raise ValueError("harvest: at least one depot is needed")
        if target_ids is not None and near_um is not None:
            raise ValueError("harvest: give target ids or points near the targets, not both")
        self.engine = engine
        self.settings = engine.settings
        # targets waiting and targets delivered stay caged while robots pass
        self.stages = Stages(engine, hold_others=True)
        self.depots = [(float(x), float(y)) for x, y in depots_um]
        self.target_ids = None if target_ids is None else list(target_ids)
        self.near_um = None if near_um is None else [(float(x), float(y)) for x, y in near_um]
        self._robot_ids: list[int] = []  # the robots of the harvest, by id (set as it starts)
        self._unreachable: list[int] = []  # wanted targets left because no robot could reach them
        self.capacity = capacity
        self._put: set[int] = set()  # targets a trip delivered (each lies caged at its release point)
        #: targets left out because other targets lie too near, with why: looked at again
        #: after every round (trip), booked skipped when the rounds end
        self._waiting_on_others: dict[int, str] = {}
        self._extra_trips = 0  # trips of targets freed that way, numbered from _FREED_TRIPS
        self._offsets: dict[int, tuple[float, float]] = {}  # target -> sit offset (µm) this trip

    async def work(self) -> None:
        """The harvest's steps: calibrate (unless given) and look, the rounds, look again
        and score: the delivered targets at their release points, or each one not
        delivered explained."""
        look = await self.engine.look_to_move()
        await self._rounds(look.scene, look.sample, look.occupancy, look.painter)
        verdict = self.stages.score(await self.engine.closing_look(self.tasks))
        if verdict.ok and not self.tasks and self._unreachable:  # nothing done is not a success
            self.engine.log.add(
                Scored(
                    ok=False,
                    error=f"harvest: nothing delivered: no robot could reach any of the "
                    f"{len(self._unreachable)} target(s) {self._unreachable} (the report's skipped says why)",
                )
            )

    async def _rounds(self, scene: Scene, sample: Scene, occ: OccupancyGrid, painter: PatternPainter) -> None:
        """Plan and run round after round until every wanted target is delivered or given
        up; the targets left out for other targets too near and never freed are booked
        skipped at the end, whatever ended the rounds."""
        try:
            await self._all_rounds(scene, sample, occ, painter)
        finally:
            self._book_still_waiting()

    async def _all_rounds(self, scene: Scene, sample: Scene, occ: OccupancyGrid, painter: PatternPainter) -> None:
        """The rounds (or trips) themselves: see :meth:`_rounds`."""
        s = self.settings
        radius = s.robot_shape.outer_radius
        x0, y0, x1, y1 = self.stages.place(painter)
        outside = [
            d for d in self.depots if not (x0 + radius <= d[0] <= x1 - radius and y0 + radius <= d[1] <= y1 - radius)
        ]
        if outside:
            raise MissionError(
                f"harvest: depot(s) {[tuple(round(v) for v in d) for d in outside]} µm are "
                f"not inside the working area ({x0:.0f}, {y0:.0f})–({x1:.0f}, {y1:.0f}) µm "
                f"by a robot radius"
            )
        poses = {r.id: (r.x, r.y, r.theta) for r in sample.robots if not r.cut_by_border}
        if not poses:
            raise MissionError("harvest: no whole robot in view")
        targets = {t.id: (t.x, t.y) for t in sample.targets}
        if self.near_um is not None:
            wanted = targets_near(targets, self.near_um, self.pick_within_um)
        else:
            wanted = sorted(targets) if self.target_ids is None else self.target_ids
        unknown = [i for i in wanted if i not in targets]
        if unknown:
            raise MissionError(f"harvest: no target with id {unknown} in this detection (ids 0–{len(targets) - 1})")
        offsets = self._offsets_now(targets, occ)
        at_depot = {i for i in wanted if min(math.dist(targets[i], d) for d in self.depots) < 2 * radius}
        skipped = [Skipped({"target": i, "why": "already at a depot"}) for i in sorted(at_depot)]
        left = [i for i in wanted if i not in offsets and i not in at_depot]
        problems = self._sit_problems(targets, left, occ)
        # a target left out only because other targets lie too near may be collected once
        # they are gone: it is looked at again after every round (booked skipped at the end
        # if it never is)
        why = {i: _why_left(problems[i], self.stages.max_sit_offset_um) for i in left}
        self._waiting_on_others = {i: why[i] for i in left if NEIGHBOUR in problems[i]}
        skipped += [Skipped({"target": i, "why": why[i]}) for i in left]
        self.engine.log.extend(e for e in skipped if e.entry["target"] not in self._waiting_on_others)
        self._unreachable += [i for i in left if i not in self._waiting_on_others]
        reachable = set(offsets)
        todo = [i for i in wanted if i in reachable and i not in at_depot]
        t0 = time.perf_counter()
        order_items = await self.engine.compute(
            lambda: harvest_order(
                [targets[i] for i in todo], self.depots, len(poses), (x1 - x0, y1 - y0), capacity=self.capacity
            ),
            self.engine.settings.charge_plan_s,
        )
        self.engine.log.add(Planned(round(time.perf_counter() - t0, 3)))
        queue = [HarvestItem(todo[it.target], it.depot) for it in order_items]
        robots_px = [r for r in scene.robots if not r.cut_by_border]
        self._robot_ids = sorted(poses)
        delivered: list[SwapTask] = []
        self.engine.machine.update_progress("harvest planned", targets=len(queue), delivered=0, skipped=len(skipped))
        if self.capacity > 1:
            await self._trips(queue, poses, targets, occ, robots_px)
            return
        n = 0
        tries: dict[int, int] = {}
        while queue:
            self.engine.check_abort("harvest, between rounds")
            if n > 0:
                self.engine.machine.transition(State.PLANNING, f"round {n + 1}")
            t0 = time.perf_counter()
            refused: list[tuple[float, float]] = []  # release points with no clear run-in
            while True:
                tasks = self._round(queue, poses, targets, occ, refused)
                self.stages.tasks = tasks
                moved = {t.target for t in tasks}
                self.stages.others = [(x, y, s.target_radius_um) for i, (x, y) in targets.items() if i not in moved]
                try:
                    stages = await self.engine.compute(
                        partial(self.stages.plan_from, poses, occ, "collect"), self.engine.settings.charge_plan_s
                    )
                    break
                except NoRunIn as exc:
                    if str(exc).startswith("collect") and exc.robots:
                        # no straight way in to a pick (a robot standing by on an offset
                        # sit's one heading, say): other release points do not help, so
                        # that target is given up, as a trip gives up one it cannot collect
                        queue = self._without_unplannable(queue, tasks, exc)
                        if not queue:
                            break
                        continue
                    if len(refused) >= 2 * len(tasks):  # two sets of release points refused
                        raise
                    log.warning("harvest: release points refused, choosing others", error=str(exc))
                    refused += [t.drop for t in tasks]
                except MissionError as exc:
                    queue = self._without_unplannable(queue, tasks, exc)
                    if not queue:
                        break
            if not queue:  # every target left was given up: no path to carry it
                break
            self.engine.check_abort("planning")
            self.engine.log.add(Planned(round(time.perf_counter() - t0, 3), {t.target: t.pick for t in tasks}))
            await self.stages.execute(stages, [poses[k] for k in sorted(poses)], robots_px, look_first=(n == 0))
            self.engine.check_abort("harvest")
            n += 1
            # Look: robots where they stand, and did every target of the round arrive?
            depot_of = {it.target: it.depot for it in queue}
            queue = [it for it in queue if it.target not in moved]
            for t in self.stages.tasks:
                targets[t.target] = t.drop
            poses, seen, robots_px = await self._look()
            targets, matched = follow_targets(targets, seen)
            unclaimed = [p for p in seen if p not in targets.values()]
            again = []
            for t in self.stages.tasks:
                if t.target in matched and math.dist(targets[t.target], t.drop) <= s.delivered_within_um:
                    delivered.append(t)
                    continue
                where = targets[t.target] if t.target in matched else find_on_the_way(t.pick, t.drop, unclaimed)
                tries[t.target] = tries.get(t.target, 0) + 1
                if where is None or tries[t.target] > self.retries:
                    self.engine.log.add(
                        NotDelivered(
                            {
                                "target": t.target,
                                "robot": t.robot,
                                "goal": [round(v, 1) for v in t.drop],
                                "seen_at": [round(v, 1) for v in where] if where is not None else None,
                                "error_um": round(math.dist(where, t.drop), 1) if where is not None else None,
                                "why": (
                                    f"did not arrive in {tries[t.target]} tries"
                                    if where is not None
                                    else "lost from view: not seen on its way to the depot"
                                ),
                            },
                            counted=True,
                        )
                    )
                    log.error("harvest: a target was lost on its way", target=t.target, seen_at=where)
                    continue
                targets[t.target] = where
                again.append(HarvestItem(t.target, depot_of[t.target]))
                self.engine.log.add(
                    Replanned(
                        {
                            "why": f"target {t.target} did not arrive; collecting it again",
                            "at": [round(v, 1) for v in where],
                        }
                    )
                )
            queue = again + queue + self._freed(targets, occ)
            self.engine.machine.update_progress("round done", round=n, delivered=len(delivered), left=len(queue))
            log.info("harvest round done", round=n, delivered=len(delivered), left=len(queue))
        self.stages.tasks = delivered
        self.engine.log.add(RoundsDone(n))

    def _without_unplannable(
        self, queue: list[HarvestItem], tasks: list[SwapTask], exc: MissionError
    ) -> list[HarvestItem]:
        """The queue without the targets of the robots the planner found no path for (a
        debris wall between a target and the depot, say): each is given up, with why, and
        the round is planned again for the others. Before, one such target held the whole
        harvest before anything moved. Raises ``exc`` when it names no robot of the round."""
        stuck = [t for t in tasks if t.robot in exc.robots]
        if not stuck:
            raise exc
        gone = {t.target for t in stuck}
        what = "collect it" if str(exc).startswith("collect") else "carry it to its depot"
        self._unreachable += sorted(gone)
        for t in stuck:
            self.engine.log.add(Skipped({"target": t.target, "robot": t.robot, "why": f"no path to {what}: {exc}"}))
        log.warning("harvest: targets given up, no path for them", targets=sorted(gone), error=str(exc))
        return [it for it in queue if it.target not in gone]

    def _offsets_now(
        self,
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        aboard: set[int] | frozenset[int] = frozenset(),
    ) -> dict[int, tuple[float, float]]:
        """Target id -> sit offset (µm; (0, 0): centred) for every target in ``targets`` a
        robot can collect as they lie now (the others, ``aboard`` ones aside, in the way):
        :meth:`Stages.pick_offsets`."""
        ids = [i for i in targets if i not in aboard]
        found = self.stages.pick_offsets([targets[i] for i in ids], occ)
        return {ids[j]: off for j, off in found.items()}

    def _sit_problems(
        self, targets: dict[int, tuple[float, float]], ids: list[int], occ: OccupancyGrid
    ) -> dict[int, list[str]]:
        """For each of ``ids``: why no robot can sit centred on it (:func:`sit_problems`)."""
        order = list(targets)
        pts = [targets[i] for i in order]
        radius = self.settings.robot_shape.outer_radius
        clearance = clearance_map(occ)  # one distance transform for all of them
        return {
            i: sit_problems(pts, order.index(i), occ, radius, self.stages.working_area, clearance_um=clearance)
            for i in ids
        }

    def _freed(self, targets: dict[int, tuple[float, float]], occ: OccupancyGrid) -> list[HarvestItem]:
        """The targets left out for other targets too near that a robot can collect now
        (those others collected, or moved): to the queue, each to its nearest depot, as a
        trip of their own after the others."""
        if not self._waiting_on_others:
            return []
        now = self._offsets_now(targets, occ)
        free = [i for i in self._waiting_on_others if i in now]
        if not free:
            return []
        self._extra_trips += 1
        for i in free:
            del self._waiting_on_others[i]
            self.engine.log.add(
                Replanned(
                    {
                        "why": f"target {i} can be collected now: the targets too near it are gone",
                        "at": [round(v, 1) for v in targets[i]],
                    }
                )
            )
        log.info("harvest: targets freed by the rounds before", targets=free)
        return [
            HarvestItem(
                i,
                min(range(len(self.depots)), key=lambda d: math.dist(targets[i], self.depots[d])),
                trip=_FREED_TRIPS + self._extra_trips,
            )
            for i in free
        ]

    def _book_still_waiting(self) -> None:
        """Book skipped, with why, every target still left out for other targets too near."""
        for i, why in sorted(self._waiting_on_others.items()):
            self.engine.log.add(Skipped({"target": i, "why": why}))
            self._unreachable.append(i)
        self._waiting_on_others = {}

    def _round(
        self,
        queue: list[HarvestItem],
        poses,
        targets,
        occ: OccupancyGrid,
        refused: list[tuple[float, float]] | tuple[tuple[float, float], ...] = (),
    ) -> list[SwapTask]:
        """This round's tasks: targets robots can sit on all at once, each robot to one,
        each target to a free release point near its depot (not near a ``refused`` one)."""
        s = self.settings
        radius = s.robot_shape.outer_radius
        apart = self._apart
        offsets = self._offsets_now(targets, occ)
        # robots collect at once from their sits: those are what must lie apart
        items = next_round(queue, _seats(targets, offsets), len(poses), apart)
        pairs = assign_round(
            {k: p[:2] for k, p in poses.items()},
            {it.target: targets[it.target] for it in items},
            {it.target: targets[it.target] for it in items},
        )
        clear = self._keep_clear(targets, {t.target for t in pairs}, poses, {t.robot for t in pairs}, refused)
        drops: dict[int, tuple[float, float]] = {}
        taken: list[tuple[float, float]] = []
        for depot in sorted({it.depot for it in items}):
            mine = [t for t in pairs if next(it.depot for it in items if it.target == t.target) == depot]
            slots = depot_slots(
                self.depots[depot],
                len(mine),
                clear + [(x, y, apart) for x, y in taken],
                occ,
                self.stages.working_area,
                radius,
                apart,
            )
            # nearest slot to each pick, one each
            for t in sorted(mine, key=lambda t: math.dist(t.pick, self.depots[depot])):
                best = min(slots, key=lambda p: math.dist(p, t.pick))
                slots.remove(best)
                drops[t.target] = best
                taken.append(best)
        return [SwapTask(t.robot, t.target, t.pick, drops[t.target], offsets.get(t.target, (0.0, 0.0))) for t in pairs]

    # ------------------------------------------------------------ trips of several targets
    async def _trips(
        self,
        queue: list[HarvestItem],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        robots_px,
    ) -> None:
        """Plan and run trips (``capacity`` > 1) until every wanted target is delivered or
        given up: each robot collects up to ``capacity`` targets, one collect stage per
        pick, then all carry theirs to their own release points and release them."""
        delivered: list[SwapTask] = []
        tries: dict[int, int] = {}
        n = 0
        while queue:
            self.engine.check_abort("harvest, between trips")
            self._planning(f"trip {n + 1}")
            self._offsets = self._offsets_now(targets, occ)
            robots_at = {k: p[:2] for k, p in poses.items()}
            trips = self._drops_for(
                next_trip(queue, robots_at, targets, self.capacity, self._apart, _seats(targets, self._offsets)),
                poses,
                targets,
                occ,
            )
            n += 1
            self.engine.log.extend(TripPlanned(n, t.robot, t.targets, t.drop or t.picks[-1], t.depot) for t in trips)
            log.info("harvest trip planned", trip=n, trips={t.robot: list(t.targets) for t in trips})
            in_trip = {i for t in trips for i in t.targets}
            queue = [it for it in queue if it.target not in in_trip]
            carried, poses, robots_px, missed = await self._collect_trip(trips, poses, targets, occ, robots_px, n == 1)
            trips = [t for t in trips if carried.get(t.robot)]
            if trips:
                trips, poses, robots_px, lost = await self._carry_trip(trips, carried, poses, targets, occ, robots_px)
                missed += lost
                delivered_now = [
                    SwapTask(t.robot, i, t.picks[t.targets.index(i)], t.drop)
                    for t in trips
                    if t.drop is not None
                    for i in carried[t.robot]
                    if i not in {m for m, _ in lost}
                ]
                delivered += delivered_now
                self._put |= {t.target for t in delivered_now}
            queue = self._again(missed, tries) + queue + self._freed(targets, occ)
            self.engine.machine.update_progress("trip done", trip=n, delivered=len(delivered), left=len(queue))
            log.info("harvest trip done", trip=n, delivered=len(delivered), left=len(queue))
        self.stages.tasks = delivered
        self.stages.cargo, self.stages.collect_only, self.stages.holding = None, False, frozenset()
        self.engine.log.add(RoundsDone(n))

    def _planning(self, why: str) -> None:
        """Into ``planning`` after a stage ran (the state machine's way from one stage's
        barrier to the next plan)."""
        if self.engine.machine.state is State.RUNNING:
            self.engine.machine.transition(State.PLANNING, why)

    @property
    def _apart(self) -> float:
        """How far apart (µm) targets robots sit on at once must be: two robots and a gap."""
        return 2 * self.settings.robot_shape.outer_radius + 30.0

    def _keep_clear(
        self,
        targets: dict[int, tuple[float, float]],
        moving: set[int],
        poses: dict[int, tuple[float, float, float]],
        going: set[int],
        refused: list[tuple[float, float]] | tuple[tuple[float, float], ...],
    ) -> list[tuple[float, float, float]]:
        """The disks ``(x, y, r)`` µm a release point stays out of: the targets not moving
        (a robot on a slot stays beyond its reach of attraction, about 60 µm past its rim,
        from those already released near it), the robots not going (two robots and a gap),
        and the ``refused`` points (a robot radius)."""
        s = self.settings
        radius = s.robot_shape.outer_radius
        keep = radius + s.target_radius_um + 60.0
        return (
            [(x, y, keep) for i, (x, y) in targets.items() if i not in moving]
            + [(x, y, self._apart) for k, (x, y, _) in poses.items() if k not in going]
            + [(x, y, radius) for x, y in refused]
        )

    def _drops_for(
        self,
        trips: list[CargoTrip],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        refused: list[tuple[float, float]] | tuple[tuple[float, float], ...] = (),
    ) -> list[CargoTrip]:
        """Each trip's own release point near its depot (all of one trip's depot), clear of
        the targets there and of the robots with no trip (not near a ``refused`` point)."""
        if not trips:
            return []
        radius = self.settings.robot_shape.outer_radius
        in_trip = {i for t in trips for i in t.targets}
        clear = self._keep_clear(targets, in_trip, poses, {t.robot for t in trips}, refused)
        depot = self.depots[trips[0].depot]
        slots = depot_slots(depot, len(trips), clear, occ, self.stages.working_area, radius, self._apart)
        return place_drops(trips, slots)

    async def _collect_trip(
        self,
        trips: list[CargoTrip],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        robots_px,
        first: bool,
    ):
        """The trip's collect stages: in stage k every robot with a k-th pick collects it
        (what it collected before rides in its chamber), the robots with cargo and no k-th
        pick hold still with it, the others stand by. After each the rig looks again: a
        target seen left beside its pick was not taken in. Returns ``(carried, poses,
        robots_px, missed)``: robot -> targets in its chamber, in collect order; the
        targets not collected with where they lie."""
        carried: dict[int, list[int]] = {t.robot: [] for t in trips}
        missed: list[tuple[int, tuple[float, float] | None]] = []
        for k in range(max((len(t.targets) for t in trips), default=0)):
            self.engine.check_abort("harvest, collecting")
            self._planning(f"collect {k + 1} of the trip")
            fresh = {t.robot: t for t in trips if k < len(t.targets)}
            holders = frozenset(r for r, ts in carried.items() if ts and r not in fresh)
            tasks = [
                SwapTask(
                    r,
                    t.targets[k],
                    targets[t.targets[k]],
                    t.drop or t.picks[-1],
                    self._offsets.get(t.targets[k], (0.0, 0.0)),
                )
                for r, t in fresh.items()
            ]
            tasks += [SwapTask(r, carried[r][-1], poses[r][:2], poses[r][:2]) for r in sorted(holders)]
            planned = await self._plan_trip_stage(tasks, carried, holders, poses, targets, occ, "collect")
            if planned is None:  # no robot could collect its k-th target: each was given up (skipped)
                continue
            self.engine.log.add(Planned(planned[1], {t.target: t.pick for t in self.stages.tasks if t.robot in fresh}))
            await self.stages.execute(
                planned[0], [poses[r] for r in sorted(poses)], robots_px, look_first=first and k == 0
            )
            self.engine.check_abort("harvest")
            poses, seen, robots_px = await self._look()
            still = {t.robot: t for t in self.stages.tasks if t.robot in fresh}  # a recovery may give one up
            behind = self._left_behind(still, carried, poses, targets, seen)
            for r, t in still.items():
                if t.target in behind:
                    missed.append((t.target, behind[t.target]))
                else:
                    carried[r].append(t.target)
            log.info("harvest trip: collected", stage=k + 1, carried={r: list(ts) for r, ts in carried.items()})
        return carried, poses, robots_px, missed

    def _left_behind(
        self,
        fresh: dict[int, SwapTask],
        carried: dict[int, list[int]],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        seen: list[tuple[float, float]],
    ) -> dict[int, tuple[float, float]]:
        """After a collect: the fresh picks seen in the open near where they lay (pushed
        aside, not taken in), target -> where; the targets waiting are followed meanwhile
        (``targets`` updated). A sphere inside a chamber is not in the open; a fresh pick
        seen nowhere in the open is in its robot's chamber (or hidden by its cargo)."""
        s = self.settings
        chamber = s.robot_shape.chamber_radius + s.target_radius_um
        aboard = {i for ts in carried.values() for i in ts}
        open_seen = [p for p in seen if all(math.dist(p, q[:2]) > chamber for q in poses.values())]
        known = {i: p for i, p in targets.items() if i not in aboard}
        known.update({t.target: t.pick for t in fresh.values()})
        followed, matched, _ = self._follow(known, open_seen)
        behind: dict[int, tuple[float, float]] = {}
        pick = {t.target: t.pick for t in fresh.values()}
        for i, p in followed.items():
            if i in pick:
                if i in matched and math.dist(p, pick[i]) <= 2 * s.robot_shape.outer_radius:
                    behind[i] = p
                    targets[i] = p
            else:
                targets[i] = p
        return behind

    def _follow(
        self, known: dict[int, tuple[float, float]], seen: list[tuple[float, float]]
    ) -> tuple[dict[int, tuple[float, float]], set[int], list[tuple[float, float]]]:
        """The ``known`` targets followed to the ``seen`` points: ``(where each is now,
        the ids matched, the seen points no one claims)``. A delivered target claims only
        a point within 60 µm of its release point (caged there; trip-mates lie on one
        another, so one point may be all of them), the others the nearest one to one
        within a robot's push (:func:`follow_targets`). Before, a delivered target not
        seen under its trip-mates claimed the next trip's sphere 218 µm away, and that
        sphere's target was booked lost."""
        put = {i: p for i, p in known.items() if i in self._put}
        free = _unclaimed(seen, list(put.values()), within_um=60.0)
        followed, matched = follow_targets({i: p for i, p in known.items() if i not in self._put}, free)
        taken = {followed[i] for i in matched}
        return {**put, **followed}, matched, [p for p in free if p not in taken]

    async def _carry_trip(
        self,
        trips: list[CargoTrip],
        carried: dict[int, list[int]],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        robots_px,
    ):
        """Transport every robot with cargo to its release point and release all it
        carries, then look: each target seen at its release point (trip-mates released
        together may lie on one another) is delivered; one seen on the way was lost, and
        is collected again in a later trip. Returns ``(trips, poses, robots_px, lost)``,
        the trips with the release points they used, and ``lost``: (target, where)."""
        self.engine.check_abort("harvest, before transport")
        self._planning("the trip's transport")
        refused: list[tuple[float, float]] = []
        while True:
            tasks = [SwapTask(t.robot, carried[t.robot][-1], poses[t.robot][:2], _drop_of(t)) for t in trips]
            try:
                planned = await self._plan_trip_stage(tasks, carried, frozenset(), poses, targets, occ, "transport")
                break
            except NoRunIn as exc:
                if len(refused) >= 2 * len(trips):  # two sets of release points refused
                    raise
                log.warning("harvest: release points refused, choosing others", error=str(exc))
                refused += [t.drop for t in trips if t.drop is not None]
                trips = self._drops_for(trips, poses, targets, occ, refused)
                self.engine.log.add(
                    Replanned(
                        {
                            "why": f"release points refused, others chosen ({exc})",
                            "drops": {t.robot: [round(v, 1) for v in t.drop] for t in trips if t.drop is not None},
                        }
                    )
                )
        if planned is None:
            raise MissionError("harvest: no robot could carry its cargo to the depot")
        self.engine.log.add(Planned(planned[1]))
        await self.stages.execute(
            planned[0],
            [poses[r] for r in sorted(poses)],
            robots_px,
            look_first=False,
            ran_before=frozenset({"collect"}),
        )
        self.engine.check_abort("harvest")
        poses, seen, robots_px = await self._look()
        return trips, poses, robots_px, self._lost_on_the_way(trips, carried, targets, seen)

    def _lost_on_the_way(
        self,
        trips: list[CargoTrip],
        carried: dict[int, list[int]],
        targets: dict[int, tuple[float, float]],
        seen: list[tuple[float, float]],
    ) -> list[tuple[int, tuple[float, float] | None]]:
        """After a trip's release: the carried targets that did not arrive, with where each
        was seen (on its robot's way from its first pick through the others to the drop,
        or None: nowhere), the last collected first. A
        release point shows fewer spheres than were carried when trip-mates lie on one
        another: a target is counted lost only when a sphere no one else claims is seen
        (every target in view is known, so such a sphere is lost cargo wherever it lies;
        the nearest to the trip's way first); the rest are at the drop. ``targets`` is
        updated."""
        within = self.settings.delivered_within_um
        aboard = {i for ts in carried.values() for i in ts}
        waiting = {i: p for i, p in targets.items() if i not in aboard}
        followed, _, free = self._follow(waiting, seen)
        targets.update(followed)
        at_drop: dict[int, list[tuple[float, float]]] = {}
        for t in trips:  # every release point's spheres first: none is another trip's lost one
            assert t.drop is not None  # _drops_for gave every trip one
            at_drop[t.robot] = [p for p in free if math.dist(p, t.drop) <= within]
            free = [p for p in free if p not in at_drop[t.robot]]
        # every target in view is known: a sphere no one claims is lost cargo, wherever it
        # lies, and it is the trip's whose way passes nearest (trip-mates under one another
        # at one release point do not take another trip's lost one)
        mine: dict[int, list[tuple[float, float]]] = {t.robot: [] for t in trips}
        for p in free:
            mine[min(trips, key=lambda t: _from_the_trip(t, p)).robot].append(p)
        lost: list[tuple[int, tuple[float, float] | None]] = []
        for t in trips:
            assert t.drop is not None
            there, cargo = at_drop[t.robot], carried[t.robot]
            for i in cargo:
                targets[i] = t.drop
            for i in reversed(cargo[len(there) :] if there else cargo):
                where = _on_the_trip(t, mine[t.robot], within_um=math.inf)
                if where is None and there:
                    break  # nothing left on the way: the rest lie under their trip-mates at the drop
                lost.append((i, where))
                if where is not None:
                    mine[t.robot].remove(where)
                    targets[i] = where
        return lost

    async def _plan_trip_stage(
        self,
        tasks: list[SwapTask],
        carried: dict[int, list[int]],
        holders: frozenset[int],
        poses: dict[int, tuple[float, float, float]],
        targets: dict[int, tuple[float, float]],
        occ: OccupancyGrid,
        stage: str,
    ):
        """Set the stages' books for one step of a trip and plan it: ``(stages, seconds)``,
        or None when every robot with something to collect was refused a path or a run-in
        (each such target is booked skipped). A ``MissionError`` naming no such robot, or
        refusing a transport, goes up."""
        s = self.settings
        aboard = {i for ts in carried.values() for i in ts}
        while True:
            moving = {t.target for t in tasks}
            self.stages.tasks = tasks
            self.stages.cargo = {r: tuple(ts) for r, ts in carried.items() if ts}
            self.stages.collect_only = stage == "collect"
            self.stages.holding = holders
            self.stages.others = [
                (x, y, s.target_radius_um) for i, (x, y) in targets.items() if i not in aboard and i not in moving
            ]
            t0 = time.perf_counter()
            try:
                stages = await self.engine.compute(
                    partial(self.stages.plan_from, poses, occ, stage), self.engine.settings.charge_plan_s
                )
                return stages, round(time.perf_counter() - t0, 3)
            except MissionError as exc:  # NoRunIn too: no straight run-in to a pick
                stuck = [t for t in tasks if t.robot in exc.robots and t.robot not in holders]
                if stage != "collect" or not stuck:
                    raise
                for t in stuck:
                    self.engine.log.add(
                        Skipped({"target": t.target, "robot": t.robot, "why": f"no path to collect it: {exc}"})
                    )
                    self._unreachable.append(t.target)
                tasks = [t for t in tasks if t not in stuck]
                if all(t.robot in holders for t in tasks):
                    return None

    def _again(self, missed: list[tuple[int, tuple[float, float] | None]], tries: dict[int, int]) -> list[HarvestItem]:
        """The targets of a trip that were not collected or did not arrive, to collect again
        in the next trip; one tried more than ``retries`` times, or seen nowhere, is booked
        not delivered."""
        again: list[HarvestItem] = []
        depot_of = {
            t["targets"][j]: t["depot"] for t in self.engine.log.so_far().trips for j in range(len(t["targets"]))
        }
        for target, where in missed:
            tries[target] = tries.get(target, 0) + 1
            if where is None or tries[target] > self.retries:
                self.engine.log.add(
                    NotDelivered(
                        {
                            "target": target,
                            "robot": None,
                            "goal": None,
                            "seen_at": [round(v, 1) for v in where] if where is not None else None,
                            "error_um": None,
                            "why": (
                                f"not collected or delivered in {tries[target]} trips"
                                if where is not None
                                else "lost from view: not seen on its way to the depot"
                            ),
                        },
                        counted=True,
                    )
                )
                continue
            again.append(HarvestItem(target, depot_of[target], trip=-tries[target]))
            self.engine.log.add(
                Replanned(
                    {
                        "why": f"target {target} was not delivered; collecting it again",
                        "at": [round(v, 1) for v in where],
                    }
                )
            )
        return again

    async def _look(self):
        """After a round: robots caught where they stand, and the targets as seen now."""
        scene, sample, _ = await self.engine.detect_again()
        scheduler = self.engine.scheduler
        assert scheduler is not None
        ids = self._robot_ids
        found = _match_robots(sample, scheduler.last_poses, ids)  # where the traps are now
        if found is None:
            raise MissionError("harvest: a robot was not found again between rounds")
        scheduler.last_poses = [found[k] for k in ids]
        return found, [(t.x, t.y) for t in sample.targets], _match_robots_px(scene, self.engine.camera_model, found)

    @property
    def tasks(self) -> list[SwapTask]:
        """The round's tasks while it runs; once every round is done, the delivered ones."""
        return self.stages.tasks


def _seats(
    targets: dict[int, tuple[float, float]], offsets: dict[int, tuple[float, float]]
) -> dict[int, tuple[float, float]]:
    """Where a robot's centre stops to collect each target (µm): the target plus its sit
    offset (none: on the target)."""
    out = {}
    for i, (x, y) in targets.items():
        dx, dy = offsets.get(i, (0.0, 0.0))
        out[i] = (x + dx, y + dy)
    return out


def _on_the_trip(
    trip: CargoTrip, seen: list[tuple[float, float]], within_um: float = 250.0
) -> tuple[float, float] | None:
    """The seen point nearest a trip's way (its picks in order, then its drop), if within
    ``within_um`` of it (µm): where a target that slipped out on that way lies."""
    best, best_dist = None, within_um
    for p in seen:
        dist = _from_the_trip(trip, p)
        if dist <= best_dist:
            best, best_dist = p, dist
    return best


def _from_the_trip(trip: CargoTrip, p: tuple[float, float]) -> float:
    """Distance (µm) from ``p`` to a trip's way: its picks in order, then its drop."""
    way = [*trip.picks, trip.drop if trip.drop is not None else trip.picks[-1]]
    return min(_to_segment(p, a, b) for a, b in zip(way, way[1:])) if len(way) > 1 else math.dist(p, way[0])


def _drop_of(trip: CargoTrip) -> tuple[float, float]:
    """A trip's release point (µm), which :func:`place_drops` has given it by transport."""
    if trip.drop is None:
        raise MissionError(f"harvest: robot {trip.robot} has no release point for its trip")
    return trip.drop
