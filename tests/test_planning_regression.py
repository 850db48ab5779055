"""Guards for speed-ups of the planner: same answers, no dearer ones, always valid.

Seeded small worlds of the issue's kind (256², 20 % disks, 5 robots, r = 15: the 1024²
worlds scaled down, planned in well under a second each). A change meant only to make
planning cheaper must keep every answer deterministic and checker-valid, plan as many
robots and not raise the sum of costs pinned here (measured on ``eb75411``); a change that
lowers a pinned sum should update it, and say so.
"""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.planning import PlannerOptions, plan_paths
from oetdm.pipeline.planning.instances import random_instance
from plan_checks import plan_violations

#: (seed, method) -> (robots planned, sum of costs) on ``random_instance(256, 5, 15, 0.2, seed)``
PINNED = {
    (0, "prioritized"): (5, 1474.0457558898024),
    (0, "pbs"): (5, 1140.616682235384),
    (0, "best"): (5, 1140.616682235384),
    (1, "prioritized"): (5, 977.0892155358661),
    (1, "pbs"): (5, 676.9984920561145),
    (1, "best"): (5, 676.9984920561145),
    (2, "prioritized"): (5, 1323.657893464077),
    (2, "pbs"): (5, 1323.657893464077),
    (2, "best"): (5, 1323.657893464077),
    (3, "prioritized"): (5, 724.5254614208899),
    (3, "pbs"): (5, 724.52546142089),
    (3, "best"): (5, 724.5254614208899),
}


@pytest.mark.parametrize(("seed", "method"), sorted(PINNED))
def test_answers_stay_deterministic_valid_and_no_dearer(seed, method):
    problem = random_instance(256, 5, 15.0, 0.2, seed)
    opts = PlannerOptions(method=method, time_limit_s=600.0)  # the work budgets decide
    first = plan_paths(problem, opts)
    again = plan_paths(problem, opts)
    assert not first.guard_fired and not again.guard_fired
    assert sorted(first.paths) == sorted(again.paths)
    for k in first.paths:
        assert np.array_equal(first.paths[k].points, again.paths[k].points), k
    assert first.expansions == again.expansions
    assert plan_violations(problem, first) == []
    robots, soc = PINNED[(seed, method)]
    assert len(first.paths) >= robots
    assert first.sum_of_costs <= soc + 1e-6
