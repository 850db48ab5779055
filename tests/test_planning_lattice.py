"""The coarse vertex lattice of the searches, and its exact fallback to the fine one.

Every search runs first on the cell centres ``PlannerOptions.lattice_step`` cells apart
(anchored at the start's cell); only when that finds no path does it search every free
cell centre. A door exactly 2r wide whose only free row is off the coarse lattice must
still be passed (through the fallback), and on open ground the coarse search must need
fewer expansions than the fine one for a path of about the same length.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, plan_paths
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.prioritized import MapCache, _kernel, _search
from oetdm.pipeline.planning.reservations import build_table, static_segment
from oetdm.pipeline.planning.sipp import FOUND, NO_PATH
from plan_checks import plan_violations

R = 5.5  # cells: the door below is exactly 2r high, one free row of centres (y = 15.5)


def _door_world() -> GridProblem:
    """A wall at columns 40-45 with a door at rows 10-20 (centre line y = 15.5); the robot
    starts on row 16, so the 2-cell lattice holds rows 14, 16, 18, never row 15."""
    blocked = np.zeros((31, 100), bool)
    blocked[:, 40:46] = True
    blocked[10:21, 40:46] = False
    return GridProblem(blocked, (AgentSpec("a", (10.5, 16.5), (90.5, 16.5), R),))


def _one_search(problem: GridProblem, step: int | None) -> tuple[int, np.ndarray, int]:
    cache = MapCache(problem, PlannerOptions())
    agent = problem.agents[0]
    # one robot resting far off (a non-empty table: a robot alone is searched fine only)
    table = build_table([static_segment(95.0, 28.0, 1.0)], problem.blocked.shape)
    budget = Budget.start(10**6, 10**6, 60.0)
    free = cache.free(agent.radius)
    if step is None:
        return _search(cache, agent, free, table, budget)
    return _kernel(cache, agent, free, table, budget, math.inf, step, budget.search_limit())


def test_a_door_off_the_coarse_lattice_is_passed_through_the_fine_fallback():
    problem = _door_world()
    coarse, _, _ = _one_search(problem, 2)
    assert coarse == NO_PATH  # no vertex of the coarse lattice fits in the door
    status, pts, _ = _one_search(problem, None)
    assert status == FOUND
    in_door = pts[(pts[:, 1] > 40.0) & (pts[:, 1] < 46.0)]
    assert len(in_door) and np.allclose(in_door[:, 2], 15.5)
    result = plan_paths(problem, PlannerOptions(time_limit_s=60.0))
    assert result.failed == {}
    assert plan_violations(problem, result, in_area=False) == []


@pytest.mark.parametrize("step", [2, 3])
def test_the_coarse_lattice_expands_fewer_states_on_open_ground(step):
    blocked = np.zeros((200, 200), bool)
    blocked[60:140, 95:105] = True  # one pillar to go round
    problem = GridProblem(blocked, (AgentSpec("a", (20.5, 100.5), (180.5, 100.5), 4.0),))
    fine_status, fine_pts, fine_exp = _one_search(problem, 1)
    status, pts, exp = _one_search(problem, step)
    assert fine_status == FOUND and status == FOUND
    assert exp < fine_exp / 1.5
    assert pts[-1, 0] <= fine_pts[-1, 0] * 1.02  # any-angle: about as short
    assert np.allclose(pts[-1, 1:], (180.5, 100.5)) and np.allclose(pts[0, 1:], (20.5, 100.5))


def test_a_robot_alone_is_searched_on_the_fine_lattice_only():
    """Its static path (no one to avoid) is the fine search's, bit for bit and at the
    same work, whatever ``lattice_step``: PBS's root and the priorities stay exact."""
    problem = _door_world()
    a = plan_paths(problem, PlannerOptions(time_limit_s=60.0, lattice_step=1))
    b = plan_paths(problem, PlannerOptions(time_limit_s=60.0))
    assert a.failed == {} and b.failed == {}
    assert np.array_equal(a.paths["a"].points, b.paths["a"].points)
    assert b.expansions == a.expansions


def test_the_fallback_costs_only_the_coarse_attempt_on_top():
    problem = _door_world()
    status, pts, exp = _one_search(problem, None)
    fine_status, fine_pts, fine_exp = _one_search(problem, 1)
    coarse_status, _, coarse_exp = _one_search(problem, 2)
    assert status == fine_status == FOUND and coarse_status == NO_PATH
    assert np.array_equal(pts, fine_pts)
    assert exp == fine_exp + coarse_exp
