"""Priority-Based Search above the SIPP kernel: exact contact test, valid answers, and
sums of costs no worse than prioritised planning."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.planning import PlannerOptions, plan_paths
from oetdm.pipeline.planning.conflicts import first_contact
from oetdm.pipeline.planning.instances import door_instance, random_instance
from plan_checks import plan_violations


def _random_path(rng) -> np.ndarray:
    n = int(rng.integers(1, 5))
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 4.0, n - 1))]) if n > 1 else np.zeros(1)
    return np.column_stack([t, rng.uniform(0, 10, (n, 2))])


def test_first_contact_matches_dense_sampling():
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(400):
        pa, pb = _random_path(rng), _random_path(rng)
        rr = float(rng.uniform(0.5, 3.0))
        ts = np.linspace(0.0, max(pa[-1, 0], pb[-1, 0]) + 1.0, 4001)
        da = np.column_stack([np.interp(ts, pa[:, 0], pa[:, 1]), np.interp(ts, pa[:, 0], pa[:, 2])])
        db = np.column_stack([np.interp(ts, pb[:, 0], pb[:, 1]), np.interp(ts, pb[:, 0], pb[:, 2])])
        d = np.hypot(*(da - db).T)
        t = first_contact(pa, pb, rr)
        if (d < rr - 1e-3).any():
            hits += 1
            assert t is not None and t <= ts[np.argmax(d < rr - 1e-3)] + 1e-9
        if t is not None:
            assert d[np.searchsorted(ts, t)] < rr + 0.02  # at (just after) t they are in contact
        if d.min() > rr + 1e-3:
            assert t is None
    assert hits > 50


@pytest.mark.parametrize(
    "make",
    [lambda: door_instance(128, 3, 7.5, 0), lambda: random_instance(256, 4, 15.0, 0.2, 1)],
    ids=["doors", "disks"],
)
def test_pbs_and_best_are_valid_and_no_costlier_than_prioritised(make):
    problem = make()
    res = {m: plan_paths(problem, PlannerOptions(method=m, time_limit_s=600.0)) for m in ("prioritized", "pbs", "best")}
    for m, r in res.items():
        assert plan_violations(problem, r) == [], m
        assert r.failed == {} and not r.guard_fired, m
    assert res["best"].sum_of_costs <= min(r.sum_of_costs for r in res.values()) + 1e-9
    assert res["best"].sum_of_costs <= res["prioritized"].sum_of_costs


def test_pbs_finds_a_cheaper_answer_than_the_fixed_order_on_the_doors():
    """Tuning instance (door seed 0), on the fine lattice alone: prioritised planning's
    order costs 466 time units, PBS's priority tree finds 412 (more than 5 % lower). (With
    the coarse lattice first, the default, prioritised planning finds 411 itself.)"""
    problem = door_instance(128, 3, 7.5, 0)
    fine = {"time_limit_s": 600.0, "lattice_step": 1}
    pri = plan_paths(problem, PlannerOptions(method="prioritized", **fine))
    best = plan_paths(problem, PlannerOptions(method="best", **fine))
    assert best.method == "pbs" and best.sum_of_costs < 0.95 * pri.sum_of_costs


@pytest.mark.parametrize(
    "make",
    [lambda: door_instance(128, 3, 7.5, 0), lambda: random_instance(256, 4, 15.0, 0.2, 1)],
    ids=["doors", "disks"],
)
def test_unbounded_best_is_the_better_of_prioritised_and_pbs_alone(make):
    """``pbs_bounded=False``: PBS inside ``best`` runs as it does alone, so ``best`` costs no
    more than either method alone (the bounded default only promises prioritised's)."""
    problem = make()
    opts = {"time_limit_s": 600.0}
    alone = {m: plan_paths(problem, PlannerOptions(method=m, **opts)) for m in ("prioritized", "pbs")}
    best = plan_paths(problem, PlannerOptions(method="best", pbs_bounded=False, **opts))
    assert plan_violations(problem, best) == [] and best.failed == {} and not best.guard_fired
    assert best.sum_of_costs <= min(r.sum_of_costs for r in alone.values()) + 1e-9
    if alone["pbs"].failed == {} and alone["pbs"].sum_of_costs < alone["prioritized"].sum_of_costs:
        assert best.method == "pbs"
