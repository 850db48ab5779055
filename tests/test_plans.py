"""A new kind of task is one plan file: the example in ``docs/examples/sort_by_size.py``
(targets by size into two depots) run by the engine on the simulated rig, with nothing
of the swap's or the harvest's code changed or subclassed."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import anyio
import numpy as np
import pytest
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.outcomes import Outcome
from oetdm.daemon.run import RunSettings
from oetdm.daemon.state import State, StateMachine
from oetdm.devices.config import parse_rig_config
from oetdm.devices.rig import open_rig, start_world
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "sort_by_size.py"


def _example():
    spec = importlib.util.spec_from_file_location("sort_by_size", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _two_depots(world: World, margin_um: float = 250.0, apart_um: float = 900.0):
    """Two points of the working area far from every sphere and robot, ``apart_um`` apart."""
    x0, y0, x1, y1 = world.working_area_um(40)
    grid = [
        (float(x), float(y))
        for x in np.linspace(x0 + margin_um, x1 - margin_um, 15)
        for y in np.linspace(y0 + margin_um, y1 - margin_um, 15)
    ]

    def room(p):
        return min([math.dist(p, q) for q in world.sph_xy] + [math.dist(p, q) - 200.0 for q in world.rob_xy])

    first = max(grid, key=room)
    second = max((p for p in grid if math.dist(p, first) >= apart_um), key=room)
    return first, second


# ``-m slow`` only for its length: a real-time run of 75-105 s (calibration ~20 s, collect
# ~20 s, transport ~30 s). The world is stepped as on the simulated rig and in every other
# run test (``start_world``: the physics thread at SCHED_FIFO). This test used to step it
# from a plain thread: beside busy processes (load 10-14 on 2 cores) the physics fell to
# its 2 s catch-up bound behind the traps, every camera frame first ran that backlog,
# tracking frames came 1-5 s apart, the tracker (a 12 px search window about where the
# trap said the robot should be) lost robots, and a robot was caught again in transport
# three times in one run, once in another (the fourth time ends the run held). Stepped as
# the rig steps it, 4 runs at load 13-18: every one ok, lags at most 9 µm.
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_an_example_plan_sorts_targets_by_size_into_two_depots_on_the_simulated_rig():
    sort_by_size = _example()
    seed = 2
    world = World(random_layout(seed, n_robots=2, n_spheres=4, debris="low"), seed=seed)
    small, large = _two_depots(world)
    config = parse_rig_config({"rig": {"name": "sort", "sim": True, "seed": seed, "gl": "none"}}, source="<test>")
    rig = open_rig(config, world)
    machine = StateMachine()
    states: list[str] = []
    machine.add_listener(lambda ev, snap: states.append(snap.state.value))

    plans = []

    async def main():
        async with rig:
            physics = start_world(world, rig.world_lock)
            try:
                engine = RunEngine(rig, machine, RunSettings())
                plans.append(sort_by_size.SortBySize(engine, small_um=small, large_um=large))
                return await engine.run(plans[0])
            finally:
                physics.stop()

    report = anyio.run(main)
    assert report.outcome is Outcome.OK, report.error
    assert machine.state is State.IDLE and "running" in states
    assert len(report.tasks) == 2  # one round: one target per robot
    # the simulated spheres are of one size: the split is by the detected radius, the
    # plan's input (the larger half of what it saw to the second depot)
    sizes = plans[0].sizes
    cut = sorted(sizes.values())[len(sizes) // 2 - 1 : len(sizes) // 2 + 1]
    for t in report.tasks:  # each went to the depot its size says, and lies there now
        depot = large if sizes[t.target] > sum(cut) / len(cut) else small
        assert math.dist(depot, t.drop) < 500.0 < math.dist((small if depot == large else large), t.drop), t
        truth = min(math.dist(p, t.drop) for p in world.sph_xy)
        assert truth < RunSettings().delivered_within_um, (t, truth)
