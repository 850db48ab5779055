"""Speed of detection, tracking and calibration fitting (not collected by pytest).

    .venv/bin/python tests/bench/bench_detect.py [--repeats N]

Prints a table with the machine (CPU, cores, Python). Targets (DESIGN §7): full-frame
detection of a 2048×2048 frame ≤ 0.2 s median; tracking update of 5 robots ≤ 10 ms.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from oetdm.pipeline.calibration import fit_calibration  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.pipeline.scene import Robot  # noqa: E402
from oetdm.pipeline.tracking import track_robots  # noqa: E402
from oetdm.sim.layout import random_layout  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.world import World  # noqa: E402


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    rows = []
    world = World(random_layout(42, 5, 40, "medium", sphere_pairs=1, chamber_spheres=2), seed=42)
    renderer = Renderer(world, 42)
    frame, truth = renderer.render_with_truth(world)
    detect(frame)  # warm-up (caches the robot template)
    t = timed(lambda: detect(frame), args.repeats)
    rows.append(("detect(), 2048×2048 uint16, 5 robots, 40 spheres, medium debris", t, 0.2))
    for src in ("paper", "edges"):  # each robot source alone (interleaved runs: same load)
        params = DetectionParams(robot_sources=src)
        detect(frame, params)
        t = timed(lambda params=params: detect(frame, params), args.repeats)
        rows.append((f"  the same, robot_sources={src!r}", t, None))
    # the population search runs on every frame (the profile search only when fewer
    # than 3 spheres are found, never on this frame): its cost is this row's difference
    base = DetectionParams()
    no_pop = replace(base, spheres=replace(base.spheres, population=replace(base.spheres.population, enabled=False)))
    detect(frame, no_pop)
    t = timed(lambda: detect(frame, no_pop), args.repeats)
    rows.append(("  the same, without the sphere population search", t, None))
    prev = [Robot(r["x"], r["y"], r["radius"], r["theta"], id=r["id"]) for r in truth["robots"]]
    world.rob_xy += np.array([5.0, -3.0])
    world.rob_theta += 0.03
    moved = renderer.render(world)
    track_robots(moved, prev)
    t = timed(lambda: track_robots(moved, prev), args.repeats * 10)
    rows.append(("track_robots(), 5 robots", t, 0.010))
    rng = np.random.default_rng(0)
    d = np.stack(np.meshgrid(np.arange(16, 1265, 32.0), np.arange(16, 785, 32.0)), -1).reshape(-1, 2)
    c = world.optics.dmd_to_camera(d) + rng.normal(0, 0.15, d.shape)
    t = timed(lambda: fit_calibration(c, d, (800, 1280), (2048, 2048)), args.repeats)
    rows.append((f"fit_calibration(), {len(d)} dots, degree 5 both ways", t, None))

    print(
        f"machine: {cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"numpy {np.__version__}, load {os.getloadavg()[0]:.1f}"
    )
    print("| what | median | p90 | min | target |")
    print("|---|---|---|---|---|")
    for name, ts, target in rows:
        ms = np.array(ts) * 1e3
        tgt = f"≤ {target * 1e3:.0f} ms" if target else "—"
        print(f"| {name} | {np.median(ms):.1f} ms | {np.percentile(ms, 90):.1f} ms | {ms.min():.1f} ms | {tgt} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
