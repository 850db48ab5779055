"""Benchmark of AA-SIPP(m) and of allocation (not collected by pytest).

    .venv/bin/python tests/bench/bench_plan.py [--quick]

Seeded random maps of disk obstacles (10-30 % blocked), 3-5 robots, start-goal distance
>= 0.3 of the side, full resolution. Tuning used seeds 0-9 of ``random_instance``; the
reported figures use the held-out seeds listed in each row (1000+). Every answer is
verified by the independent checker. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.allocation import allocate  # noqa: E402
from pipeline.checker import ObstacleMap, RobotTask, check_plan  # noqa: E402
from pipeline.planning import plan_paths  # noqa: E402
from pipeline.planning.instances import random_instance  # noqa: E402
from pipeline.planning.prioritized import PlannerOptions  # noqa: E402
from machine import describe as machine


def run_set(size: int, radius: float, seeds: range, options: PlannerOptions) -> dict:
    times, ratios, solved, robots, full, valid = [], [], 0, 0, 0, True
    for seed in seeds:
        rng = np.random.default_rng(seed)
        n = int(rng.integers(3, 6))
        cov = float(rng.uniform(0.10, 0.30))
        problem = random_instance(size, n, radius, cov, seed)
        res = plan_paths(problem, options)
        tasks = [RobotTask(a.id, a.start, a.goal, a.radius) for a in problem.agents]
        v = check_plan({k: p.points for k, p in res.paths.items()}, [t for t in tasks if t.id in res.paths],
                       ObstacleMap(problem.blocked, 1.0), 1.0,
                       robots_at_rest=[t for t in tasks if t.id in res.failed])
        valid &= not v
        times.append(res.seconds)
        robots += n
        solved += len(res.paths)
        full += not res.failed
        lb = sum(math.dist(a.start, a.goal) for a in problem.agents if a.id in res.paths)
        if lb > 0:
            ratios.append(res.sum_of_costs / lb)
    return {"median": statistics.median(times), "worst": max(times), "robots": solved / robots,
            "instances": full / len(seeds), "soc": statistics.mean(ratios) if ratios else float("nan"),
            "valid": valid, "n": len(seeds)}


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

    def __enter__(self) -> "PauseWatch":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer seeds")
    args = ap.parse_args()
    k = 4 if args.quick else 1
    # warm the numba cache so compilation is not timed
    plan_paths(random_instance(128, 2, 5.0, 0.1, 0), PlannerOptions(time_limit_s=30))
    opts = PlannerOptions(time_limit_s=10.0)
    rows = [
        ("1024², r = 60 cells", 1024, 60.0, range(1000, 1000 + 24 // k), opts),
        ("1024², r = 60, parent-only any-angle (paper)", 1024, 60.0, range(1000, 1000 + 24 // k),
         PlannerOptions(time_limit_s=10.0, max_ancestors=1)),
        ("2048², r = 60 cells", 2048, 60.0, range(2000, 2000 + 12 // k), opts),
        ("paper scale 2000² (5 µm/cell), r = 20 cells", 2000, 20.0, range(3000, 3000 + 12 // k), opts),
    ]
    print(f"Machine: {machine()}\n")
    print("| map | seeds | median s | worst s | robots solved | instances solved | SoC / Euclidean LB | checker "
          "| another thread's longest pause, p99 / max ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, size, r, seeds, o in rows:
        with PauseWatch() as watch:
            s = run_set(size, r, seeds, o)
        gaps = np.asarray(watch.gaps) * 1e3
        print(f"| {name} | {seeds.start}-{seeds.stop - 1} | {s['median']:.3f} | {s['worst']:.3f} | "
              f"{100 * s['robots']:.0f} % | {100 * s['instances']:.0f} % | {s['soc']:.3f} | "
              f"{'all valid' if s['valid'] else 'VIOLATIONS'} | {np.percentile(gaps, 99):.1f} / "
              f"{gaps.max():.0f} |", flush=True)
    print("\n| allocation + CVRP, 500 targets, 5 robots (Q_s = 40), 10 mm device, 3.3 mm working area | seconds | clusters | trips |")
    print("|---|---|---|---|")
    for seed in range(4000, 4000 + (1 if args.quick else 3)):
        rng = np.random.default_rng(seed)
        a = allocate(rng.uniform(0, 10_000, (500, 2)), np.array([[5000.0, 5000.0]]), 5, (3300.0, 3300.0),
                     time_limit_s=1.0, seed=seed)
        print(f"| seed {seed} | {a.seconds:.2f} | {len(a.clusters)} | {len(a.trips)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
