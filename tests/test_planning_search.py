"""The SIPP search's cuts (a goal taken forever, the arrival bound of PBS's branch and
bound) and the budget split of ``method="best"``: each answer still passes the checker."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, plan_paths, planner
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.instances import door_instance
from oetdm.pipeline.planning.prioritized import MapCache, _plan_one
from oetdm.pipeline.planning.reservations import PAIR_MARGIN
from oetdm.pipeline.planning.sipp import FOUND, NO_PATH
from plan_checks import plan_violations


def _open_map() -> tuple[GridProblem, MapCache]:
    blocked = np.zeros((64, 64), bool)
    blocked[20:44, 30:34] = True  # one wall to go round
    me = AgentSpec("a", (6.5, 32.5), (57.5, 32.5), 3.0)
    problem = GridProblem(blocked, (me,))
    return problem, MapCache(problem, PlannerOptions())


def _budget() -> Budget:
    return Budget.start(10**6, 10**6, 3600.0)


def test_a_goal_taken_forever_fails_without_expanding_anything():
    problem, cache = _open_map()
    me = problem.agents[0]
    sitter = AgentSpec("s", (56.0, 33.0), (56.0, 33.0), 3.0)  # rests on the goal
    status, _, expansions = _plan_one(cache, me, [], [sitter], _budget())
    assert status == NO_PATH and expansions == 0
    # a robot that leaves the goal in time does not block it
    passer = AgentSpec("p", (57.5, 32.5), (57.5, 5.5), 3.0)
    free_b = MapCache(GridProblem(problem.blocked, (passer,)), PlannerOptions())
    st_p, path_p, _ = _plan_one(free_b, passer, [], [], _budget())
    assert st_p == FOUND
    status, _, _ = _plan_one(cache, me, [(passer, path_p)], [], _budget())
    assert status == FOUND


def test_arrival_bound_keeps_what_meets_it_and_cuts_what_cannot():
    _, cache = _open_map()
    me = cache.problem.agents[0]
    status, path, expansions = _plan_one(cache, me, [], [], _budget())
    assert status == FOUND
    arrival = float(path[-1, 0])
    st2, path2, _ = _plan_one(cache, me, [], [], _budget(), max_arrival=arrival + 1e-6)
    assert st2 == FOUND and np.array_equal(path, path2)
    st3, _, exp3 = _plan_one(cache, me, [], [], _budget(), max_arrival=0.9 * arrival)
    assert st3 == NO_PATH and exp3 < expansions


def test_best_gives_prioritised_planning_all_but_the_improvement_budget():
    """Tuning instance (door seed 0): with a call budget of what prioritised planning
    needs plus PBS's improvement budget, ``best`` still plans every robot (when each
    method had half of the budget, prioritised planning ran out)."""
    problem = door_instance(128, 3, 7.5, 0)
    pri = plan_paths(problem, PlannerOptions(method="prioritized", time_limit_s=600.0))
    assert pri.failed == {}
    improve = max(200, pri.expansions // 4)
    opts = PlannerOptions(
        method="best", time_limit_s=600.0, max_expansions=pri.expansions + improve, pbs_improve_expansions=improve
    )
    best = plan_paths(problem, opts)
    assert best.failed == {} and plan_violations(problem, best) == []
    assert best.sum_of_costs <= pri.sum_of_costs + 1e-9
    assert best.expansions <= opts.max_expansions + opts.pbs_improve_search


def _head_on_swap() -> GridProblem:
    """Two robots swap ends of a corridor just wide for two: only prioritised planning's
    parking rule solves it (PBS never moves the higher robot aside)."""
    blocked = np.ones((40, 140), bool)
    blocked[9:31, 5:135] = False
    agents = (AgentSpec("a", (15.5, 20.0), (124.5, 20.0), 5.0), AgentSpec("b", (124.5, 20.0), (15.5, 20.0), 5.0))
    return GridProblem(blocked, agents)


def test_best_takes_prioritised_planning_alone_as_its_floor():
    """With every call budget from just enough for prioritised planning down to a tenth of
    it, ``best`` plans at least the robots prioritised planning alone plans, at no higher
    sum of costs (before, ``best`` held PBS's improvement budget back from prioritised
    planning: with the budget prioritised planning needs, it planned 0 of 2 here)."""
    problem = _head_on_swap()
    need = plan_paths(problem, PlannerOptions(method="prioritized", time_limit_s=600.0))
    assert need.failed == {}
    for cut in (1.0, 0.75, 0.5, 0.1):
        budget = {"max_expansions": max(1, int(cut * need.expansions)), "time_limit_s": 600.0}
        pri = plan_paths(problem, PlannerOptions(method="prioritized", **budget))
        best = plan_paths(problem, PlannerOptions(method="best", **budget))
        assert plan_violations(problem, best) == [], cut
        assert len(best.paths) >= len(pri.paths), cut
        if len(best.paths) == len(pri.paths):
            assert best.sum_of_costs <= pri.sum_of_costs + 1e-9, cut
        if cut == 1.0:
            assert best.failed == {}


@pytest.mark.parametrize("make", [_head_on_swap, lambda: door_instance(128, 3, 7.5, 0)], ids=["swap", "doors"])
def test_best_keeps_prioritised_planning_as_incumbent_when_the_guard_fires_in_pbs(make, monkeypatch):
    """The wall-clock guard fires as PBS starts (after prioritised planning finished):
    ``best`` returns prioritised planning's answer unchanged, never a partial PBS one, and
    says the guard fired. On the doors PBS would otherwise win (a lower sum of costs)."""
    problem = make()
    opts = {"time_limit_s": 600.0}
    pri = plan_paths(problem, PlannerOptions(method="prioritized", **opts))
    real = planner.plan_pbs

    def starved(cache, budget, *args, **kwargs):
        budget.deadline = 0.0  # the clock has run out
        return real(cache, budget, *args, **kwargs)

    monkeypatch.setattr(planner, "plan_pbs", starved)
    best = plan_paths(problem, PlannerOptions(method="best", **opts))
    assert best.guard_fired and best.method == "prioritized"
    assert best.failed == pri.failed == {}
    assert {k: p.points.tolist() for k, p in best.paths.items()} == {k: p.points.tolist() for k, p in pri.paths.items()}


def test_a_robot_that_must_wait_for_its_goal_goes_there_without_searching_the_map():
    """The goal is taken until another robot leaves it at t = 400: no arrival can be
    earlier than the goal's last safe interval, so every state is ranked by at least
    that; the search heads for the goal and waits near it, and arrives at the first
    moment the goal is free (92 expansions; before, 14 244: every state whose g + h was
    below that moment, the whole map)."""
    blocked = np.zeros((128, 128), bool)
    blocked[40:88, 60:64] = True
    me = AgentSpec("a", (10.5, 64.5), (100.5, 64.5), 3.0)
    problem = GridProblem(blocked, (me,))
    cache = MapCache(problem, PlannerOptions(corridor_halfwidth=-1))  # the whole map at once
    sitter = AgentSpec("s", (100.5, 64.5), (120.5, 64.5), 3.0)  # leaves away from the robot
    leaves = np.array([[0.0, 100.5, 64.5], [400.0, 100.5, 64.5], [420.0, 120.5, 64.5]])
    status, path, expansions = _plan_one(cache, me, [(sitter, leaves)], [], _budget())
    assert status == FOUND
    free_at = 400.0 + 2 * me.radius + PAIR_MARGIN  # the sitter is one diameter (and the margin) away
    assert abs(path[-1, 0] - free_at) < 1e-6
    assert expansions < 1_000
