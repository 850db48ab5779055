"""Targets a robot cannot sit centred on (another target, debris or the working area's
edge a few µm too near) collected from a sit off their centre, the target ahead of the
robot's centre in its chamber (``SwapTask.sit_offset_um``), and targets left out for a
neighbour looked at again once the neighbour is gone. The pieces on their own (the
offsets, the reasons, a collect stage from an offset sit), and a whole harvest on the
lockstep simulated rig (simulated time, deterministic for a seed) that delivers a pair
of spheres 105 µm apart, which the harvest before left out both of."""

from __future__ import annotations

import math

import numpy as np
import pytest
from oetdm.daemon.clock import LoopClock, run_lockstep
from oetdm.daemon.engine import RunEngine, RunSettings
from oetdm.daemon.harvest_physics import depot_for
from oetdm.daemon.harvest_run import HarvestRun
from oetdm.daemon.state import StateMachine
from oetdm.devices.config import parse_rig_config
from oetdm.devices.rig import open_rig, start_lockstep_world
from oetdm.pipeline.mission import (
    DEBRIS,
    EDGE,
    NEIGHBOUR,
    SwapTask,
    pick_offsets,
    plan_collect,
    reachable_targets,
    sit_problems,
)
from oetdm.pipeline.scene import OccupancyGrid
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World

AREA = (0.0, 0.0, 2000.0, 2000.0)
RUN_IN = 130.0
MAX_OFFSET = 28.8  # the default cogwheel's: sqrt(42² − 16²) − 2 × 5 µm


def test_a_pair_too_close_for_a_centred_robot_is_collectable_off_centre_each_away_from_the_other():
    occ = OccupancyGrid(np.zeros((400, 400), bool), 5.0)
    targets = [(1000.0, 1000.0), (1105.0, 1000.0), (1500.0, 1500.0)]
    assert reachable_targets(targets, occ, 100.0, AREA, run_in_um=RUN_IN) == [2]
    off = pick_offsets(targets, occ, 100.0, AREA, MAX_OFFSET, RUN_IN)
    assert set(off) == {0, 1, 2} and off[2] == (0.0, 0.0)
    for i, j in ((0, 1), (1, 0)):
        d = math.hypot(*off[i])
        assert 0 < d <= MAX_OFFSET + 1e-9
        sit = (targets[i][0] + off[i][0], targets[i][1] + off[i][1])
        assert math.dist(sit, targets[j]) >= 117.0  # the keep-out from the sit, as from a centred robot
        assert math.dist(sit, targets[j]) > math.dist(targets[i], targets[j])  # away from the other
    assert sit_problems(targets, 0, occ, 100.0, AREA) == [NEIGHBOUR]
    # 80 µm apart: even 28.8 µm off leaves the other inside the keep-out
    assert pick_offsets([(1000.0, 1000.0), (1080.0, 1000.0)], occ, 100.0, AREA, MAX_OFFSET, RUN_IN) == {}


def test_offsets_near_the_edge_and_debris_point_away_and_never_bring_a_robot_nearer():
    blocked = np.zeros((400, 400), bool)
    blocked[100:110, 100:110] = True  # debris at 500-550 µm
    occ = OccupancyGrid(blocked, 5.0)
    targets = [(645.0, 525.0), (1000.0, 95.0), (1000.0, 1000.0), (525.0, 560.0)]
    off = pick_offsets(targets, occ, 100.0, AREA, MAX_OFFSET, RUN_IN)
    assert set(off) == {0, 1, 2}  # the last one touches the debris: no sit in reach
    assert off[0][0] > 0 and off[1][1] > 0  # away from the debris and from the edge
    assert off[2] == (0.0, 0.0)
    assert sit_problems(targets, 0, occ, 100.0, AREA) == [DEBRIS]
    assert sit_problems(targets, 1, occ, 100.0, AREA) == [EDGE]
    for i in (0, 1):  # the sit passes the centred tests
        sit = [(targets[i][0] + off[i][0], targets[i][1] + off[i][1])]
        assert reachable_targets(sit, occ, 100.0, AREA, run_in_um=RUN_IN) == [0]
    assert pick_offsets(targets, occ, 100.0, AREA, 0.0, RUN_IN) == {
        i: (0.0, 0.0) for i in reachable_targets(targets, occ, 100.0, AREA, run_in_um=RUN_IN)
    }  # no offset allowed: exactly the centred rule


def test_a_collect_from_an_offset_sit_ends_there_heading_at_the_target_and_transport_starts_there():
    from oetdm.pipeline.mission import plan_swap

    occ = OccupancyGrid(np.zeros((400, 400), bool), 5.0)
    task = SwapTask(0, 0, (1000.0, 1000.0), (1500.0, 1500.0), sit_offset_um=(-20.0, 0.0))
    assert task.sit == (980.0, 1000.0) and task.sit_heading == pytest.approx(0.0)
    collect = plan_collect({0: (600.0, 1400.0, 1.0)}, [task], [(1105.0, 1000.0, 5.0)], occ, AREA, 100.0, 5.0)
    track = collect.tracks[0]
    x, y, th = track.pose_at(track.duration_s)
    assert (x, y) == pytest.approx(task.sit) and math.cos(th) == pytest.approx(1.0)
    assert collect.hold_until_arrival[0] == task.pick  # the annulus holds the target, not the sit
    stages = plan_swap({0: (600.0, 1400.0, 1.0)}, [task], [(1105.0, 1000.0, 5.0)], occ, AREA, 100.0, 5.0)
    assert stages[1].tracks[0].pose_at(0.0)[:2] == pytest.approx(task.sit)


async def _harvest_pair(seed: int, apart_um: float):
    """Two robots, three spheres, no debris; sphere 1 moved ``apart_um`` from sphere 0,
    in the open, then a harvest to the emptiest corner on the lockstep rig."""
    layout = random_layout(seed, n_robots=2, n_spheres=3, debris=0.0, near_robot_fraction=0.0)
    world = World(layout, seed=seed)
    x0, y0, x1, y1 = world.working_area_um(40)
    best = None
    for cx in np.linspace(x0 + 400, x1 - 400, 9):  # the spot farthest from robots and the third sphere
        for cy in np.linspace(y0 + 400, y1 - 400, 9):
            room = min([math.dist((cx, cy), p) - 200.0 for p in world.rob_xy] + [math.dist((cx, cy), world.sph_xy[2])])
            if best is None or room > best[0]:
                best = (room, (float(cx), float(cy)))
    assert best is not None and best[0] > 300.0
    cx, cy = best[1]
    world.sph_xy[0] = (cx - apart_um / 2, cy)
    world.sph_xy[1] = (cx + apart_um / 2, cy)
    config = parse_rig_config({"rig": {"name": "picks", "sim": True, "seed": seed, "gl": "none"}}, source="<test>")
    rig = open_rig(config, world)
    clock = LoopClock().bind()
    machine = StateMachine(clock=clock.now)
    depot = depot_for(world)
    async with rig:
        physics = start_lockstep_world(world, rig.world_lock, clock.now)
        try:
            engine = RunEngine(rig, machine, RunSettings().for_lockstep(), clock=clock)
            report = await engine.run(HarvestRun(engine, [depot]))
        finally:
            physics.catch_up()
            physics.stop()
    return report, world, ((cx - apart_um / 2, cy), (cx + apart_um / 2, cy))


@pytest.mark.timeout(400)
def test_a_harvest_delivers_both_spheres_of_a_pair_too_close_for_a_centred_robot():
    """Spheres 105 µm apart: a robot centred on either would come within the other's
    keep-out, so the harvest before left both out ("no robot can sit on it"). Now the
    first is collected from a sit off its centre, away from the other, and the other
    centred once the first is gone; every target is delivered (the world's truth at its
    release point) and none is skipped."""
    report, world, pair = run_lockstep(_harvest_pair, 4, 105.0)
    assert report.ok, (report.error, report.skipped, report.undelivered_detail)
    assert not report.skipped, report.skipped
    assert len(report.tasks) == 3
    final = np.asarray(world.sph_xy, float)
    for task in report.tasks:
        assert np.hypot(*(final - task.drop).T).min() <= 20.0, (task, final)
    picked = {t.target: t.pick for t in report.tasks}
    assert sum(min(math.dist(p, q) for q in pair) < 30.0 for p in picked.values()) == 2  # both of the pair
    assert not any(e.kind.startswith("contact_debris") or e.kind == "contact_edge" for e in world.events)


def test_a_target_left_out_for_a_neighbour_is_queued_once_the_neighbour_is_gone_and_booked_if_never():
    """The books of :class:`HarvestRun` on their own (no rig): a target 60 µm from another
    waits on it; while the other lies there it stays out, once the other is delivered
    elsewhere it goes to the queue (a re-plan says why), and one still waiting when the
    rounds end is booked skipped with its reason."""
    from types import SimpleNamespace

    from oetdm.daemon.run_log import RunLog

    engine = SimpleNamespace(settings=RunSettings(), log=RunLog())
    run = HarvestRun(engine, [(1800.0, 1800.0)])  # type: ignore[arg-type]
    run.stages.area = AREA
    occ = OccupancyGrid(np.zeros((400, 400), bool), 5.0)
    targets = {0: (1000.0, 1000.0), 1: (1060.0, 1000.0)}
    run._waiting_on_others = {1: "no robot can sit on it (another target too near)"}
    assert run._freed(targets, occ) == []
    targets[0] = (1750.0, 1800.0)  # delivered to the depot
    (item,) = run._freed(targets, occ)
    assert item.target == 1 and item.depot == 0 and not run._waiting_on_others
    assert any("can be collected now" in r["why"] for r in engine.log.so_far().replans)
    run._waiting_on_others = {0: "no robot can sit on it (another target too near)"}
    run._book_still_waiting()
    assert engine.log.so_far().skipped == [{"target": 0, "why": "no robot can sit on it (another target too near)"}]
    assert run._unreachable == [0]
