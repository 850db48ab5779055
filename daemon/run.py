"""The swap: the seed paper's demonstration task, as a plan for the run engine.

Each robot takes a target and the targets change places along a cycle, in three checked
stages (collect, transport, release), closed loop by default. The engine
(:mod:`oetdm.daemon.engine`) calibrates and looks; this plan chooses the swap
(:func:`oetdm.pipeline.mission.choose_swap`), plans its stages and runs them with
:class:`oetdm.daemon.stages.Stages`; the engine's closing look is scored by the same.

``RunSettings`` lives in :mod:`oetdm.daemon.engine`, ``RunReport`` in
:mod:`oetdm.daemon.run_log`; both are importable from here as before.
"""

from __future__ import annotations

import time
from functools import partial

import structlog
from oetdm.daemon.engine import RunEngine, RunSettings
from oetdm.daemon.run_log import Planned, RunReport, Skipped
from oetdm.daemon.stages import Stages
from oetdm.pipeline.mission import MissionError, StagePlan, SwapTask, choose_swap
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid, Scene

__all__ = ["RunReport", "RunSettings", "SwapRun"]

log = structlog.get_logger(__name__)


class SwapRun:
    """The swap on ``engine``'s rig: ``await engine.run(SwapRun(engine))``."""

    def __init__(self, engine: RunEngine):
        self.engine = engine
        self.settings = engine.settings
        self.stages = Stages(engine, hold_others=self.settings.cage_bystanders)

    def plan(self, sample: Scene, occ: OccupancyGrid, painter: PatternPainter) -> list[StagePlan]:
        """Choose the swap and plan its three checked stages."""
        s = self.settings
        robots = {r.id: (r.x, r.y, r.theta) for r in sample.robots if not r.cut_by_border}
        if not robots:
            raise MissionError("no whole robot in view")
        targets = [(t.x, t.y) for t in sample.targets]
        self.stages.place(painter)
        radius = s.robot_shape.outer_radius
        candidates = self.stages.reachable(targets, occ)
        swapping = dict(robots)
        strikes: dict[int, int] = {}  # plans that failed for each robot
        apart = 2 * radius + 30.0  # µm between the picks: two robots and a gap
        while True:
            tasks = choose_swap(swapping, targets, candidates, apart, min_robots=2)
            idle = sorted(set(swapping) - {t.robot for t in tasks})
            for k in idle:  # fewer targets a robot can sit on than robots: the rest swap
                del swapping[k]
                why = f"left out of the swap: {len(tasks)} reachable targets {apart:.0f} µm apart for {len(robots)} robots"
                self.engine.log.add(Skipped({"robot": k, "why": why}))
            if idle:
                log.warning("robots left out of the swap: too few reachable targets", robots=idle, swapping=len(tasks))
            moved = {t.target for t in tasks}
            self.stages.others = [(x, y, s.target_radius_um) for i, (x, y) in enumerate(targets) if i not in moved]
            self.stages.tasks = tasks
            try:  # a robot left out stands still, an obstacle to the others
                return self.stages.plan_from(robots, occ, "collect")
            except MissionError as exc:
                stuck = [k for k in exc.robots if k in swapping]
                if not stuck:
                    raise
                # first another target for it (one with a neighbour pressed against it
                # has no clear run-in), then, a robot boxed in where it stands (a pile of
                # targets round it, the edge of the working area) would end the whole run:
                # the others swap without it
                for k in stuck:
                    strikes[k] = strikes.get(k, 0) + 1
                    chosen = next((t.target for t in tasks if t.robot == k), None)
                    if chosen in candidates and len(candidates) > len(swapping):
                        candidates = [c for c in candidates if c != chosen]
                out = [k for k in stuck if strikes[k] > 2]
                if not out:
                    log.info("re-allocating: no plan for these robots' targets", robots=stuck, error=str(exc))
                    continue
                if len(swapping) - len(out) < 2:
                    raise
                for k in out:
                    del swapping[k]
                    self.engine.log.add(Skipped({"robot": k, "why": f"left out of the swap: {exc}"}))
                log.warning("robots left out of the swap: no path for them", robots=out, error=str(exc))

    async def work(self) -> None:
        """The swap's steps: calibrate (unless given) and look, plan the swap, execute it,
        look again and score: every target within reach of its drop, or each one not
        delivered explained."""
        look = await self.engine.look_to_move()
        t0 = time.perf_counter()
        stages = await self.engine.compute(
            partial(self.plan, look.sample, look.occupancy, look.painter), self.settings.charge_plan_s
        )
        self.engine.log.add(Planned(round(time.perf_counter() - t0, 3), {t.target: t.pick for t in self.tasks}))
        self.engine.check_abort("planning")
        robots = sorted(look.sample.robots, key=lambda r: r.id)
        first = [(r.x, r.y, r.theta) for r in robots if not r.cut_by_border]
        await self.stages.execute(stages, first, [r for r in look.scene.robots if not r.cut_by_border])
        self.stages.score(await self.engine.closing_look(self.tasks))

    @property
    def report(self) -> RunReport | None:
        """The run's report, once the engine has run this plan (None before)."""
        return self.engine.report

    @property
    def tasks(self) -> list[SwapTask]:
        """The swap's tasks, as recoveries left them."""
        return self.stages.tasks
