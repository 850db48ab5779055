"""Kernels are compiled before any plan is timed: warm-up covers every signature real
plans use, and a cold start (empty numba cache) still plans a 1024² instance in full
within its limit. Both run in a fresh interpreter (a test process has compiled
kernels already)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import json, sys, time
import numpy as np
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, plan_paths, warm_up
from oetdm.pipeline.planning import cspace, heap, heuristic, intervals, sipp
from oetdm.pipeline.planning.instances import random_instance

def signatures():
    out = {}
    for mod in (cspace, heap, heuristic, intervals, sipp):
        for name, obj in vars(mod).items():
            if hasattr(obj, "signatures") and getattr(obj, "__module__", "") == mod.__name__:
                out[mod.__name__ + "." + name] = len(obj.signatures)
    return out

t0 = time.perf_counter()
warm_s = warm_up()
before = signatures()
size, robots, limit = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
problems = [random_instance(size, robots, 60.0 * size / 1024, 0.2, int(sys.argv[4]))]
if sys.argv[5] == "many":
    corridor = np.ones((31, 100), bool); corridor[10:21, 2:98] = False
    swap = np.ones((30, 140), bool); swap[8:22, 5:135] = False
    problems += [
        GridProblem(corridor, (AgentSpec("a", (9.5, 15.5), (90.5, 15.5), 5.5),)),
        GridProblem(corridor, (AgentSpec("a", (9, 15), (90, 15), 6),)),          # ints, unplannable
        GridProblem(swap, (AgentSpec("a", (15.5, 15.0), (124.5, 15.0), 5.0),
                           AgentSpec("b", (124.5, 15.0), (15.5, 15.0), 5.0))),
    ]
results = []
for k, p in enumerate(problems):
    for method in (("best", "prioritized", "pbs") if k else ("best",)):
        r = plan_paths(p, PlannerOptions(time_limit_s=limit, method=method))
        results.append({"planned": len(r.paths), "robots": len(p.agents), "seconds": r.seconds,
                        "guard": r.guard_fired})
print(json.dumps({"warm_s": warm_s, "new": {k: v - before.get(k, 0) for k, v in signatures().items()
                                            if v != before.get(k, 0)},
                  "results": results, "limit": limit}))
"""


def _probe(env_extra: dict, *args: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_extra)
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *args], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_warm_up_compiles_every_signature_that_plans_use():
    report = _probe({}, "256", "4", "600", "1003", "many")
    assert report["new"] == {}, f"compiled inside a plan after warm-up: {report['new']}"
    assert [r["planned"] for r in report["results"]][:1] == [4]


@pytest.mark.slow
def test_cold_start_plans_every_robot_of_a_1024_instance_within_its_limit(tmp_path):
    """Empty numba cache (as after an install or an edit): compilation happens in
    warm-up, outside the plan's 10 s limit."""
    report = _probe({"NUMBA_CACHE_DIR": str(tmp_path / "numba")}, "1024", "4", "10", "2", "one")
    assert list((tmp_path / "numba").rglob("*.nbi")), "the probe did not use the empty cache"
    (res,) = report["results"]
    assert res["planned"] == res["robots"] == 4
    assert res["seconds"] <= report["limit"] and not res["guard"]
    assert report["new"] == {}
