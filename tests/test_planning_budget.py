"""Work budgets: the same instance gives the same answer however busy the machine is;
the wall clock is only an outer guard, reported when it fires."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, plan_paths
from oetdm.pipeline.planning.instances import random_instance

BUSY = "while True:\n    pass\n"


def _answer(result) -> tuple:
    return (
        sorted(result.failed.items()),
        result.method,
        result.expansions,
        {k: p.points.tolist() for k, p in sorted(result.paths.items())},
    )


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(n)]


@pytest.mark.parametrize("method", ["best", "prioritized"])
def test_same_answer_with_two_busy_processes_beside(method):
    """Plain and with a work budget that runs out part-way (the case a clock limit made
    load-dependent): identical paths, failures and work counts."""
    problem = random_instance(256, 4, 15.0, 0.2, 1004)
    tight = PlannerOptions(method=method, time_limit_s=600.0, max_expansions=600, search_expansions=300)
    plain = PlannerOptions(method=method, time_limit_s=600.0)
    idle = [_answer(plan_paths(problem, o)) for o in (plain, tight)]
    procs = _busy(2)
    try:
        busy = [_answer(plan_paths(problem, o)) for o in (plain, tight)]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert busy == idle
    assert idle[0][0] == []  # the plain budget plans everyone ...
    assert any("budget" in why for _, why in idle[1][0])  # ... the tight one runs out


def test_exhausted_work_budget_is_reported_not_the_guard():
    problem = random_instance(256, 4, 15.0, 0.2, 1007)
    result = plan_paths(problem, PlannerOptions(time_limit_s=600.0, max_expansions=50, search_expansions=50))
    assert result.failed and not result.guard_fired
    assert all("budget" in why for why in result.failed.values()), result.failed


def test_the_wall_clock_guard_is_reported_when_it_fires():
    """A limit far below the work the instance needs: the guard fires, it says so, and the
    work stops there: the reply comes in a small multiple of the limit, not the twenty
    seconds the work would take. Within the limit itself it comes only on a machine that
    lets the planner run: beside two busy processes (load 11) the preparation before the
    first expansion alone took 0.39 s of a 0.3 s limit; ``tests/bench/bench_plan.py``
    measures that, not this test."""
    problem = random_instance(512, 10, 20.0, 0.25, 3)  # about 20 CPU s of work unbudgeted
    limit = 0.3  # far below the work on any machine: prioritised planning alone needs seconds
    big = 10**9
    result = plan_paths(
        problem,
        PlannerOptions(
            time_limit_s=limit,
            max_expansions=big,
            search_expansions=big,
            pbs_search_expansions=big,
            pbs_improve_expansions=big,
            pbs_improve_search=big,
            pbs_nodes=big,
        ),
    )
    assert result.guard_fired
    assert any("wall-clock guard" in why for why in result.failed.values()), result.failed
    assert result.seconds < 10 * limit, result.seconds  # stopped by the guard, at any load


def test_bad_options_are_refused():
    problem = GridProblem(np.zeros((10, 10), bool), (AgentSpec("a", (3.0, 3.0), (7.0, 7.0), 1.0),))
    with pytest.raises(ValueError, match="method"):
        plan_paths(problem, PlannerOptions(method="fastest"))
    with pytest.raises(ValueError, match="time_limit_s"):
        plan_paths(problem, PlannerOptions(time_limit_s=0.0))
