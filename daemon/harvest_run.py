"""The ``harvest`` task on a rig: bring the targets in view to depots, round by round.

The order is the seed paper's allocation (clusters and CVRP trips from the depots); each
round every robot collects at most one target and releases it at a free point near the
round's depot (:mod:`pipeline.harvest_rounds`), planned, checked and executed exactly
as a swap's stages are (collect, transport, release), closed loop included. Between
rounds the rig looks again: robots are caught where they stand and targets that drifted
are followed.
"""

from __future__ import annotations

import math
import time
from functools import partial

import structlog
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run_log import NotDelivered, Planned, Replanned, RoundsDone, Scored, Skipped
from oetdm.daemon.stages import Stages, _match_robots, _match_robots_px
from oetdm.daemon.state import State
from oetdm.pipeline.harvest_rounds import (
    HarvestItem,
    assign_round,
    depot_slots,
    find_on_the_way,
    follow_targets,
    harvest_order,
    next_round,
    targets_near,
)
from oetdm.pipeline.mission import MissionError, NoRunIn, SwapTask
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid, Scene

log = structlog.get_logger(__name__)


class HarvestRun:
    """Targets to depots, a plan for ``engine``: ``await engine.run(HarvestRun(engine, depots))``.
    ``depots_um``: sample-frame points (µm); ``target_ids``: the ids of the targets to
    bring (as the run's own detection numbers them), or ``near_um``: points (µm) whose
    nearest targets, within ``pick_within_um``, to bring; neither: every target a robot
    can reach. Each round's stages run on :class:`~oetdm.daemon.stages.Stages`, as a swap's do."""

    retries = 2  # times a target that did not arrive is collected again
    pick_within_um = 25.0  # how far from a ``near`` point its target may have drifted

    def __init__(
        self,
        engine: RunEngine,
        depots_um: list[tuple[float, float]],
        target_ids: list[int] | None = None,
        near_um: list[tuple[float, float]] | None = None,
    ):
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
        """Plan and run round after round until every wanted target is delivered or given up."""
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
        order = list(targets)
        reachable = {order[i] for i in self.stages.reachable([targets[k] for k in order], occ)}
        at_depot = {i for i in wanted if min(math.dist(targets[i], d) for d in self.depots) < 2 * radius}
        skipped = [Skipped({"target": i, "why": "already at a depot"}) for i in sorted(at_depot)] + [
            Skipped(
                {
                    "target": i,
                    "why": "no robot can sit on it (debris, another target or the edge of the working area too near)",
                }
            )
            for i in wanted
            if i not in reachable and i not in at_depot
        ]
        self.engine.log.extend(skipped)
        self._unreachable += [i for i in wanted if i not in reachable and i not in at_depot]
        todo = [i for i in wanted if i in reachable and i not in at_depot]
        t0 = time.perf_counter()
        order_items = await self.engine.compute(
            lambda: harvest_order([targets[i] for i in todo], self.depots, len(poses), (x1 - x0, y1 - y0)),
            self.engine.settings.charge_plan_s,
        )
        self.engine.log.add(Planned(round(time.perf_counter() - t0, 3)))
        queue = [HarvestItem(todo[it.target], it.depot) for it in order_items]
        robots_px = [r for r in scene.robots if not r.cut_by_border]
        self._robot_ids = sorted(poses)
        delivered: list[SwapTask] = []
        self.engine.machine.update_progress("harvest planned", targets=len(queue), delivered=0, skipped=len(skipped))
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
            queue = again + queue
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
        self._unreachable += sorted(gone)
        for t in stuck:
            self.engine.log.add(
                Skipped({"target": t.target, "robot": t.robot, "why": f"no path to carry it to its depot: {exc}"})
            )
        log.warning("harvest: targets given up, no path for them", targets=sorted(gone), error=str(exc))
        return [it for it in queue if it.target not in gone]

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
        apart = 2 * radius + 30.0
        items = next_round(queue, targets, len(poses), apart)
        pairs = assign_round(
            {k: p[:2] for k, p in poses.items()},
            {it.target: targets[it.target] for it in items},
            {it.target: targets[it.target] for it in items},
        )
        busy = {t.robot for t in pairs}
        moved = {t.target for t in pairs}
        # A robot on a slot stays beyond its reach of attraction (about 60 µm past its rim)
        # from the targets already released near it.
        keep = radius + s.target_radius_um + 60.0
        clear = (
            [(x, y, keep) for i, (x, y) in targets.items() if i not in moved]
            + [(x, y, apart) for k, (x, y, _) in poses.items() if k not in busy]
            + [(x, y, radius) for x, y in refused]
        )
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
        return [SwapTask(t.robot, t.target, t.pick, drops[t.target]) for t in pairs]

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
