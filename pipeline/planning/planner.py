"""The planning entry point: work-budgeted PBS and AA-SIPP(m), the better answer.

:func:`plan_paths` compiles the kernels first (:func:`.warmup.warm_up`, outside the
clock: ``PlanResult.seconds`` and the time limit count planning only), checks the
robots' endpoints, then runs the methods of ``PlannerOptions.method`` within one
:class:`.budget.Budget` and returns the answer that plans the most robots, then the one
with the lower sum of costs (ties: PBS). With ``"best"`` prioritised planning runs first
with the whole ``max_expansions``, exactly as ``"prioritized"`` alone does, so its answer
is the floor; PBS then gets its own share on top: when prioritised planning planned
everyone, its sum of costs bounds PBS (which only looks for something cheaper; with
``pbs_bounded=False`` PBS runs as it does alone and the better of the two answers is
returned). The wall-clock guard fires at
``GUARD_FRACTION`` of the time limit so that the consistent partial answer is returned
within the limit (unless the operating system starves the process for longer than that
reserve: ``seconds`` is always the honest wall time).
"""

from __future__ import annotations

import time

import numpy as np
from oetdm.pipeline.planning.aside import plan_step_aside
from oetdm.pipeline.planning.budget import Budget
from oetdm.pipeline.planning.pbs import PBSStats, plan_pbs
from oetdm.pipeline.planning.prioritized import MapCache, PlannerOptions, endpoint_failures, plan_prioritized
from oetdm.pipeline.planning.records import AgentPath, GridProblem, PlanResult
from oetdm.pipeline.planning.warmup import warm_up

METHODS = ("best", "pbs", "prioritized")
#: Fraction of ``time_limit_s`` after which the wall-clock guard stops the searches ...
GUARD_FRACTION = 0.95
#: ... or earlier, this many times the map preparation before the limit (a slow,
#: loaded machine finishes the last steps slowly too).
PREP_RESERVE = 3.0


def plan_paths(
    problem: GridProblem, options: PlannerOptions | None = None, order: list[str] | None = None
) -> PlanResult:
    """Plan all robots of ``problem`` (grid units).

    ``order``: initial priorities for prioritised planning (ids, highest first).
    """
    opts = options or PlannerOptions()
    if opts.method not in METHODS:
        raise ValueError(f"PlannerOptions.method must be one of {METHODS}, got {opts.method!r}")
    if not opts.time_limit_s > 0:
        raise ValueError(f"PlannerOptions.time_limit_s must be > 0, got {opts.time_limit_s!r}")
    warm_up()
    return _plan(problem, opts, order)


def _plan(problem: GridProblem, opts: PlannerOptions, order: list[str] | None) -> PlanResult:
    t_begin = time.perf_counter()
    pbs_expansions = int(opts.max_expansions * opts.pbs_share)
    # "best": prioritised planning's whole budget, and PBS's share on top of it
    total = opts.max_expansions + (pbs_expansions if opts.method == "best" else 0)
    total += opts.aside_expansions  # the step-aside layer's own budget, only used when needed
    budget = Budget.start(total, opts.search_expansions, GUARD_FRACTION * opts.time_limit_s)
    cache = MapCache(problem, opts)
    failed0 = endpoint_failures(cache)
    # what follows the guard (the last search's poll, withdrawing paths) runs as slowly as
    # this preparation did: keep PREP_RESERVE times it in hand so the reply stays in time
    prep = time.perf_counter() - t_begin
    budget.deadline = t_begin + max(
        0.0, min(GUARD_FRACTION * opts.time_limit_s, opts.time_limit_s - PREP_RESERVE * prep)
    )
    answers: list[tuple[str, dict[str, np.ndarray], dict[str, str], list[str], int]] = []
    stats = PBSStats()
    if opts.method == "best":
        # prioritised first with the budget it has alone (the same answer: the floor); when it
        # plans everyone, its cost bounds PBS from the start; when not, PBS tries to plan everyone
        sub = budget.sub(opts.max_expansions)
        paths, failed, final_order, attempts = plan_prioritized(cache, sub, failed0, order)
        budget.settle(sub)
        answers.append(("prioritized", paths, failed, final_order, attempts))
    if opts.method in ("best", "pbs"):
        solved = answers and len(answers[0][2]) == len(failed0)
        bound = _soc(answers[0][1]) if solved and opts.pbs_bounded else float("inf")
        sub = budget.sub(pbs_expansions, opts.pbs_search_expansions)
        pbs_paths = plan_pbs(cache, sub, failed0, stats, bound)
        budget.settle(sub)
        if pbs_paths is not None:
            answers.append(("pbs", pbs_paths, dict(failed0), [], stats.nodes))
    if opts.method == "prioritized" or not answers:
        sub = budget.sub(max(0, budget.expansions - opts.aside_expansions))  # not the layer's
        paths, failed, final_order, attempts = plan_prioritized(cache, sub, failed0, order)
        budget.settle(sub)
        answers.append(("prioritized", paths, failed, final_order, attempts))
    if opts.aside_expansions > 0 and max(len(a[1]) for a in answers) < len(problem.agents) - len(failed0):
        # nobody planned everyone: let robots step aside and come back (its own budget)
        sub = budget.sub(opts.aside_expansions, opts.aside_search_expansions)
        aside = plan_step_aside(cache, sub, failed0)
        budget.settle(sub)
        if aside is not None:
            answers.append(("aside", aside, dict(failed0), [], 0))
    method, paths, failed, final_order, attempts = min(answers, key=lambda a: (-len(a[1]), _soc(a[1]), a[0] != "pbs"))
    result = {k: AgentPath(k, v) for k, v in paths.items()}
    return PlanResult(
        result,
        failed,
        time.perf_counter() - t_begin,
        final_order,
        attempts,
        budget.spent,
        method=method,
        guard_fired=budget.guard_fired,
        pbs_nodes=stats.nodes,
    )


def _soc(paths: dict[str, np.ndarray]) -> float:
    return float(sum(p[-1, 0] for p in paths.values()))
