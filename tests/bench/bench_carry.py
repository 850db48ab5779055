"""Why carried spheres slip, measured without the real-time loop: one robot follows a
trap moving at a set speed in the simulated world, the world stepped in chunks as the
real-time physics thread steps it when the machine is busy (the light it sees changes only
between chunks, so the trap seems to jump). Prints, per chunk length, sprite light and
speed, the robot's speed (median, p99, max), its true lag behind the trap, and the
expected number of slips per mm of transport (the world's slip rate integrated over the
robot's speed; a carried sphere is lost at the first one).

    python tests/bench/bench_carry.py [--seed 50]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import describe  # noqa: E402


def follow(
    seed: int, speed_um_s: float, value: int, chunk_s: float, distance_um: float = 250.0, jitter: float = 0.5
) -> dict:
    """One robot after a trap moving ``distance_um`` at ``speed_um_s``; the world sees the
    light every ``chunk_s`` (± ``jitter`` of it) and is stepped in 10 ms steps between."""
    from oetdm.pipeline.patterns import draw_robot_sprite
    from oetdm.sim.layout import random_layout
    from oetdm.sim.world import World

    w = World(random_layout(seed, n_robots=3, n_spheres=0, debris="low"), seed=seed)
    ax0, ay0, ax1, ay1 = w.working_area_um()
    centre = np.array([(ax0 + ax1) / 2, (ay0 + ay1) / 2])
    k = int(np.argmin(np.hypot(*(w.rob_xy - centre).T)))  # the robot the projector reaches best
    x0, y0 = w.rob_xy[k]
    th = float(w.rob_theta[k])
    img = np.zeros(w.params.optics.dmd_shape, np.uint8)
    rng = np.random.default_rng(seed)

    def show(x: float, y: float) -> None:
        img[:] = 0
        draw_robot_sprite(img, w.params.robot.shape, x, y, th, w.sample_to_dmd, value=value)
        w.show(img)

    show(x0, y0)
    w.advance(1.0, 0.01)
    sp = w.params.sphere
    t, hazard, speeds, lags = 0.0, 0.0, [], []
    direction = math.atan2(centre[1] - y0, centre[0] - x0)  # towards the middle of the field
    while t < distance_um / speed_um_s + 1.0:
        s = min(speed_um_s * t, distance_um)
        tx, ty = x0 + s * math.cos(direction), y0 + s * math.sin(direction)
        show(tx, ty)
        dt = chunk_s * (1 + jitter * rng.uniform(-1, 1))
        n = max(1, int(math.ceil(dt / 0.01 - 1e-9)))
        for _ in range(n):
            old = w.rob_xy[k].copy()
            w.step(dt / n)
            v = math.dist(old, w.rob_xy[k]) / (dt / n)
            speeds.append(v)
            hazard += sp.slip_rate_per_s(v) * dt / n
        lags.append(math.dist((tx, ty), w.rob_xy[k]))
        t += dt
    v = np.array(speeds)
    return {
        "slips_per_mm": hazard / distance_um * 1000,
        "v50": float(np.median(v)),
        "v99": float(np.percentile(v, 99)),
        "vmax": float(v.max()),
        "lag50": float(np.median(lags)),
        "lagmax": float(max(lags)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=50)
    a = ap.parse_args(argv)
    print(describe())
    print(f"seed {a.seed}; world slip rate 0.35/s × (v / 500 µm/s)^4")
    print(
        "| light seen every | sprite light | trap speed µm/s | robot speed median / p99 / max µm/s "
        "| lag median / max µm | expected slips per mm |"
    )
    print("|---|---|---|---|---|---|")
    for chunk in (1 / 60, 0.05, 0.1):
        for value in (255, 160):
            for speed in (65.0, 40.0):
                r = follow(a.seed, speed, value, chunk)
                print(
                    f"| {chunk * 1e3:.0f} ms | {value} | {speed:.0f} | {r['v50']:.0f} / {r['v99']:.0f} / "
                    f"{r['vmax']:.0f} | {r['lag50']:.1f} / {r['lagmax']:.1f} | {r['slips_per_mm']:.4f} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
