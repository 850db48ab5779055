"""Trips of several targets on the rig (issue 18, item 3): ``harvest`` with ``capacity``
Q > 1 lets each robot collect up to Q targets in one trip, one collect stage per pick
with its cargo riding in its chamber, then carry them all to its release point and
release them together. On the lockstep simulated rig (simulated time, deterministic for
a seed): every target delivered in fewer trips than targets, a robot carrying several at
once (the world's truth), the trips in the report; a bad capacity refused before
anything starts; the pieces (the collect stage on its own, the cargo books, the count at
the release points) on their own."""

from __future__ import annotations

import json
import math

import anyio
import numpy as np
import pytest
from oetdm.daemon.clock import LoopClock, run_lockstep
from oetdm.daemon.engine import RunEngine, RunSettings
from oetdm.daemon.harvest_physics import depot_for
from oetdm.daemon.harvest_run import HarvestRun
from oetdm.daemon.requests import HarvestRequest, RequestError, parse_command
from oetdm.daemon.stages import Stages
from oetdm.daemon.state import Stage, State, StateMachine
from oetdm.devices.config import RigConfigError, parse_rig_config
from oetdm.devices.rig import open_rig, start_lockstep_world
from oetdm.pipeline.harvest_rounds import CargoTrip
from oetdm.pipeline.mission import StagePlan, SwapTask, plan_collect
from oetdm.pipeline.scene import OccupancyGrid
from oetdm.pipeline.trajectory import PoseTrack
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World
from service_fixtures import ServiceThread


def _world(seed: int, robots: int, spheres: int) -> World:
    """Spheres spread over the field, none against a robot's rim, no debris."""
    layout = random_layout(seed, n_robots=robots, n_spheres=spheres, debris=0.0, near_robot_fraction=0.0)
    return World(layout, seed=seed)


async def _harvest(seed: int, capacity: int, pull_behind_um: float | None = None, pull_all: bool = False):
    """One harvest on the lockstep rig (run it with :func:`run_lockstep`). With
    ``pull_behind_um``: 3 s (simulated) into the first transport, one sphere of the robot
    carrying the most is taken out of its chamber (``pull_all``: all its spheres) and left
    that far behind it, in the open, 250 µm apart side by side."""
    world = _world(seed, 2, 5)
    config = parse_rig_config({"rig": {"name": "trips", "sim": True, "seed": seed, "gl": "none"}}, source="<test>")
    rig = open_rig(config, world)
    clock = LoopClock().bind()
    machine = StateMachine(clock=clock.now)
    states: list[str] = []
    machine.add_listener(lambda ev, snap: states.append(f"{snap.state.value}/{snap.stage.value if snap.stage else ''}"))
    depot = depot_for(world)
    pulled: dict = {}

    async def pull() -> None:
        while not (machine.state is State.RUNNING and machine.snapshot.stage is Stage.TRANSPORT):
            await anyio.sleep(0.1)
        t0 = world.t_s
        while world.t_s < t0 + 3.0:  # simulated time: the robots are on their way
            await anyio.sleep(0.1)
        with rig.world_lock:
            carried = np.flatnonzero(world.sph_carrier >= 0)
            k = max(set(world.sph_carrier[carried].tolist()), key=lambda r: int(np.sum(world.sph_carrier == r)))
            out = np.flatnonzero(world.sph_carrier == k)[slice(None) if pull_all else slice(-1, None)]
            heading = np.array([math.cos(world.rob_theta[k]), math.sin(world.rob_theta[k])])
            side = np.array([-heading[1], heading[0]])
            for j, i in enumerate(out):
                world.sph_carrier[i] = -1
                world.sph_xy[i] = world.rob_xy[k] - pull_behind_um * heading + 250.0 * j * side
            pulled.update(robot=int(k), spheres=out.tolist(), left=int(np.sum(world.sph_carrier == k)))

    async with rig:
        physics = start_lockstep_world(world, rig.world_lock, clock.now)
        try:
            engine = RunEngine(rig, machine, RunSettings().for_lockstep(), clock=clock)
            async with anyio.create_task_group() as tg:
                if pull_behind_um is not None:
                    tg.start_soon(pull)
                report = await engine.run(HarvestRun(engine, [depot], capacity=capacity))
                tg.cancel_scope.cancel()
        finally:
            physics.catch_up()
            physics.stop()
    return report, world, states, pulled


def _most_carried(world: World) -> int:
    """The most spheres one robot held in its chamber at once (the world's own events)."""
    load: dict[int, int] = {}
    most = 0
    for e in world.events:
        if e.kind == "captured":
            load[e.robot] = load.get(e.robot, 0) + 1
            most = max(most, load[e.robot])
        elif e.kind in ("released", "slipped"):
            load[e.robot] = load.get(e.robot, 0) - 1
    return most


@pytest.mark.timeout(300)
def test_a_harvest_with_capacity_3_delivers_every_target_in_fewer_trips_with_several_in_a_chamber():
    """Two robots, five spheres, capacity 3 (seed 1): one trip of 2 + 3 targets, each robot
    collecting in the route's order with the earlier ones in its chamber, both releasing
    together; every target lies at its robot's release point in the world's truth."""
    report, world, states, _ = run_lockstep(_harvest, 1, 3)
    assert report.ok, (report.error, report.undelivered_detail, report.replans)
    assert len(report.tasks) == 5 and not report.skipped
    trips = {t["trip"] for t in report.trips}
    assert len(trips) < len(report.tasks), report.trips
    assert sorted(i for t in report.trips for i in t["targets"]) == list(range(5))
    assert max(len(t["targets"]) for t in report.trips) >= 2 and all(len(t["targets"]) <= 3 for t in report.trips)
    assert report.rounds == len(trips)
    assert _most_carried(world) >= 2  # a robot held several targets at once
    final = np.asarray(world.sph_xy, float)
    for t in report.trips:  # the truth: as many spheres at each release point as its trip carried
        near = np.hypot(*(final - t["drop"]).T) <= RunSettings().delivered_within_um
        assert int(near.sum()) == len(t["targets"]), (t, np.sort(np.hypot(*(final - t["drop"]).T))[:4])
    assert not any(e.kind.startswith("contact") for e in world.events)
    # one trip: a collect stage per pick of the longest, one transport, one release
    runs = [s for i, s in enumerate(states) if i == 0 or states[i - 1] != s]
    assert runs.count("running/transport") == len(trips) and runs.count("running/release") == len(trips)
    assert runs.count("running/collect") == max(len(t["targets"]) for t in report.trips), runs


@pytest.mark.timeout(300)
def test_a_target_that_slips_out_of_a_full_chamber_is_found_on_the_way_and_brought_in_another_trip():
    """One of three spheres is taken out of a chamber in transport, left in the open behind
    its robot (the chamber still holds the other two, so the watch, which asks for a
    sphere deep in each chamber, goes on): the look after the release counts the spheres
    at each release point, finds the missing one on its robot's way and a second trip
    brings it in."""
    report, world, _, pulled = run_lockstep(_harvest, 1, 3, 125.0)
    assert pulled and pulled["left"] >= 1, pulled  # the chamber was not emptied
    assert report.ok, (report.error, report.undelivered_detail, report.replans)
    assert len(report.tasks) == 5
    assert any("was not delivered; collecting it again" in r["why"] for r in report.replans), report.replans
    trips = sorted({t["trip"] for t in report.trips})
    assert trips == [1, 2] and report.rounds == 2, report.trips
    (again,) = [t for t in report.trips if t["trip"] == 2]
    final = np.asarray(world.sph_xy, float)
    assert math.dist(final[pulled["spheres"][0]], again["drop"]) <= RunSettings().delivered_within_um


@pytest.mark.slow  # about a minute of CPU; the single-loss test above covers the same path in the default run
@pytest.mark.timeout(300)
def test_a_chamber_emptied_in_transport_is_collected_again_and_the_rest_brought_by_another_trip():
    """All three spheres of a chamber taken out in transport, left in the open 250 µm apart:
    the cargo watch sees the chamber empty and the recovery collects one again at once;
    the look after the release finds the other two, by the trip's way, and a second trip
    brings them in. Before, the watch kept stopping the transport for the cargo it no
    longer had, and the state machine refused the collect again (transport to collect)."""
    report, world, _, pulled = run_lockstep(_harvest, 1, 3, 250.0, True)
    assert pulled and pulled["left"] == 0 and len(pulled["spheres"]) == 3, pulled
    assert report.ok, (report.error, report.undelivered_detail, report.replans)
    assert [r["collected_again"] for r in report.recollects] == [True], report.recollects
    assert sorted({t["trip"] for t in report.trips}) == [1, 2] and len(report.tasks) == 5, report.trips
    assert sorted(i for t in report.trips if t["trip"] == 2 for i in t["targets"]) == [3, 4]  # robot 1's
    final = np.asarray(world.sph_xy, float)
    drops = [t["drop"] for t in report.trips]
    for i in pulled["spheres"]:  # the truth: each taken-out sphere lies at a release point
        assert min(math.dist(final[i], d) for d in drops) <= RunSettings().delivered_within_um, (i, final[i])


def test_capacity_is_a_whole_number_of_targets_from_one_to_eight():
    good = parse_command("harvest", json.dumps({"depots": [[100, 200]], "capacity": 3}))
    assert good == HarvestRequest(depots=((100.0, 200.0),), capacity=3)
    assert parse_command("harvest", json.dumps({"depots": [[100, 200]]})).capacity is None  # the rig's default
    for bad, got in [
        (0, "got 0"),
        ("x", "got string 'x'"),
        (2.5, "got float 2.5"),
        (9, "got 9"),
        (True, "got boolean True"),
    ]:
        with pytest.raises(RequestError, match=rf"capacity: expected an integer in \[1, 8\], {got}"):
            parse_command("harvest", json.dumps({"depots": [[100, 200]], "capacity": bad}))
    engine = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]  # no device is touched
    for bad in (0, -1, 2.0, "3", True):
        with pytest.raises(ValueError, match="capacity must be a whole number of targets per robot"):
            HarvestRun(engine, [(100.0, 100.0)], capacity=bad)  # type: ignore[arg-type]
    assert HarvestRun(engine, [(100.0, 100.0)]).capacity == 1


def test_the_rig_config_gives_the_default_capacity():
    assert parse_rig_config({"rig": {"sim": True}}).harvest.capacity == 1  # one target per robot per round
    assert parse_rig_config({"rig": {"sim": True}, "harvest": {"capacity": 4}}).harvest.capacity == 4
    for bad, why in [(0, r"harvest.capacity = 0 is out of range \[1, 8\]"), ("3", "harvest.capacity")]:
        with pytest.raises(RigConfigError, match=why):
            parse_rig_config({"rig": {"sim": True}, "harvest": {"capacity": bad}})


def test_a_bad_capacity_is_refused_over_the_bus_and_nothing_starts(tmp_path):
    with ServiceThread(tmp_path, world=_world(1, 2, 5), calibrated=False, lockstep=True) as svc:
        for bad in (0, "x"):
            rc, reply = svc.client("harvest", json.dumps({"depots": [[4000.0, 4500.0]], "capacity": bad}))
            assert rc != 0 and not reply["ok"] and "capacity: expected an integer in [1, 8]" in reply["error"], reply
        assert svc.state()["state"] == "idle"
        assert svc.service.run is None
    assert not any(e.kind == "captured" for e in svc.service.world.events)


def test_a_collect_stage_on_its_own_moves_the_collecting_robots_and_holds_the_carrying_ones():
    occ = OccupancyGrid(np.zeros((400, 400), bool), 5.0)
    robots = {0: (400.0, 400.0, 0.0), 1: (1400.0, 400.0, math.pi)}
    tasks = [SwapTask(0, 7, (900.0, 1200.0), (0.0, 0.0)), SwapTask(1, 8, (1400.0, 400.0), (0.0, 0.0))]
    stage = plan_collect(robots, tasks, [], occ, (0.0, 0.0, 2000.0, 2000.0), 100.0, 5.0, carrying={1})
    assert stage.name == "collect" and set(stage.tracks) == {0, 1}
    assert np.allclose(stage.tracks[0].pose_at(stage.duration_s)[:2], (900.0, 1200.0), atol=1e-6)
    assert np.allclose(stage.tracks[1].path[:, 1:3], [(1400.0, 400.0)])  # stands still with its cargo
    assert stage.hold_until_arrival == {0: (900.0, 1200.0)}


def test_the_cargo_watch_covers_every_target_in_a_chamber():
    """On a trip, a robot's chamber must hold what it collected earlier as well as its
    task's target (a robot holding still with cargo has a task at where it stands); a
    robot with no task (left out) is watched no more."""
    engine = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]
    stages = Stages(engine, hold_others=True)
    still = {k: PoseTrack(np.array([[0.0, 0.0, 0.0, 0.0]])) for k in (0, 1, 2)}
    collect, transport = StagePlan("collect", still), StagePlan("transport", still)
    stages.tasks = [SwapTask(0, 5, (1.0, 1.0), (9.0, 9.0)), SwapTask(1, 3, (2.0, 2.0), (9.0, 9.0))]
    assert stages._to_hold(collect) == {0: (5,), 1: (3,)}  # one target each: as before
    assert stages._carrying(collect) == {}
    stages.cargo = {0: (2, 4), 2: (6,)}
    assert stages._to_hold(collect) == {0: (2, 4, 5), 1: (3,)}  # robot 2 has no task
    assert stages._carrying(collect) == {0: (2, 4)}  # carried through a collect
    stages.tasks = [SwapTask(0, 4, (1.0, 1.0), (9.0, 9.0))]
    stages.cargo = {0: (2, 4)}
    assert stages._carrying(transport) == {0: (2, 4)} == stages._to_hold(transport)
    assert stages._to_hold(StagePlan("release", still)) == {}


def test_targets_released_together_are_delivered_unless_one_is_seen_on_the_way():
    """After a trip's release: trip-mates lying on one another at their release point
    (fewer spheres seen than carried) are delivered; a sphere seen on a robot's way, and
    no one else's, is that robot's last target, lost and collected again."""
    engine = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]
    run = HarvestRun(engine, [(0.0, 0.0)], capacity=3)
    trips = [
        CargoTrip(0, (1, 2, 3), ((2000.0, 0.0), (2000.0, 300.0), (2000.0, 600.0)), 0, (300.0, 0.0)),
        CargoTrip(1, (4, 5), ((0.0, 2000.0), (300.0, 2000.0)), 0, (0.0, 300.0)),
    ]
    carried = {0: [1, 2, 3], 1: [4, 5]}
    targets = {1: (2000.0, 0.0), 2: (2000.0, 300.0), 3: (2000.0, 600.0), 4: (0.0, 2000.0), 5: (300.0, 2000.0)}
    targets[9] = (3000.0, 3000.0)  # a target waiting for a later trip
    seen = [(301.0, 1.0), (302.0, -1.0), (1.0, 301.0), (3001.0, 3000.0)]
    assert run._lost_on_the_way(trips, carried, dict(targets), seen) == []
    seen_lost = [*seen, (1000.0, 5.0)]  # on robot 0's way from its first pick
    assert run._lost_on_the_way(trips, carried, dict(targets), seen_lost) == [(3, (1000.0, 5.0))]
    far = [*seen, (600.0, 2600.0)]  # far from both ways, nearer robot 1's: its last target, not robot 0's
    assert run._lost_on_the_way(trips, carried, dict(targets), far) == [(5, (600.0, 2600.0))]
    nothing = [(3001.0, 3000.0)]
    lost = run._lost_on_the_way(trips, carried, dict(targets), nothing)
    assert sorted(i for i, _ in lost) == [1, 2, 3, 4, 5] and all(where is None for _, where in lost)


def test_the_service_takes_the_capacity_from_the_request_else_from_the_rig_config(tmp_path):
    from oetdm.daemon.service import RigService, ServiceOptions

    config = parse_rig_config({"rig": {"sim": True}, "harvest": {"capacity": 3}})
    service = RigService(config, ServiceOptions(record_dir=tmp_path, handle_signals=False))
    service.rig = object()  # type: ignore[assignment]  # the run engine only keeps it: nothing is opened
    started: list = []
    service._start = lambda fn, run, plan, kind: started.append(plan)  # type: ignore[method-assign]
    for asked, used in [(None, 3), (2, 2), (1, 1)]:
        reply = anyio.run(service.cmd_harvest, HarvestRequest(depots=((100.0, 200.0),), capacity=asked))
        assert reply["started"] == "harvest" and started[-1].capacity == used, (asked, started[-1].capacity)
