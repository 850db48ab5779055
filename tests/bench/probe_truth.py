"""The simulated world's truth sampled through one real-time run (not collected by pytest).

    python tests/bench/probe_truth.py swap 591 --robots 5 --out truth591.json
    python tests/bench/probe_truth.py harvest 1622 --out truth1622.json

A thread reads the world every ``--every`` seconds (wall) while the run goes on, without
its lock (a sample may mix two steps; good enough to follow a robot and a sphere) and
writes ``{"summary": ..., "rows": [{"t", "robots_xy", "robots_theta", "spheres_xy",
"carrier"}, ...]}``: robot poses (µm, rad), sphere centres (µm) and which robot carries
each sphere (-1: none), world time ``t`` (s). This is how the seed-591 failure was traced
(``docs/missions.md``): the run says what it believed, the rows say what happened.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import anyio

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _sample(world, rows: list[dict], stop: threading.Event, every_s: float) -> None:
    while not stop.is_set():
        rows.append(
            {
                "t": float(world.t_s),
                "robots_xy": world.rob_xy.tolist(),
                "robots_theta": world.rob_theta.tolist(),
                "spheres_xy": world.sph_xy.tolist(),
                "carrier": world.sph_carrier.tolist(),
            }
        )
        stop.wait(every_s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", choices=["swap", "harvest"])
    ap.add_argument("seed", type=int)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--every", type=float, default=0.05, help="sampling period, wall seconds (default 0.05)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)

    import oetdm.sim.world as world_module

    worlds: list = []
    made = threading.Event()
    base = world_module.World

    class Watched(base):  # type: ignore[misc, valid-type]
        """The run's world (the first one made with robots: a rig may make empty ones
        first), handed to the sampling thread as it is made."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            if not worlds and len(self.rob_xy):
                worlds.append(self)
                made.set()

    world_module.World = Watched  # the run's modules look it up when they build the world
    rows: list[dict] = []
    stop = threading.Event()

    def watch() -> None:
        while not made.wait(0.05):
            if stop.is_set():
                return
        _sample(worlds[0], rows, stop, a.every)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    try:
        if a.task == "swap":
            import oetdm.daemon.demo as demo

            demo.World = Watched
            summary = anyio.run(demo.run_demo, demo.DemoOptions(seed=a.seed, robots=a.robots, gl="none"))
        else:
            import bench_missions

            summary = anyio.run(bench_missions._harvest_run, a.seed, a.robots, "none")
    finally:
        stop.set()
        thread.join()
    a.out.write_text(json.dumps({"summary": summary, "rows": rows}, default=str))
    print(f"{a.task} {a.seed}: ok={summary.get('ok')}, {len(rows)} rows in {time.perf_counter() - t0:.0f} s -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
