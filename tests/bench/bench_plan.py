"""Benchmark of the planner (PBS and AA-SIPP(m)) and of allocation (not collected by pytest).

    .venv/bin/python tests/bench/bench_plan.py [--quick]

Rows, every answer verified by the independent checker:

* cold start: a fresh interpreter with an empty numba cache plans a 1024² instance
  (``random_instance(1024, 4, 60, 0.2, 2)``); compilation (warm-up) and planning timed apart.
* the issue's worlds: 20 % disk obstacles, 5 robots, r = 60 cells at 1024² scaled with the
  grid, at 128², 256², 512², 1024² (held-out seeds 5000+).
* tight passages: ``door_instance`` (two walls, doors 31 cells high) for robots of radius
  15.5 (doors exactly 2r), 15.495 (2r + 0.01) and 15.505 (2r - 0.01: nothing may pass);
  held-out seeds 6000+.
* the earlier mixed set: 1024², 3-5 robots, 10-30 % coverage (seeds 1000-1023).

``--diagnose FIRST LAST`` instead prints, for the issue's 1024² worlds of those seeds, why
robots go unsolved: prioritised planning and ``best`` with the wall-clock guard lifted (the
work budgets alone), each unplanned robot's cause (see :func:`cause`) and the pairs whose
goal overlaps another's start (one must leave before the other can arrive).

Per method (``prioritized`` = AA-SIPP(m) alone, ``pbs`` = Priority-Based Search falling
back to it, ``best`` = both, the better answer; the default): robots solved, instances
fully solved, median / worst planning seconds, sum of costs over the Euclidean lower bound
(sum of straight-line distances of the solved robots), and over the prioritised planner's
on the instances both solve in full (median, worst), and how many instances are within 5 %
of the best method, and the sum of costs over the lowest any method found (per instance
solved in full; median, worst). Tuning used seeds 0-9 of ``random_instance`` (1024², 4 robots) and
seeds 0-1 of ``door_instance`` (``TUNING_SEEDS``); the reported seeds are held out. The reference C++ planner
is not available here: the comparison is between our own methods and the lower bound.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import describe as machine  # noqa: E402
from oetdm.pipeline.allocation import allocate  # noqa: E402
from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan  # noqa: E402
from oetdm.pipeline.planning import PlannerOptions, plan_paths, warm_up  # noqa: E402
from oetdm.pipeline.planning.instances import door_instance, random_instance  # noqa: E402

METHODS = ("prioritized", "pbs", "best")
#: Instances the planner was tuned on (never reported): ``random_instance(1024, n, 60, 0.2,
#: seed)`` for n = 4 and 5 robots, and ``door_instance`` seeds 0-1; the goal bound on
#: 8200-8211 and the diagnosis on 8100-8130. Every set below uses other seeds (5000+,
#: 6000+, 1000+; held out once: 7000-7015, 9100-9115, 9300-9315). The step-aside layer was
#: developed on 8100-8130 and on 128² worlds (r = 7.5) of seeds 20000-20149.
TUNING_SEEDS = {
    "random_instance(1024, 4 or 5, 60, 0.2)": range(0, 10),
    "door_instance": range(0, 2),
    "random_instance(1024, 5, 60, 0.2), goal bound and --diagnose": (range(8200, 8212), range(8100, 8131)),
}

COLD = r"""
import json, time
t = time.perf_counter()
from oetdm.pipeline.planning import PlannerOptions, plan_paths, warm_up
from oetdm.pipeline.planning.instances import random_instance
w = warm_up()
r = plan_paths(random_instance(1024, 4, 60.0, 0.2, 2), PlannerOptions(time_limit_s=10.0))
print(json.dumps({"warm_s": w, "seconds": r.seconds, "planned": len(r.paths), "robots": 4,
                  "guard": r.guard_fired, "total_s": time.perf_counter() - t}))
"""


def cold_start() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_CACHE_DIR=tmp)
        out = subprocess.run([sys.executable, "-c", COLD], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def valid(problem, res) -> bool:
    tasks = [RobotTask(a.id, a.start, a.goal, a.radius) for a in problem.agents]
    v = check_plan(
        {k: p.points for k, p in res.paths.items()},
        [t for t in tasks if t.id in res.paths],
        ObstacleMap(problem.blocked, 1.0),
        1.0,
        working_area=problem.area,
        robots_at_rest=[t for t in tasks if t.id in res.failed],
    )
    return not v


def run_set(problems: list, time_limit: float = 10.0) -> dict[str, dict]:
    """Every method on every problem; per-method summary."""
    runs = {m: [] for m in METHODS}
    for problem in problems:
        for m in METHODS:
            c0 = time.thread_time()
            res = plan_paths(problem, PlannerOptions(method=m, time_limit_s=time_limit))
            res.cpu = time.thread_time() - c0  # this thread's CPU: less load-dependent
            runs[m].append((problem, res, valid(problem, res)))
    out = {}
    n = len(problems)
    for m in METHODS:
        rows = runs[m]
        robots = sum(len(p.agents) for p in problems)
        lb_ratio, vs_pri, vs_best, near_best = [], [], [], 0
        for k, (p, res, _) in enumerate(rows):
            lb = sum(math.dist(a.start, a.goal) for a in p.agents if a.id in res.paths)
            if lb > 0:
                lb_ratio.append(res.sum_of_costs / lb)
            full = {mm: not runs[mm][k][1].failed for mm in METHODS}
            if not res.failed and full["prioritized"]:
                vs_pri.append(res.sum_of_costs / runs["prioritized"][k][1].sum_of_costs)
            done = [mm for mm in METHODS if full[mm]]
            if not res.failed and done:
                best = min(runs[mm][k][1].sum_of_costs for mm in done)
                near_best += res.sum_of_costs <= 1.05 * best + 1e-9
                vs_best.append(res.sum_of_costs / best)
        secs = [r.seconds for _, r, _ in rows]
        cpu = [r.cpu for _, r, _ in rows]
        out[m] = {
            "robots": sum(len(r.paths) for _, r, _ in rows) / max(robots, 1),
            "instances": sum(not r.failed for _, r, _ in rows),
            "n": n,
            "median": statistics.median(secs),
            "worst": max(secs),
            "cpu": (statistics.median(cpu), max(cpu)),
            "lb": statistics.mean(lb_ratio) if lb_ratio else float("nan"),
            "vs_pri": (statistics.median(vs_pri), max(vs_pri)) if vs_pri else (float("nan"),) * 2,
            "vs_best": (statistics.median(vs_best), max(vs_best)) if vs_best else (float("nan"),) * 2,
            "near_best": near_best,
            "guard": sum(r.guard_fired for _, r, _ in rows),
            "valid": all(v for _, _, v in rows),
        }
    return out


class PauseWatch:
    """A Python thread ticking every millisecond beside the planner, as the pattern ticks
    do in the daemon: the longest gap between its ticks is how long planning kept it from
    the interpreter (the numba kernels release the GIL)."""

    def __init__(self) -> None:
        self.gaps: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True)

    def _tick(self) -> None:
        last = time.perf_counter()
        while not self._stop.is_set():
            time.sleep(0.001)
            now = time.perf_counter()
            self.gaps.append(now - last)
            last = now

    def __enter__(self) -> PauseWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def cause(reason: str) -> str:
    """The class of a ``PlanResult.failed`` reason."""
    if reason.startswith(("start ", "goal ")):
        return "endpoint"
    if "work budget" in reason or "search budget" in reason:
        return "work budget"
    if "wall-clock" in reason:
        return "guard"
    if reason.startswith("withdrawn"):
        return "withdrawn (crosses a robot left at its start)"
    if "no collision-free path" in reason:
        return "no order works (re-planning and parking exhausted)"
    return reason


def goal_on_start(problem) -> list[str]:
    """Pairs "a>b" where a's goal disk overlaps b's start disk."""
    return [
        f"{a.id}>{b.id}"
        for a in problem.agents
        for b in problem.agents
        if a.id != b.id and math.dist(a.goal, b.start) < a.radius + b.radius
    ]


def diagnose(first: int, last: int) -> None:
    """Why robots go unsolved on the issue's 1024² worlds of seeds ``first``..``last``."""
    problems, used = issue_worlds(1024, range(first, last + 1))
    print(
        "| seed | prioritised planned | best planned (by) | causes (prioritised) | goal on start | CPU s pri / best |"
    )
    print("|---|---|---|---|---|---|")
    tally: dict[str, int] = {}
    for seed, problem in zip(used, problems):
        out = {}
        for m in ("prioritized", "best"):
            c0 = time.thread_time()
            res = plan_paths(problem, PlannerOptions(method=m, time_limit_s=3600.0))
            out[m] = (res, time.thread_time() - c0)
        pri, best = out["prioritized"][0], out["best"][0]
        causes = sorted({cause(v) for v in pri.failed.values()})
        for c in causes:
            tally[c] = tally.get(c, 0) + 1
        n = len(problem.agents)
        print(
            f"| {seed} | {len(pri.paths)}/{n} | {len(best.paths)}/{n} ({best.method}) | {'; '.join(causes) or '-'} "
            f"| {' '.join(goal_on_start(problem)) or '-'} | {out['prioritized'][1]:.2f} / {out['best'][1]:.2f} |",
            flush=True,
        )
    print("\ninstances per cause (prioritised):", tally or "none")


def issue_worlds(size: int, seeds: range) -> tuple[list, list[int]]:
    problems, used = [], []
    for seed in seeds:
        try:
            problems.append(random_instance(size, 5, 60.0 * size / 1024, 0.2, seed))
            used.append(seed)
        except RuntimeError:
            continue
    return problems, used


def mixed_worlds(seeds: range) -> tuple[list, list[int]]:
    problems = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        n = int(rng.integers(3, 6))
        problems.append(random_instance(1024, n, 60.0, float(rng.uniform(0.10, 0.30)), seed))
    return problems, list(seeds)


def print_rows(name: str, seeds: list[int], problems: list, time_limit: float = 10.0) -> None:
    with PauseWatch() as watch:
        summary = run_set(problems, time_limit)
    gaps = np.asarray(watch.gaps) * 1e3
    pause = f"{np.percentile(gaps, 99):.1f} / {gaps.max():.0f}"
    label = f"{seeds[0]}-{seeds[-1]} ({len(seeds)})" if seeds else "-"
    for m in METHODS:
        s = summary[m]
        vp, vb = s["vs_pri"], s["vs_best"]
        print(
            f"| {name} | {label} | {m} | {100 * s['robots']:.0f} % | {s['instances']}/{s['n']} | "
            f"{s['median']:.3f} | {s['worst']:.3f} | {s['cpu'][0]:.3f} / {s['cpu'][1]:.3f} | {s['lb']:.3f} | {vp[0]:.3f} / {vp[1]:.3f} | "
            f"{vb[0]:.3f} / {vb[1]:.3f} | "
            f"{s['near_best']}/{s['n']} | {s['guard']} | {'all valid' if s['valid'] else 'VIOLATIONS'} | {pause} |",
            flush=True,
        )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer seeds")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-start row")
    ap.add_argument("--seeds", type=int, default=12, help="seeds per set (the mixed set: twice)")
    ap.add_argument(
        "--only", choices=("issue", "doors", "mixed", "alloc"), action="append", help="run only these sets (repeatable)"
    )
    ap.add_argument(
        "--sizes", type=int, nargs="+", default=[128, 256, 512, 1024], help="grid sizes of the issue's worlds"
    )
    ap.add_argument(
        "--limit",
        type=float,
        default=10.0,
        help="time_limit_s, the wall-clock guard (s); a large one shows the work-limited answers",
    )
    ap.add_argument(
        "--issue-seed", type=int, default=None, help="first seed of the issue's worlds (default 5000 + grid size)"
    )
    ap.add_argument("--diagnose", type=int, nargs=2, metavar=("FIRST", "LAST"), help="why robots go unsolved")
    args = ap.parse_args()
    if args.diagnose:
        print(f"Machine: {machine()}\n")
        warm_up()
        diagnose(*args.diagnose)
        return 0
    n_seeds = max(1, args.seeds // 3) if args.quick else args.seeds
    only = set(args.only or ("issue", "doors", "mixed", "alloc"))
    print(f"Machine: {machine()}\n")
    if not args.no_cold:
        c = cold_start()
        print(
            "| cold start (empty numba cache), 1024², 4 robots, seed 2 | warm-up (compile) s | plan s "
            "| limit s | robots planned | guard fired |"
        )
        print("|---|---|---|---|---|---|")
        print(
            f"| fresh interpreter | {c['warm_s']:.1f} | {c['seconds']:.3f} | 10 | {c['planned']}/{c['robots']} "
            f"| {c['guard']} |\n",
            flush=True,
        )
    warm_up()
    print(
        "| set | seeds | method | robots solved | instances solved | median s | worst s "
        "| CPU s, median / worst | SoC / LB "
        "| SoC / prioritised, median / worst | SoC / best of the methods, median / worst "
        "| within 5 % of best | guard fired | checker "
        "| another thread's longest pause (whole set), p99 / max ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes if "issue" in only else ():
        first = 5000 + size if args.issue_seed is None else args.issue_seed
        problems, used = issue_worlds(size, range(first, first + n_seeds))
        print_rows(f"{size}², 20 %, 5 robots, r = {60 * size / 1024:g}", used, problems, args.limit)
    for r, label in ((15.5, "2r"), (15.495, "2r + 0.01"), (15.505, "2r - 0.01")) if "doors" in only else ():
        seeds = list(range(6000, 6000 + n_seeds))
        problems = [door_instance(256, 4, r, s, door_cells=31) for s in seeds]
        print_rows(f"doors of 31 cells = {label}, 256², 4 robots, r = {r:g}", seeds, problems, args.limit)
    if "mixed" in only:
        problems, used = mixed_worlds(range(1000, 1000 + 2 * n_seeds))
        print_rows("1024², 10-30 %, 3-5 robots, r = 60", used, problems, args.limit)
    if "alloc" not in only:
        return 0
    print(
        "\n| allocation + CVRP, 500 targets, 5 robots (Q_s = 40), 10 mm device, 3.3 mm working area | seconds | clusters | trips |"
    )
    print("|---|---|---|---|")
    for seed in range(4000, 4000 + (1 if args.quick else 3)):  # noqa: B007
        rng = np.random.default_rng(seed)
        a = allocate(
            rng.uniform(0, 10_000, (500, 2)),
            np.array([[5000.0, 5000.0]]),
            5,
            (3300.0, 3300.0),
            time_limit_s=1.0,
            seed=seed,
        )
        print(f"| seed {seed} | {a.seconds:.2f} | {len(a.clusters)} | {len(a.trips)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
