"""Spheres the population search missed before issue 13's latest round, each in looks of
the tuning draws (``random_appearance`` seeds 8000-8029 of ``tests/bench/eval_detect.py``,
seeded ``[seed, 77]`` as there):

* spheres under the projector's trap annuli (the frame is transmission x illumination:
  their profile is the population's times the light round them);
* spheres with a neighbour 3.5 R away or a robot's rim in their surround (the outer
  profile bins are now medians over eight sectors);
* a look with a faint core and strong defocus, where the spheres image as blurred discs
  peaked at their centre (point-like by the old test), found as one peaked population.

Each test fails on the detector before this round (commit 377db62)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent / "bench"))
from detect_scenes import OFFSET_UM, sphere_hits, um  # noqa: E402
from oetdm.pipeline.detect import detect  # noqa: E402
from oetdm.sim.appearance import random_appearance  # noqa: E402
from oetdm.sim.layout import blob_polygon  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.snapshot import trap_pattern  # noqa: E402
from oetdm.sim.world import DebrisShape, Layout, World  # noqa: E402

SEED = 21
N_LIT, N_RIM, N_NEAR = 3, 3, 4


def crowd_scene(seed: int = SEED) -> World:
    """One robot; three spheres under trap annuli, three 11 px outside the robot's rim,
    two pairs 17.5 µm (3.5 R) apart, 48 free spheres on a grid and 25 sphere-sized debris
    specks; the spheres in that order."""
    rng = np.random.default_rng(seed)
    robot = (*um(1000, 1000), 0.5)
    lit = [um(400, 1400), um(1600, 1500), um(1500, 500)]
    rim = [um(1000 + 72 * math.cos(a), 1000 + 72 * math.sin(a)) for a in (0.3, 2.4, 4.2)]
    near: list[tuple[float, float]] = []
    for x, y in [(300, 300), (1700, 1800)]:
        c = um(x, y)
        near += [c, (c[0] + 17.5, c[1] + 3.0)]
    grid = [
        um(x, y) for x in range(200, 1900, 280) for y in range(200, 1900, 280) if math.hypot(x - 1000, y - 1000) > 200
    ]
    free = [f for f in grid if all(math.hypot(f[0] - g[0], f[1] - g[1]) > 60 for g in lit + near)]
    debris = [
        DebrisShape(
            blob_polygon(rng, um(rng.uniform(100, 1950), rng.uniform(100, 1950)), float(rng.uniform(5, 9))),
            "blob",
            float(rng.uniform(0.4, 0.9)),
        )
        for _ in range(25)
    ]
    layout = Layout(robots=[robot], spheres=lit + rim + near + free, debris=debris, stage_offset_um=OFFSET_UM)
    world = World(layout, seed=seed)
    world.show(trap_pattern(world, n_annuli=N_LIT))  # annuli round the first three spheres
    return world


@pytest.fixture(scope="module")
def world():
    return crowd_scene()


def _found(scene, truth, idx) -> int:
    tr = truth["targets"]
    return sum(any(math.hypot(t.x - tr[j]["x"], t.y - tr[j]["y"]) < 3.1 for t in scene.targets) for j in idx)


def _render(world: World, draw: int):
    look = random_appearance(np.random.default_rng([draw, 77]))
    frame, truth = Renderer(world, SEED, look.render_params()).render_with_truth(world)
    return detect(frame), truth


@pytest.mark.parametrize("draw", [8014, 8019])
def test_spheres_under_trap_light_are_found(world, draw):
    """The detector before found none of the three lit spheres in these looks."""
    scene, truth = _render(world, draw)
    assert _found(scene, truth, range(N_LIT)) == N_LIT
    tp, fp, fn = sphere_hits(scene, truth)
    assert fp == 0, (tp, fp, fn)


@pytest.mark.parametrize("draw", [8014, 8016])
def test_spheres_with_a_neighbour_or_a_rim_in_their_surround_are_found(world, draw):
    """The detector before found none of the four spheres 3.5 R from a neighbour and at
    most two of the three beside the rim."""
    scene, truth = _render(world, draw)
    assert _found(scene, truth, range(N_LIT, N_LIT + N_RIM)) == N_RIM
    assert _found(scene, truth, range(N_LIT + N_RIM, N_LIT + N_RIM + N_NEAR)) == N_NEAR
    tp, fp, fn = sphere_hits(scene, truth)
    assert fp == 0 and fn == 0, (tp, fp, fn)


def test_faint_core_defocused_tuning_draw():
    """Tuning draw 8016 (core 0.28, ring 0.70, defocus 0.7 µm, PSF 2.3 px, heavy debris):
    its 57 spheres image as blurred discs deeper at the centre than at 1 R (1.3 x), which
    the point-like test took for debris specks; the detector before found 0 of them and
    16 false ones. Now 55, with 10 false (debris blurred into the same disc: left)."""
    from eval_detect import eval_spheres, look_for, make_frame

    frame, truth, _ = make_frame(8016, look_for("random", 8016))
    c, _ = eval_spheres(detect(frame), truth)
    assert c.tp >= 50 and c.fp <= 12, (c.tp, c.fp, c.fn)
