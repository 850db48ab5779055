"""The autonomous tasks' success rate on seeds the tests do not use: closed-loop swaps with
3 and 5 robots, and harvests to one depot, each a whole run on the simulated rig
(calibration, detection, planning, execution in real time). Prints one table per task with
the machine it ran on, and the cause of each failed run.

    python tests/bench/bench_missions.py                      # 20 seeds from 100, 3 and 5 robots
    python tests/bench/bench_missions.py --seeds 8 --first 200 --robots 3 5 --harvests 4
    python tests/bench/bench_missions.py --busy 2             # two busy processes beside it
    python tests/bench/bench_missions.py --lockstep           # on simulated time

Seeds 1-3 are the tests' own and are refused; a run takes 1-3 minutes in real time. With
``--lockstep`` every run is on simulated time (the world steps with the daemon's clock,
no projector window): a seed does the same at any load, and a run takes its CPU time only,
often less than its simulated time. That measures the pipeline's decisions apart from the
machine's speed; the real-time rows measure both.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import anyio
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe  # noqa: E402

TEST_SEEDS = {1, 2, 3}


def _swap(seed: int, robots: int, record: Path, gl: str = "none", lockstep: bool = False) -> dict:
    from oetdm.daemon.demo import DemoOptions, run_demo, run_lockstep_demo

    t = time.perf_counter()
    opts = DemoOptions(seed=seed, robots=robots, record=record, gl=gl)
    s = run_lockstep_demo(opts) if lockstep else anyio.run(run_demo, opts)
    errors = [sp["error_um"] for sp in s["spheres"]]
    return {
        "task": f"swap, {robots} robots",
        "seed": seed,
        "ok": s["ok"],
        "spheres": len(errors),
        "delivered": sum(e <= 15.0 for e in errors),
        "errors_um": errors,
        "recollects": len(s["recollects"]),
        "replans": len(s["replans"]),
        "robots_lost": s["robots_lost"],
        "max_lag_um": max(s["max_lag_um"].values(), default=None),
        "wall_s": time.perf_counter() - t,
        "slips": s["slips"],
        "captures": s["sphere_events"]["captured"],  # the world's truth: more than spheres = re-collects
        "replans_why": [r.get("why", "") for r in s["replans"]],
        "physics_lost_s": s["physics_time_lost_s"],
        "cause": None if s["ok"] else _cause(s),
        "sim_s": s.get("sim_s"),
        "left_out": len(s["left_out"]),  # robots with no target to swap (too few reachable)
    }


def _cause(s: dict) -> str:
    if s.get("undelivered"):
        return "; ".join(f"target {d['target']}: {d['why']}" for d in s["undelivered"])
    if s.get("error"):
        return s["error"]
    far = [sp for sp in s["spheres"] if sp["error_um"] > 15.0]
    return "; ".join(f"sphere {sp['id']} {sp['error_um']:.0f} µm from its goal" for sp in far) or "unknown"


async def _harvest_run(seed: int, robots: int, gl: str = "none", lockstep: bool = False) -> dict:
    from oetdm.daemon.clock import LoopClock
    from oetdm.daemon.engine import RunEngine
    from oetdm.daemon.harvest_run import HarvestRun
    from oetdm.daemon.run import RunSettings
    from oetdm.daemon.state import StateMachine
    from oetdm.devices.config import parse_rig_config
    from oetdm.devices.rig import open_rig, start_lockstep_world, start_world
    from oetdm.sim.layout import random_layout
    from oetdm.sim.world import World

    world = World(random_layout(seed, n_robots=robots, n_spheres=3 * robots, debris="low"), seed=seed)
    x0, y0, x1, y1 = world.working_area_um()
    depot = _free_point(world, (x0, y0, x1, y1))
    gl = "none" if lockstep else gl  # lockstep: the image straight to the world
    config = parse_rig_config({"rig": {"name": "bench", "sim": True, "seed": seed, "gl": gl}}, source="<bench>")
    rig = open_rig(config, world)
    start = world.sph_xy.copy()
    settings = RunSettings(resume_when_camera_back=True)
    clock = LoopClock().bind() if lockstep else None
    async with rig:
        if clock is not None:
            physics = start_lockstep_world(world, rig.world_lock, clock.now)
            settings = settings.for_lockstep()
        else:
            physics = start_world(world, rig.world_lock)
        try:
            engine = RunEngine(rig, StateMachine(), settings, clock=clock)
            report = await engine.run(HarvestRun(engine, [depot]))
        finally:
            physics.stop()
    errors = []
    for task in report.tasks:  # delivered ones: the world's sphere nearest each release point
        errors.append(float(np.min(np.hypot(*(world.sph_xy - task.drop).T))))
    wanted = len(report.tasks) + len(report.undelivered)
    return {
        "ok": report.ok and all(e <= 15.0 for e in errors),
        "spheres": wanted,
        "delivered": sum(e <= 15.0 for e in errors),
        "errors_um": errors,
        "recollects": len(report.recollects),
        "replans": len(report.replans),
        "robots_lost": sum(" lost:" in str(r.get("why", "")) for r in report.replans),
        "max_lag_um": max(report.max_lag_um.values(), default=None),
        "cause": None if report.ok else (report.error or "unknown"),
        "moved": int(np.sum(np.hypot(*(world.sph_xy - start).T) > 20.0)),
        # wanted targets left where they were: no robot could sit on them, or no path
        "left_out": sum("target" in e and e.get("why") != "already at a depot" for e in report.skipped),
        "sim_s": world.t_s if lockstep else None,
    }


def _free_point(world, area) -> tuple[float, float]:
    """A depot near the working area's centre, clear of debris and spheres by a robot's reach."""
    x0, y0, x1, y1 = area
    r = world.params.robot.shape.outer_radius
    best = None
    for fx in np.linspace(0.3, 0.7, 9):
        for fy in np.linspace(0.3, 0.7, 9):
            p = np.array([x0 + fx * (x1 - x0), y0 + fy * (y1 - y0)])
            clear = min(
                [float(np.min(np.hypot(*(world.sph_xy - p).T)))]
                + [float(np.min(np.hypot(*(world.rob_xy - p).T))) - r]
                + [float(np.min(np.hypot(*(d.polygon_um - p).T))) for d in world.debris]
            )
            if best is None or clear > best[0]:
                best = (clear, (float(p[0]), float(p[1])))
    return best[1]


def _harvest(seed: int, robots: int, gl: str = "none", lockstep: bool = False) -> dict:
    from oetdm.daemon.clock import run_lockstep

    t = time.perf_counter()
    out = run_lockstep(_harvest_run, seed, robots, gl, True) if lockstep else anyio.run(_harvest_run, seed, robots, gl)
    out.update(task=f"harvest, {robots} robots", seed=seed, wall_s=time.perf_counter() - t)
    return out


def _table(rows: list[dict]) -> str:
    lines = [
        "| task | runs ok | spheres delivered | median error µm | worst error µm (ok runs) | re-collects "
        "| re-plans | robots lost | left out (swap: robots; harvest: targets) "
        "| largest lag µm (median of runs) | wall s (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task in dict.fromkeys(r["task"] for r in rows):
        rs = [r for r in rows if r["task"] == task]
        errs = [e for r in rs for e in r["errors_um"]]
        ok_errs = [e for r in rs if r["ok"] for e in r["errors_um"]]
        lines.append(
            f"| {task} (seeds {', '.join(str(r['seed']) for r in rs)}) | {sum(r['ok'] for r in rs)}/{len(rs)} "
            f"| {sum(r['delivered'] for r in rs)}/{sum(r['spheres'] for r in rs)} "
            f"| {statistics.median(errs):.1f} | {max(ok_errs, default=math.nan):.1f} "
            f"| {sum(r['recollects'] for r in rs)} | {sum(r['replans'] for r in rs)} "
            f"| {sum(r['robots_lost'] for r in rs)} | {sum(r.get('left_out', 0) for r in rs)} | {_median_lag(rs)} "
            f"| {statistics.median(r['wall_s'] for r in rs):.0f} |"
        )
    failed = [r for r in rows if not r["ok"]]
    if failed:
        lines.append("")
        lines += [f"- failed: {r['task']}, seed {r['seed']}: {r['cause']}" for r in failed]
    return "\n".join(lines)


def _median_lag(rows: list[dict]) -> str:
    """The median over runs of each run's largest robot lag behind its trap (µm); a lag of
    a robot that was lost (infinite) counts as such."""
    lags = [r["max_lag_um"] for r in rows if r.get("max_lag_um") is not None]
    return f"{statistics.median(lags):.1f}" if lags else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds per robot count (default 20)")
    ap.add_argument("--first", type=int, default=100, help="first seed (default 100)")
    ap.add_argument("--robots", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--harvests", type=int, default=None, help="harvest seeds (default: as --seeds)")
    ap.add_argument("--busy", type=int, default=0, help="busy processes to run beside (python -c 'while True: pass')")
    ap.add_argument("--json", type=Path, default=None, help="also write every run's row here")
    ap.add_argument(
        "--gl",
        default="none",
        help="projector twin: none (the direct hand-over, default), egl or auto (the window, as the demo)",
    )
    ap.add_argument("--record-dir", type=Path, default=Path("runs/bench"))
    ap.add_argument("--lockstep", action="store_true", help="simulated time: the same for a seed at any load")
    a = ap.parse_args(argv)
    seeds = [s for s in range(a.first, a.first + a.seeds + len(TEST_SEEDS)) if s not in TEST_SEEDS][: a.seeds]
    n_harvest = a.seeds if a.harvests is None else a.harvests
    harvest_seeds = [
        s for s in range(a.first + 1000, a.first + 1000 + n_harvest + len(TEST_SEEDS)) if s not in TEST_SEEDS
    ][:n_harvest]
    from oetdm.daemon.logs import configure_logging
    from oetdm.daemon.scheduler import tune_interpreter_for_ticks

    configure_logging(level="error")
    tune_interpreter_for_ticks()
    a.record_dir.mkdir(parents=True, exist_ok=True)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.busy)]
    rows, loads = [], []
    try:
        time_base = "lockstep (simulated time)" if a.lockstep else f"real time, projector twin gl={a.gl}"
        print(describe(), f"; {a.busy} busy process(es) beside; {time_base}", flush=True)
        for robots in a.robots:
            for seed in seeds:
                rows.append(_swap(seed, robots, a.record_dir / f"swap_{robots}_{seed}.rrd", a.gl, a.lockstep))
                loads.append(__import__("os").getloadavg()[0])
                print(json.dumps(rows[-1]), flush=True)
        for seed in harvest_seeds:
            rows.append(_harvest(seed, 3, a.gl, a.lockstep))
            loads.append(__import__("os").getloadavg()[0])
            print(json.dumps(rows[-1]), flush=True)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    if a.json is not None:
        a.json.write_text(json.dumps(rows, indent=1))
    print()
    print(
        describe(),
        f"; {a.busy} busy process(es) beside; {time_base}; load average during the runs "
        f"{min(loads):.1f}-{max(loads):.1f} (median {statistics.median(loads):.1f})",
    )
    print(_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
