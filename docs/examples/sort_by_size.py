"""An example plan: sort the targets in view by size into two depots.

A new kind of task is one file like this one: a class whose ``work`` is its steps (the
engine's first look, its own planning and stages, the engine's closing look and the
score) and whose ``tasks`` are what it carries out, run by the run engine::

    engine = RunEngine(rig, machine, RunSettings())
    report = await engine.run(SortBySize(engine, small_um=(900, 1200), large_um=(2600, 1200)))

The engine does the rest: the state machine, abort / pause / resume, device faults, the
recording, how the run ends. The plan's steps call pure functions of ``oetdm.pipeline``
(which targets a robot can sit on, release points near a depot, robots to targets) and
run the checked stages with :class:`oetdm.daemon.stages.Stages`, closed loop and
recovery included. One round: each robot takes at most one target (``tests/test_plans.py``
runs it on the simulated rig).
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import replace

import anyio
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run_log import Planned
from oetdm.daemon.stages import Stages
from oetdm.pipeline.harvest_rounds import HarvestItem, assign_round, depot_slots, next_round
from oetdm.pipeline.mission import MissionError, SwapTask
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid, Scene


class SortBySize:
    """The targets no larger than the median detected radius to ``small_um``, the others to
    ``large_um`` (sample µm); the targets nearest the robots first, one per robot."""

    def __init__(self, engine: RunEngine, small_um: tuple[float, float], large_um: tuple[float, float]):
        self.engine = engine
        self.stages = Stages(engine, hold_others=True)  # targets not moved stay caged
        self.depots = (small_um, large_um)
        self.sizes: dict[int, float] = {}  # target id -> its detected radius (µm), once seen

    async def work(self) -> None:
        look = await self.engine.look_to_move()  # calibrated (unless given), seen, traps ready
        scene, sample, occ = look.scene, look.sample, look.occupancy
        s = self.engine.settings
        radius = s.robot_shape.outer_radius
        apart = 2 * radius + 30.0  # robots collect and release all at once
        self.stages.place(look.painter)
        robots = {r.id: (r.x, r.y, r.theta) for r in sample.robots if not r.cut_by_border}
        at = {t.id: (t.x, t.y) for t in sample.targets}
        ids = sorted(at)
        reachable = [ids[i] for i in self.stages.reachable([at[k] for k in ids], occ)]
        if not robots or not reachable:
            raise MissionError("sort: no whole robot in view, or no target a robot can sit on")
        self.sizes.update({t.id: t.radius for t in sample.targets})
        cut = statistics.median(self.sizes.values())
        large = {k for k, r in self.sizes.items() if r > cut}
        nearest_first = sorted(reachable, key=lambda k: min(math.dist(at[k], p[:2]) for p in robots.values()))
        items = next_round([HarvestItem(k, int(k in large)) for k in nearest_first], at, len(robots), apart)
        picks = {it.target: at[it.target] for it in items}
        pairs = assign_round({k: p[:2] for k, p in robots.items()}, picks, picks)
        busy = {t.robot for t in pairs}
        keep_clear = [(x, y, radius + s.target_radius_um + 60.0) for k, (x, y) in at.items() if k not in picks] + [
            (x, y, apart) for k, (x, y, _) in robots.items() if k not in busy
        ]
        drops: dict[int, tuple[float, float]] = {}
        for depot, where in enumerate(self.depots):
            mine = [t for t in pairs if int(t.target in large) == depot]
            if not mine:
                continue
            slots = depot_slots(where, len(mine), keep_clear, occ, self.stages.working_area, radius, apart)
            for t, slot in zip(sorted(mine, key=lambda t: math.dist(t.pick, where)), slots):
                drops[t.target] = slot
                keep_clear.append((*slot, apart))  # the other depot's slots keep clear of these
        tasks = [replace(t, drop=drops[t.target]) for t in pairs]
        self.stages.tasks = tasks
        self.stages.others = [(x, y, s.target_radius_um) for k, (x, y) in at.items() if k not in picks]
        t0 = time.perf_counter()
        planned = await anyio.to_thread.run_sync(self.stages.plan_from, robots, occ, "collect")
        self.engine.log.add(Planned(round(time.perf_counter() - t0, 3), {t.target: t.pick for t in tasks}))
        self.engine.check_abort("planning")
        first = [robots[k] for k in sorted(robots)]
        await self.stages.execute(planned, first, [r for r in scene.robots if not r.cut_by_border])
        self.stages.score(await self.engine.closing_look(self.tasks))  # each delivered, or why not

    @property
    def tasks(self) -> list[SwapTask]:
        return self.stages.tasks
