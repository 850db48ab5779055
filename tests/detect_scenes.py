"""Hand-built simulated scenes for the detection tests (camera px = (µm - offset) / 1.61)."""

from __future__ import annotations

import math

import numpy as np
from oetdm.sim.layout import blob_polygon, fibre_polygon
from oetdm.sim.render import Renderer
from oetdm.sim.world import DebrisShape, Layout, World

OFFSET_UM = (2000.0, 2000.0)
PX_UM = 1.61


def um(x_px: float, y_px: float) -> tuple[float, float]:
    """Sample µm of a camera pixel position."""
    return (OFFSET_UM[0] + x_px * PX_UM, OFFSET_UM[1] + y_px * PX_UM)


def chamber_point(robot_um: tuple[float, float, float], u: float, v: float) -> tuple[float, float]:
    """A point at (u, v) µm in a robot's frame (u along the heading)."""
    x, y, th = robot_um
    return (x + u * math.cos(th) - v * math.sin(th), y + u * math.sin(th) + v * math.cos(th))


def hard_scene(seed: int = 3) -> tuple[np.ndarray, dict, World]:
    """Robots with a sphere in the chamber, a fibre across one, two robots nearly
    touching, debris on a rim, a robot cut by the left border; a touching sphere pair,
    free spheres; debris blobs and a fibre."""
    rng = np.random.default_rng(seed)
    r0 = (*um(500, 500), 0.7)
    r1 = (*um(1000, 500), -2.0)
    r2 = (*um(1000 + 126, 500 + 6), 2.6)  # 126 px apart: 203 µm, rims almost touching
    r3 = (*um(500, 1200), -0.4)
    r4 = (*um(30, 1600), 1.2)  # cut by the left border
    robots = [r0, r1, r2, r3, r4]
    spheres = [chamber_point(r0, 10.0, -12.0), chamber_point(r3, -15.0, 5.0)]
    a = um(1500, 1500)
    spheres += [a, (a[0] + 10.2, a[1])]  # touching pair
    spheres += [um(x, y) for x, y in [(1500, 300), (1700, 900), (300, 900), (1800, 1800), (900, 1700)]]
    debris = [
        DebrisShape(fibre_polygon(rng, um(1000 - 110, 500 - 90), math.radians(40), 330.0, 4.0), "fibre", 0.8),
        DebrisShape(
            blob_polygon(rng, chamber_point(r3, 108.0, 0.0) if False else um(500 + 72, 1200 - 30), 30.0), "blob", 0.8
        ),
        DebrisShape(blob_polygon(rng, um(1300, 1300), 40.0), "blob", 0.7),
        DebrisShape(blob_polygon(rng, um(1600, 600), 25.0), "blob", 0.6),
        DebrisShape(fibre_polygon(rng, um(200, 200), 0.3, 200.0, 4.0), "fibre", 0.7),
    ]
    layout = Layout(robots=robots, spheres=spheres, debris=debris, stage_offset_um=OFFSET_UM)
    world = World(layout, seed=seed)
    frame, truth = Renderer(world, seed).render_with_truth(world)
    return frame, truth, world


def angle_error_deg(a: float, b: float) -> float:
    d = a - b
    return abs(math.degrees(math.atan2(math.sin(d), math.cos(d))))


def border_scene(seed: int = 5) -> tuple[np.ndarray, dict, World]:
    """Robots cut by the border with their centre outside the image (left, 22 px out;
    top, 10 px out), one whole robot carrying two spheres, and debris blobs and a
    fibre lying across the left and bottom borders."""
    rng = np.random.default_rng(seed)
    robots = [(*um(-22, 900), 2.2), (*um(1400, -10), -0.9), (*um(1000, 1000), 0.4)]
    spheres = [chamber_point(robots[2], 12.0, -14.0), chamber_point(robots[2], -12.0, 10.0)]
    debris = [
        DebrisShape(blob_polygon(rng, um(5, 400), 60.0), "blob", 0.8),
        DebrisShape(blob_polygon(rng, um(900, 2040), 70.0), "blob", 0.7),
        DebrisShape(fibre_polygon(rng, um(-40, 1500), 0.2, 300.0, 5.0), "fibre", 0.8),
    ]
    layout = Layout(robots=robots, spheres=spheres, debris=debris, stage_offset_um=OFFSET_UM)
    world = World(layout, seed=seed)
    frame, truth = Renderer(world, seed).render_with_truth(world)
    return frame, truth, world


def sphere_hits(scene, truth, gate: float = 3.1) -> tuple[int, int, int]:
    """(true positives, false positives, misses) of the spheres, one-to-one by distance."""
    tru = [(t["x"], t["y"]) for t in truth["targets"]]
    used: set[int] = set()
    tp = 0
    for t in scene.targets:
        d = [math.hypot(t.x - x, t.y - y) if j not in used else 1e9 for j, (x, y) in enumerate(tru)]
        if d and min(d) <= gate:
            used.add(int(np.argmin(d)))
            tp += 1
    return tp, len(scene.targets) - tp, len(tru) - tp


def pairs_scene(seed: int = 11) -> tuple[dict, World]:
    """Touching sphere pairs (centres 10.2 µm apart, at 0°, 35°, 90° and 140°) among
    eight free spheres, a robot and two debris blobs far from them; truth and world
    (render in any look)."""
    rng = np.random.default_rng(seed)
    spheres = [um(x, y) for x, y in [(300, 300), (700, 350), (1200, 300), (1700, 400), (300, 1700), (800, 1800)]]
    spheres += [um(1300, 1750), (um(1800, 1700))]
    for (x, y), a in zip([(500, 1000), (900, 1000), (1300, 1000), (1700, 1000)], (0.0, 35.0, 90.0, 140.0)):
        c = um(x, y)
        d = (5.1 * math.cos(math.radians(a)), 5.1 * math.sin(math.radians(a)))
        spheres += [(c[0] - d[0], c[1] - d[1]), (c[0] + d[0], c[1] + d[1])]
    debris = [
        DebrisShape(blob_polygon(rng, um(1000, 1500), 30.0), "blob", 0.7),
        DebrisShape(blob_polygon(rng, um(400, 600), 25.0), "blob", 0.6),
    ]
    layout = Layout(robots=[(*um(1000, 600), 0.3)], spheres=spheres, debris=debris, stage_offset_um=OFFSET_UM)
    world = World(layout, seed=seed)
    _, truth = Renderer(world, seed).render_with_truth(world)
    return truth, world
