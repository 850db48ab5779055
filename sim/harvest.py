"""The cell-harvesting study (seed paper III.B, Fig. 5): journey success against free space.

Environments (:mod:`sim.harvest_env`): a 1 cm × 1 cm device on a coarse occupancy grid
(5 µm cells by default) filled by the tissue model at 1 cell/µL times a dilution factor
(free space from ~2 % to ~95 %), with an empty 1 mm square at the centre where the robots
start. Targets are the environment's cells (topped up to ``min_targets`` when dilution
leaves fewer; at most ``max_targets``, the other cells stay obstacles). For m = 1..5
robots of 200 µm, as on the rig: k-means clusters that fit one field of view and the
OR-Tools CVRP over them from the start square (:func:`pipeline.allocation.allocate`,
capacity Q = 8 per robot), trips of several targets per robot, and the group kept in one
3.3 mm field of view that follows it (:mod:`sim.harvest_group`). Journeys: every robot's
leg in every round — to a target, to an idle Poisson-disk goal, a transit hop, or back to
its start slot. Outcome per journey: ``success``, ``invalid_start``, ``invalid_goal`` (the
disk at the endpoint meets an obstacle, another robot's endpoint or leaves the view),
``out_of_view`` (the robot could not be kept in the group's view), ``planning_failure``,
``time_limit`` or ``check_failed``.

Outputs: ``journeys.csv`` (one row per journey), ``summary.csv`` (rates per dilution and
robot count — exactly what the plot shows) and ``harvest.png``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
from oetdm.sim.harvest_env import (
    FULL_DILUTIONS,
    KINDS,
    OUTCOMES,
    QUICK,
    QUICK_DILUTIONS,
    Environment,
    Journey,
    StudySettings,
    Task,
    build_environment,
    start_slots,
)
from oetdm.sim.tissue.model import TissueModel, TissueModelError, default_model_path


def __getattr__(name: str):
    """``GroupRun`` and ``run_task`` load on first use: the study's engine imports
    scikit-learn and OR-Tools, which the command line (every ``oetdm`` call registers this
    module's options) must not pay for."""
    if name in ("GroupRun", "run_task"):
        from oetdm.sim import harvest_group

        return getattr(harvest_group, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FAILURE_GROUPS",
    "FULL_DILUTIONS",
    "KINDS",
    "OUTCOMES",
    "QUICK",
    "QUICK_DILUTIONS",
    "Environment",
    "Journey",
    "StudySettings",
    "Task",
    "build_environment",
    "start_slots",
]

FAILURE_GROUPS = {
    "invalid start or goal": ("invalid_start", "invalid_goal"),
    "out of the field of view": ("out_of_view",),
    "planning failure": ("planning_failure", "check_failed"),
    "time limit": ("time_limit",),
}


# -- the sweep -----------------------------------------------------------------------
def tasks_for(s: StudySettings) -> list[Task]:
    return [Task(d, e, m) for d in s.dilutions for e in range(s.environments) for m in s.robots]


def run_sweep(
    model: TissueModel, s: StudySettings, workers: int = 2, dask_address: str | None = None, progress: bool = True
) -> list[Journey]:
    """Every task of the study, on a local process pool (``workers``; 0 = in this
    process) or on a Dask cluster at ``dask_address``; journeys sorted by task."""
    import json

    from oetdm.sim.harvest_group import run_task
    from tqdm import tqdm

    model_json = json.dumps(model.to_json())
    tasks = tasks_for(s)
    bar = tqdm(total=len(tasks), desc="harvest", unit="task", disable=not progress, file=sys.stderr)
    results: list[Journey] = []
    if dask_address is not None:
        from dask.distributed import Client, as_completed

        with Client(dask_address) as client:
            mj = client.scatter(model_json, broadcast=True)
            futures = [client.submit(run_task, t, mj, s, pure=False) for t in tasks]
            for f in as_completed(futures):
                results += f.result()
                bar.update()
    elif workers <= 0:
        for t in tasks:
            results += run_task(t, model_json, s)
            bar.update()
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as done

        # "spawn": forking a process that already runs solver/numba threads can deadlock
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for f in done([pool.submit(run_task, t, model_json, s) for t in tasks]):
                results += f.result()
                bar.update()
    bar.close()
    results.sort(key=lambda j: (-j.dilution, j.env, j.n_robots, j.round, j.robot))
    return results


# -- tables and plot -----------------------------------------------------------------
def write_journeys(path: Path, journeys: list[Journey]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, [f.name for f in fields(Journey)])
        w.writeheader()
        w.writerows(asdict(j) for j in journeys)


def read_journeys(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@dataclass
class SummaryRow:
    """Journeys of one dilution and robot count, pooled over environments."""

    dilution: float
    n_robots: int
    free_space: float  # mean over the environments
    journeys: int
    successes: int
    counts: dict

    @property
    def success_rate(self) -> float:
        return self.successes / self.journeys if self.journeys else float("nan")


def summarize(rows: list[dict]) -> list[SummaryRow]:
    """Rates per (dilution, robots) from journey rows (CSV dicts or :class:`Journey`)."""
    groups: dict[tuple[float, int], list[dict]] = defaultdict(list)
    free: dict[float, dict[int, float]] = defaultdict(dict)
    for r in rows:
        r = asdict(r) if isinstance(r, Journey) else r
        d, m = float(r["dilution"]), int(r["n_robots"])
        groups[(d, m)].append(r)
        free[d][int(r["env"])] = float(r["free_space"])
    out = []
    for (d, m), g in sorted(groups.items(), key=lambda kv: (-kv[0][0], kv[0][1])):
        c = Counter(r["outcome"] for r in g)
        out.append(
            SummaryRow(d, m, float(np.mean(list(free[d].values()))), len(g), c["success"], {o: c[o] for o in OUTCOMES})
        )
    return out


def write_summary(path: Path, summary: list[SummaryRow]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["dilution", "n_robots", "free_space", "journeys", "successes", "success_rate", *OUTCOMES])
        for r in summary:
            w.writerow(
                [
                    r.dilution,
                    r.n_robots,
                    round(r.free_space, 5),
                    r.journeys,
                    r.successes,
                    round(r.success_rate, 4),
                    *(r.counts[o] for o in OUTCOMES),
                ]
            )


def failure_shares(summary: list[SummaryRow], n_robots: int) -> dict[str, float]:
    """Share of each failure group among all failures of ``n_robots`` (pooled)."""
    tot: Counter[str] = Counter()
    for r in summary:
        if r.n_robots == n_robots:
            for g, members in FAILURE_GROUPS.items():
                tot[g] += sum(r.counts[o] for o in members)
    n = sum(tot.values())
    return {g: (tot[g] / n if n else 0.0) for g in FAILURE_GROUPS}


def by_kind(rows: list[dict] | list[Journey]) -> dict[tuple[int, str], Counter]:
    """Outcome counts per (robots, journey kind), from journey rows (CSV dicts or
    :class:`Journey`): which legs fail, and why, as robots are added."""
    out: dict[tuple[int, str], Counter] = defaultdict(Counter)
    for r in rows:
        r = asdict(r) if isinstance(r, Journey) else r
        out[(int(r["n_robots"]), r["kind"])][r["outcome"]] += 1
    return dict(out)


def plot_study(summary: list[SummaryRow], path: Path | None = None):
    """Fig. 5 analogue: success rate vs free space per robot count (left) and the share
    of failure causes per robot count (right). Returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    robots = sorted({r.n_robots for r in summary})
    for m in robots:
        rows = sorted((r for r in summary if r.n_robots == m), key=lambda r: r.free_space)
        ax.plot(
            [100 * r.free_space for r in rows],
            [100 * r.success_rate for r in rows],
            "o-",
            label=f"{m} robot{'s' if m > 1 else ''}",
            gid=f"robots-{m}",
        )
    ax.set_xlabel("free space (%)")
    ax.set_ylabel("successful journeys (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("journey success vs free space")
    bottom = np.zeros(len(robots))
    colours = {
        "invalid start or goal": "tab:red",
        "out of the field of view": "tab:purple",
        "planning failure": "tab:orange",
        "time limit": "tab:gray",
    }
    for g in FAILURE_GROUPS:
        vals = np.array([100 * failure_shares(summary, m)[g] for m in robots])
        bx.bar([str(m) for m in robots], vals, bottom=bottom, label=g, color=colours[g], gid=f"fail-{g}")
        bottom += vals
    bx.set_xlabel("robots")
    bx.set_ylabel("share of failures (%)")
    bx.set_title("failure causes")
    bx.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=90)
    return fig


# -- command line --------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``oetdm sim harvest``."""
    p.add_argument("--out", type=Path, required=True, help="output directory (journeys.csv, summary.csv, harvest.png)")
    p.add_argument("--model", type=Path, default=None, help="tissue model JSON (default: the shipped model)")
    p.add_argument("--quick", action="store_true", help="5 dilutions, 1 environment each, 30 targets")
    p.add_argument("--dilutions", type=float, nargs="+", default=None, help="dilution factors of 1 cell/µL")
    p.add_argument("--robots", type=int, nargs="+", default=None, help="robot counts (default 1..5)")
    p.add_argument("--environments", type=int, default=None, help="environments per dilution")
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="planner's guard per round, s (wall clock; the only budget not counted in work)",
    )
    p.add_argument("--capacity", type=int, default=None, help="targets per robot per trip (default 8)")
    p.add_argument(
        "--cvrp-solutions",
        type=int,
        default=None,
        help="CVRP local-search budget in solutions (default 200; deterministic)",
    )
    p.add_argument("--workers", type=int, default=2, help="local processes (0: in this process)")
    p.add_argument("--dask", metavar="SCHEDULER_ADDRESS", default=None, help="run on this Dask cluster instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def settings_from_args(args: argparse.Namespace) -> StudySettings:
    s = StudySettings(seed=args.seed)
    if args.quick:
        s = replace(s, **QUICK)
    if args.dilutions is not None:
        if any(not (0 < d <= 1) for d in args.dilutions):
            raise ValueError("dilution factors must be in (0, 1]")
        s = replace(s, dilutions=tuple(args.dilutions))
    if args.robots is not None:
        if any(not (1 <= m <= 9) for m in args.robots):
            raise ValueError("robot counts must be between 1 and 9")
        s = replace(s, robots=tuple(sorted(set(args.robots))))
    if args.environments is not None:
        if args.environments < 1:
            raise ValueError("--environments must be at least 1")
        s = replace(s, environments=args.environments)
    if args.time_limit is not None:
        if not args.time_limit > 0:
            raise ValueError("--time-limit must be positive")
        s = replace(s, plan_time_limit_s=args.time_limit)
    if args.capacity is not None:
        if args.capacity < 1:
            raise ValueError(f"--capacity must be at least 1 target per robot, got {args.capacity}")
        s = replace(s, capacity=args.capacity)
    if args.cvrp_solutions is not None:
        if args.cvrp_solutions < 1:
            raise ValueError(f"--cvrp-solutions must be at least 1, got {args.cvrp_solutions}")
        s = replace(s, cvrp_solutions=args.cvrp_solutions)
    return s


def run(args: argparse.Namespace) -> int:
    """Run the study and write its CSVs and plot; 0 on success, 2 on bad input."""
    try:
        s = settings_from_args(args)
        model = TissueModel.load(args.model or default_model_path())
        model.check_concentration(s.concentration)
    except (ValueError, TissueModelError) as exc:
        print(f"oetdm sim harvest: error: {exc}", file=sys.stderr)
        return 2
    if args.dask is not None:
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            print(
                "oetdm sim harvest: error: --dask needs dask[distributed] (pip install 'oetdm[cluster]')",
                file=sys.stderr,
            )
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    journeys = run_sweep(model, s, args.workers, args.dask, not args.no_progress)
    wall = time.perf_counter() - t0
    write_journeys(args.out / "journeys.csv", journeys)
    summary = summarize(read_journeys(args.out / "journeys.csv"))
    write_summary(args.out / "summary.csv", summary)
    plot_study(summary, args.out / "harvest.png")
    print(f"{len(journeys)} journeys in {wall:.1f} s ({wall / max(len(journeys), 1) * 1000:.0f} ms each) -> {args.out}")
    for r in summary:
        print(
            f"  dilution {r.dilution:<5g} free {100 * r.free_space:5.1f} %  robots {r.n_robots}  "
            f"{r.successes:3d}/{r.journeys:<3d} success {100 * r.success_rate:5.1f} %"
        )
    timed = sum(j.outcome == "time_limit" for j in journeys)
    print(
        f"  {timed} journeys reached the planner's wall-clock guard ({s.plan_time_limit_s:g} s); "
        + (
            "every other budget is counted in work, so these numbers repeat on any machine"
            if timed == 0
            else "those rows may differ on a machine with another load"
        )
    )
    for m in s.robots:
        sh = failure_shares(summary, m)
        print(f"  failures with {m} robot(s): " + ", ".join(f"{g} {100 * v:.0f} %" for g, v in sh.items()))
    kinds = by_kind(journeys)
    for (m, kind), c in sorted(kinds.items()):
        n = sum(c.values())
        print(
            f"  {m} robot(s), {kind:<7} legs: {c['success']:4d}/{n:<4d} success; "
            + ", ".join(f"{o} {c[o]}" for o in OUTCOMES[1:] if c[o])
        )
    return 0
