"""Benchmark: brightfield render cost per frame and world-step cost per 60 Hz frame.

Run: ``.venv/bin/python tests/bench/bench_render.py [--frames N]`` (not collected by pytest).
Prints the machine and a table: render ms per frame (median, p90) at low/medium/high debris
with 3–6 robots and 20–60 spheres (stage still: debris layer cached; stage moving: debris
layer rebuilt every frame), and ``World.advance(1/60)`` with 3 and 6 robots held by trap
sprites drawn with ``pipeline.patterns.draw_robot_sprite`` through ``world.sample_to_dmd``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from machine import describe as machine
from oetdm.pipeline.patterns import draw_robot_sprite
from oetdm.sim.layout import random_layout
from oetdm.sim.params import WorldParams
from oetdm.sim.render import Renderer
from oetdm.sim.snapshot import trap_pattern
from oetdm.sim.world import World


def stats_ms(seconds: list[float]) -> tuple[float, float]:
    a = np.asarray(seconds) * 1e3
    return float(np.median(a)), float(np.percentile(a, 90))


def bench_render(
    level: str, robots: int, spheres: int, frames: int, move_stage: bool, seed: int = 1
) -> tuple[float, float, int]:
    params = WorldParams()
    world = World(random_layout(seed, robots, spheres, level, params), params, seed)
    world.show(trap_pattern(world))
    renderer = Renderer(world, seed)
    renderer.render(world)  # warm-up: debris sprites, light remap
    base = np.asarray(world.stage_offset_um)
    times = []
    for i in range(frames):
        if move_stage:
            world.set_stage_offset_um(tuple(base + (0.37 * (i + 1), 0.21 * (i + 1))))
        t0 = time.perf_counter()
        renderer.render(world)
        times.append(time.perf_counter() - t0)
    return (*stats_ms(times), len(world.truth().debris))


def bench_world_step(robots: int, frames: int, seed: int = 2) -> tuple[float, float, float, float]:
    """Per 60 Hz frame: draw the trap sprites (ms) and show + advance(1/60) (ms)."""
    params = WorldParams()
    world = World(random_layout(seed, robots, 20, "low", params), params, seed)
    shape = params.robot.shape
    speed = 200.0  # µm/s, traps move along each robot's heading
    poses = [(x, y, th) for (x, y), th in zip(world.rob_xy, world.rob_theta)]
    draw_t, step_t = [], []
    for i in range(frames):
        t0 = time.perf_counter()
        img = np.zeros(params.optics.dmd_shape, np.uint8)
        for x, y, th in poses:
            d = speed * (i + 1) / 60
            draw_robot_sprite(img, shape, x + d * math.cos(th), y + d * math.sin(th), th, world.sample_to_dmd)
        t1 = time.perf_counter()
        world.show(img)
        world.advance(1 / 60)
        t2 = time.perf_counter()
        draw_t.append(t1 - t0)
        step_t.append(t2 - t1)
    return (*stats_ms(draw_t), *stats_ms(step_t))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    print(f"machine: {machine()}")
    print()
    print("render, 2048x2048 uint16 (ms per frame)")
    print(
        f"{'debris':<8} {'robots':>6} {'spheres':>7} {'in view':>7} | {'still med':>9} {'p90':>6} | "
        f"{'moving med':>10} {'p90':>6}"
    )
    for level in ("low", "medium", "high"):
        for robots, spheres in ((3, 20), (6, 60)):
            med, p90, n = bench_render(level, robots, spheres, args.frames, move_stage=False)
            mmed, mp90, _ = bench_render(level, robots, spheres, max(args.frames // 2, 5), move_stage=True)
            print(f"{level:<8} {robots:>6} {spheres:>7} {n:>7} | {med:>9.1f} {p90:>6.1f} | {mmed:>10.1f} {mp90:>6.1f}")
    print()
    print("world step per 60 Hz frame (ms): trap sprites drawn, then show + advance(1/60)")
    print(f"{'robots':>6} | {'draw med':>8} {'p90':>6} | {'step med':>8} {'p90':>6}")
    for robots in (3, 6):
        dm, dp, sm, sp = bench_world_step(robots, args.frames * 3)
        print(f"{robots:>6} | {dm:>8.2f} {dp:>6.2f} | {sm:>8.2f} {sp:>6.2f}")


if __name__ == "__main__":
    main()
