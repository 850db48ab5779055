"""The step-aside layer (``pipeline/planning/aside.py``): robots that park off the others'
way and come back, where no priority order (prioritised planning, PBS, the old parking
rule) plans everyone. Every answer is verified by the independent checker."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.planning import PlannerOptions, plan_paths
from oetdm.pipeline.planning.aside import _leg_order, _precedences, _promote
from oetdm.pipeline.planning.instances import random_instance
from oetdm.pipeline.planning.records import AgentSpec
from plan_checks import plan_violations

#: Small issue-like worlds (128², 20 % disks, 5 robots, r = 7.5) that the planner before
#: this layer (main at 377db62) leaves unsolved with every method and any work: 20003 plans
#: 4 of 5 ("no collision-free path even with the highest priority"), 20102 1 of 5. Found by
#: scanning seeds 20000-20149, where eight instances were unsolved; the layer solves these two.
STEP_ASIDE_SEEDS = (20003, 20102)


@pytest.mark.parametrize("seed", STEP_ASIDE_SEEDS)
def test_robots_step_aside_where_no_priority_order_works(seed):
    problem = random_instance(128, 5, 7.5, 0.2, seed)
    for method in ("prioritized", "best"):
        without = plan_paths(problem, PlannerOptions(method=method, aside_expansions=0, time_limit_s=600.0))
        assert without.failed, "the instance is meant to need the layer"
        assert plan_violations(problem, without) == []
        result = plan_paths(problem, PlannerOptions(method=method, time_limit_s=600.0))
        assert result.failed == {} and result.method == "aside"
        assert plan_violations(problem, result) == []
        assert not result.guard_fired
        # somebody made a detour through a spot: a path longer than its direct static one
        assert any(
            p.length > 1.05 * np.hypot(*np.subtract(p.points[-1, 1:], p.points[0, 1:])) for p in result.paths.values()
        )


def test_step_aside_answer_is_the_same_every_time():
    problem = random_instance(128, 5, 7.5, 0.2, STEP_ASIDE_SEEDS[1])
    a = plan_paths(problem, PlannerOptions(method="prioritized", time_limit_s=600.0))
    b = plan_paths(problem, PlannerOptions(method="prioritized", time_limit_s=600.0))
    assert a.expansions == b.expansions and set(a.paths) == set(b.paths)
    assert all(np.array_equal(a.paths[k].points, b.paths[k].points) for k in a.paths)


def test_layer_is_not_run_when_everyone_is_planned():
    problem = random_instance(128, 5, 7.5, 0.2, 20000)
    on = plan_paths(problem, PlannerOptions(time_limit_s=600.0))
    off = plan_paths(problem, PlannerOptions(time_limit_s=600.0, aside_expansions=0))
    assert on.failed == {} and on.method != "aside" and on.expansions == off.expansions


def test_leg_rules():
    # a swap along a line: each goal on the other's start
    a = AgentSpec("a", (0.0, 0.0), (100.0, 0.0), 5.0)
    b = AgentSpec("b", (100.0, 0.0), (0.0, 0.0), 5.0)
    line = {k: np.array([[0.0, *s.start], [100.0, *s.goal]]) for k, s in (("a", a), ("b", b))}
    legs = {("a", 0): a, ("b", 0): b}
    paths = {("a", 0): line["a"], ("b", 0): line["b"]}
    before = _precedences(list(legs), legs, paths)
    assert ("b", 0) in before[("a", 0)] and ("a", 0) in before[("b", 0)]  # a cycle
    # b steps aside to (50, 40): its first leg before a, a before its second leg
    b1, b2 = AgentSpec("b", b.start, (50.0, 40.0), 5.0), AgentSpec("b", (50.0, 40.0), b.goal, 5.0)
    legs = {("a", 0): a, ("b", 1): b1, ("b", 2): b2}
    paths = {
        ("a", 0): line["a"],
        ("b", 1): np.array([[0.0, *b1.start], [64.0, *b1.goal]]),
        ("b", 2): np.array([[0.0, *b2.start], [64.0, *b2.goal]]),
    }
    before = _precedences(list(legs), legs, paths)
    order = _leg_order(list(legs), before, {k: float(p[-1, 0]) for k, p in paths.items()})
    assert order == [("b", 1), ("a", 0), ("b", 2)]
    # the re-planning rule: a failing second leg moves only up to just behind its first
    assert _promote(order, ("b", 2)) == [("b", 1), ("b", 2), ("a", 0)]
    assert _promote(order, ("a", 0)) == [("a", 0), ("b", 1), ("b", 2)]


@pytest.mark.slow
def test_tuning_world_8127_is_solved_by_stepping_aside():
    """The issue's 1024² world of tuning seed 8127: r0 and r3 swap ends through a channel
    in which r1's goal lies; before, 4 of 5 with any work."""
    problem = random_instance(1024, 5, 60.0, 0.2, 8127)
    result = plan_paths(problem, PlannerOptions(time_limit_s=600.0))
    assert result.failed == {} and plan_violations(problem, result) == []
