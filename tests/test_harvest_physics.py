"""``oetdm sim harvest --physics``: the daemon's harvest executed on the lockstep world,
planned against delivered per debris density and robot count."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from oetdm.daemon.cli import main
from oetdm.daemon.harvest_physics import (
    PhysicsCase,
    PhysicsResult,
    cases_for,
    depot_for,
    free_space,
    run_cases,
    summary_lines,
)
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World


def test_the_depot_is_in_the_working_area_and_clear_of_spheres_and_robots():
    world = World(random_layout(4, n_robots=3, n_spheres=12, debris="low"), seed=4)
    x, y = depot_for(world)
    x0, y0, x1, y1 = world.working_area_um(40)
    assert x0 < x < x1 and y0 < y < y1
    assert min(math.dist((x, y), p) for p in world.sph_xy) > 150.0
    assert min(math.dist((x, y), p) for p in world.rob_xy) > 300.0
    for d in world.debris:
        assert np.hypot(*(d.polygon_um - (x, y)).T).min() > 100.0
    empty, low, high = (World(random_layout(4, n_robots=1, n_spheres=1, debris=d), seed=4) for d in (0, 3, 25))
    assert free_space(empty) == 1.0 and 1.0 > free_space(low) > free_space(high) >= 0.0


def test_cases_are_every_combination_and_bad_ones_are_refused():
    cases = cases_for([0.0, 10.0], [2, 3], range(5, 7), 4)
    assert len(cases) == 8 and cases[0] == PhysicsCase(0.0, 2, 4, 5) and cases[-1] == PhysicsCase(10.0, 3, 4, 6)
    for args, word in [
        (([-1.0], [2], [0], 4), "debris"),
        (([0.0], [9], [0], 4), "robot"),
        (([0.0], [2], [0], 0), "spheres"),
    ]:
        with pytest.raises(ValueError, match=word):
            cases_for(*args)


def test_the_table_sums_over_seeds_per_density_and_robot_count():
    base = PhysicsResult(0.0, 2, 6, 0, 0.0, 6, 5, 4, 1, 3, 1, 1, 0, False, "x", "why", 50.0, 100.0)
    rows = [base, dataclasses.replace(base, seed=1, planned=6, delivered=6), dataclasses.replace(base, robots=3)]
    table = summary_lines(rows)
    assert len(table) == 4  # header, rule, two groups
    assert "| 0 | 0.0 % | 2 | 2 | 12 | 11 | 10 | 92 | 83 |" in table[2], table[2]  # free space 0.0 here


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    rc = main(["sim", "harvest", "--physics", "--out", str(tmp_path / "out"), "--debris", "-3"])
    assert rc == 2 and "debris" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_an_executed_harvest_delivers_what_it_planned_and_repeats_on_simulated_time():
    """Two robots, three spheres, no debris: the harvest plans every sphere and the world
    shows them at their drops; the same case again gives the same figures (simulated
    time: the wall time aside)."""
    case = PhysicsCase(0.0, 2, 3, 11)
    first, again = run_cases([case, case])
    assert first.targets >= 2 and first.planned == first.targets, first
    assert first.delivered == first.planned and first.contacts == 0, first
    assert first.sim_s > 10.0
    assert dataclasses.replace(first, wall_s=0.0) == dataclasses.replace(again, wall_s=0.0)
    assert np.isfinite(first.wall_s)


def test_a_harvest_that_can_reach_no_target_is_not_a_success():
    """25 debris objects per mm²: no robot fits beside any target. Before, the harvest
    delivered nothing and ended ``ok``; now it fails and says why (lockstep, a few seconds)."""
    (result,) = run_cases([PhysicsCase(25.0, 2, 4, 21)])
    assert result.targets == 4 and result.planned == 0 and result.delivered == 0
    assert not result.ok and "nothing delivered" in result.error and "no robot could reach" in result.error
    assert "no robot can sit on it" in result.why_skipped
