"""``oetdm sim drive``: a scripted run on the simulated rig, no controller involved.

Three robots each collect a microsphere, carry it along a route of waypoints and put it
down, in the seed paper's three stages (collect, transport, release; every robot
finishes a stage before any starts the next). Trap sprites of the robot's shape are drawn
by hand through the world's *ground-truth* optics (this script stands in for a perfectly
calibrated controller), annuli hold the spheres during collect and release. The run
writes the world trace (CSV and JSON), frames from the renderer, and a summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from oetdm.pipeline.patterns import annulus_radii_um, draw_annulus, draw_robot_sprite
from oetdm.sim.world import DebrisShape, Layout, World

if TYPE_CHECKING:
    from oetdm.sim.render import Renderer

TICK_S = 1 / 60  # projector refresh


@dataclass
class Leg:
    """One robot's motion in one stage: waypoints (µm), heading to hold (rad), and the
    annuli lit during it (centres, µm)."""

    waypoints: list[tuple[float, float]]
    heading: float
    annuli: list[tuple[float, float]] = field(default_factory=list)

    @property
    def length_um(self) -> float:
        return sum(math.dist(a, b) for a, b in zip(self.waypoints, self.waypoints[1:]))

    def point_at(self, s_um: float) -> tuple[float, float]:
        """The point at arc length ``s_um`` along the waypoints (clamped to the ends)."""
        for a, b in zip(self.waypoints, self.waypoints[1:]):
            d = math.dist(a, b)
            if s_um <= d and d > 0:
                f = s_um / d
                return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))
            s_um -= d
        return self.waypoints[-1]


@dataclass
class Script:
    """The scripted task: a layout and, per stage, one leg per robot."""

    layout: Layout
    stages: dict[str, list[Leg]]
    goals: list[tuple[float, float]]


def swap_script(origin_um: tuple[float, float] = (3350.0, 3350.0)) -> Script:
    """Three robots in a column, a sphere ahead of each; each carries its sphere along a
    dog-leg route and sets it down. Sample frame, µm; ``origin_um`` is the stage offset."""
    ox, oy = origin_um
    robots, spheres = [], []
    stages: dict[str, list[Leg]] = {"collect": [], "transport": [], "release": []}
    goals = []
    for _k, dy in enumerate((1200.0, 1700.0, 2200.0)):
        start = (ox + 900.0, oy + dy)
        sphere = (start[0] + 260.0, start[1])
        goal = (sphere[0] + 700.0, sphere[1] - 250.0)
        robots.append((start[0], start[1], 0.0))
        spheres.append(sphere)
        goals.append(goal)
        bend = (sphere[0] + 350.0, goal[1])
        heading_in = math.atan2(goal[1] - bend[1], goal[0] - bend[0])
        stages["collect"].append(Leg([start, sphere], 0.0, annuli=[sphere]))
        stages["transport"].append(Leg([sphere, bend, goal], heading_in))
        back = (goal[0] - 260.0 * math.cos(heading_in), goal[1] - 260.0 * math.sin(heading_in))
        stages["release"].append(Leg([goal, back], heading_in, annuli=[goal]))
    debris = [
        DebrisShape(_blob(ox + 2500.0, oy + 600.0, 40.0, seed=1), "blob"),
        DebrisShape(_blob(ox + 600.0, oy + 2700.0, 30.0, seed=2), "blob"),
        DebrisShape(_blob(ox + 2700.0, oy + 2900.0, 55.0, seed=3), "blob"),
    ]
    layout = Layout(robots=robots, spheres=spheres, debris=debris, stage_offset_um=origin_um)
    return Script(layout, stages, goals)


def _blob(x: float, y: float, r: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    rad = r * (1 + 0.25 * rng.standard_normal(24)).clip(0.5, 1.5)
    return np.stack([x + rad * np.cos(a), y + rad * np.sin(a)], 1)


@dataclass
class DriveResult:
    """Figures of a finished drive (µm, s)."""

    seed: int
    speed_um_s: float
    stage_durations_s: dict[str, float]
    max_lag_um: list[float]
    sphere_error_um: list[float]
    delivered: list[bool]
    events: dict[str, int]
    sim_seconds: float
    wall_seconds: float


class Driver:
    """Runs a :class:`Script` on a :class:`World`, tick by tick."""

    def __init__(self, world: World, script: Script, speed_um_s: float, dt_s: float = 0.005):
        self.world = world
        self.script = script
        self.speed = speed_um_s
        self.dt = dt_s
        self.image = np.zeros(world.params.optics.dmd_shape, np.uint8)
        self.max_lag = [0.0] * len(script.layout.robots)
        self.trace: list[dict] = []

    def draw(self, poses: list[tuple[float, float, float]], annuli: list[tuple[float, float]]) -> None:
        """Light the robots' sprites and the annuli, and show the image."""
        w = self.world
        self.image[:] = 0
        for x, y, th in poses:
            draw_robot_sprite(self.image, w.params.robot.shape, x, y, th, w.sample_to_dmd)
        inner, outer = annulus_radii_um(w.params.sphere.radius_um)
        for x, y in annuli:
            draw_annulus(self.image, x, y, inner, outer, w.sample_to_dmd)
        w.show(self.image)

    def run_stage(self, name: str, legs: list[Leg], on_tick=None) -> float:
        """Step every robot along its leg at the set speed; returns the stage's duration."""
        w = self.world
        t0 = w.t_s
        duration = max(leg.length_um for leg in legs) / self.speed + 0.5  # 0.5 s to settle
        n_ticks = int(math.ceil(duration / TICK_S))
        annuli = [a for leg in legs for a in leg.annuli]
        for tick in range(n_ticks):
            s = self.speed * tick * TICK_S
            poses = [(*leg.point_at(s), leg.heading) for leg in legs]
            # Collect: the annulus goes off once the robot sits over its sphere.
            lit = [a for a in annuli if not (name == "collect" and s >= max(l.length_um for l in legs))]
            self.draw(poses, lit)
            w.advance(TICK_S, self.dt)
            for k, (x, y, _) in enumerate(poses):
                self.max_lag[k] = max(self.max_lag[k], math.dist((x, y), w.rob_xy[k]))
            if tick % 6 == 0:
                self._record(name, poses)
            if on_tick is not None:
                on_tick(w)
        return w.t_s - t0

    def _record(self, stage: str, poses) -> None:
        w = self.world
        for k, (x, y, _th) in enumerate(poses):
            self.trace.append(
                {
                    "t_s": round(w.t_s, 4),
                    "stage": stage,
                    "kind": "robot",
                    "id": k,
                    "x_um": float(w.rob_xy[k, 0]),
                    "y_um": float(w.rob_xy[k, 1]),
                    "theta": float(w.rob_theta[k]),
                    "trap_x_um": x,
                    "trap_y_um": y,
                }
            )
        for i, (x, y) in enumerate(w.sph_xy):
            self.trace.append(
                {
                    "t_s": round(w.t_s, 4),
                    "stage": stage,
                    "kind": "sphere",
                    "id": i,
                    "x_um": float(x),
                    "y_um": float(y),
                    "carried_by": int(w.sph_carrier[i]),
                }
            )


def drive(seed: int, speed_um_s: float = 65.0, on_tick=None) -> tuple[DriveResult, Driver]:
    """Run the scripted swap on a fresh world; returns the figures and the driver."""
    script = swap_script()
    world = World(script.layout, seed=seed)
    driver = Driver(world, script, speed_um_s)
    t_wall = time.perf_counter()
    durations = {}
    for name, legs in script.stages.items():
        durations[name] = round(driver.run_stage(name, legs, on_tick), 3)
    # Let the released spheres settle in their annuli' absence for a moment.
    driver.draw([], [])
    world.advance(0.5)
    errors = [math.dist(world.sph_xy[i], g) for i, g in enumerate(script.goals)]
    kinds: dict[str, int] = {}
    for e in world.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    result = DriveResult(
        seed=seed,
        speed_um_s=speed_um_s,
        stage_durations_s=durations,
        max_lag_um=[round(v, 2) for v in driver.max_lag],
        sphere_error_um=[round(e, 2) for e in errors],
        delivered=[bool(e < 10.0 and world.sph_carrier[i] < 0) for i, e in enumerate(errors)],
        events=kinds,
        sim_seconds=round(world.t_s, 3),
        wall_seconds=round(time.perf_counter() - t_wall, 2),
    )
    return result, driver


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--speed", type=float, default=65.0, help="trap speed, µm/s (default 65)")
    p.add_argument(
        "--frame-every",
        type=float,
        default=5.0,
        help="seconds of simulated time between saved frames (0: none; default 5)",
    )


def run(args: argparse.Namespace) -> int:
    if not 0 < args.speed <= 5000:
        print(f"oetdm sim drive: error: --speed must be in (0, 5000] µm/s, got {args.speed}", file=sys.stderr)
        return 2
    if args.frame_every < 0:
        print("oetdm sim drive: error: --frame-every must be >= 0", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    saver = _FrameSaver(out / "frames", args.frame_every, args.seed) if args.frame_every > 0 else None
    result, driver = drive(args.seed, args.speed, on_tick=saver)
    _write_trace(out, driver, result)
    _print_summary(result, out, saver.count if saver else 0)
    return 0 if all(result.delivered) else 1


class _FrameSaver:
    """Renders and saves a frame every ``every_s`` seconds of simulated time."""

    def __init__(self, folder: Path, every_s: float, seed: int):
        self.folder = folder
        self.every = every_s
        self.next_t = 0.0
        self.count = 0
        self.seed = seed
        self.renderer: Renderer | None = None  # made at the first frame

    def __call__(self, world: World) -> None:
        if world.t_s + 1e-9 < self.next_t:
            return
        import tifffile
        from oetdm.sim.render import Renderer

        if self.renderer is None:
            self.folder.mkdir(parents=True, exist_ok=True)
            self.renderer = Renderer(world.params, seed=self.seed)
        frame = self.renderer.render(world)
        tifffile.imwrite(self.folder / f"frame_{self.count:04d}.tif", frame)
        self.count += 1
        self.next_t += self.every


def _write_trace(out: Path, driver: Driver, result: DriveResult) -> None:
    fields = ["t_s", "stage", "kind", "id", "x_um", "y_um", "theta", "trap_x_um", "trap_y_um", "carried_by"]
    with open(out / "trace.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(driver.trace)
    events = [asdict(e) for e in driver.world.events]
    with open(out / "trace.json", "w") as f:
        json.dump({"summary": asdict(result), "events": events, "samples": driver.trace}, f)


def _print_summary(r: DriveResult, out: Path, frames: int) -> None:
    print(f"oetdm sim drive: seed {r.seed}, trap speed {r.speed_um_s:g} µm/s")
    for name, d in r.stage_durations_s.items():
        print(f"  {name:<10} {d:7.2f} s")
    for k, (lag, err, ok) in enumerate(zip(r.max_lag_um, r.sphere_error_um, r.delivered)):
        print(
            f"  robot {k}: max lag {lag:6.2f} µm, sphere {k} {'delivered' if ok else 'NOT delivered'}"
            f" ({err:.1f} µm from its goal)"
        )
    print(f"  events: {r.events}")
    print(f"  {r.sim_seconds:.1f} s simulated in {r.wall_seconds:.1f} s; {frames} frames, trace in {out / 'trace.csv'}")
