"""Sphere looks the ring test and the old profile search missed, each rendered on the
hard scene (a touching pair, two spheres in chambers, five free ones, debris, robots):
the population search (``pipeline.detect_spheres_population``) learns the frame's own
sphere profile and finds them. Each look is taken from a tuning draw
(``random_appearance`` seeds 8000-8015 of ``tests/bench/eval_detect.py``)."""

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from detect_scenes import hard_scene, pairs_scene, sphere_hits  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.pipeline.detect_spheres_population import (
    PopulationSphereParams,  # noqa: E402
    point_like,  # noqa: E402
)
from oetdm.sim.appearance import PAPER  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402

LOOKS = {
    # core darker than the substrate but brighter than the ring, 8-bit (draw 8000)
    "donut_8bit": replace(
        PAPER,
        name="donut_8bit",
        sphere_core=0.5,
        sphere_ring=0.79,
        sphere_defocus_um=0.13,
        psf_sigma_px=1.33,
        bit_depth=8,
        exposure=0.62,
        read_noise_e=2.8,
    ),
    # weak core and ring blurred into one shallow disc, 16-bit (draw 8010)
    "faint_disc": replace(
        PAPER,
        name="faint_disc",
        sphere_core=0.36,
        sphere_ring=0.36,
        sphere_defocus_um=0.08,
        psf_sigma_px=1.96,
        exposure=0.67,
        read_noise_e=5.9,
    ),
}


@pytest.fixture(scope="module")
def scene_world():
    _, truth, world = hard_scene()
    return world, truth


def _old_params() -> DetectionParams:
    """The detector before the population search: ring test (at its fixed seed level, as
    then), then the profile search."""
    p = DetectionParams()
    fixed = p.spheres.scaled().core_level
    spheres = replace(p.spheres, core_floor=fixed, core_min_population=10**9)
    return replace(p, spheres=replace(spheres, population=replace(spheres.population, enabled=False)))


@pytest.mark.parametrize("name", sorted(LOOKS))
def test_population_search_finds_the_spheres(scene_world, name):
    world, truth = scene_world
    frame = Renderer(world, 3, LOOKS[name].render_params()).render(world)
    tp, fp, fn = sphere_hits(detect(frame), truth)
    # the five free spheres at least, and no false ones beyond one
    assert tp >= 6, (tp, fp, fn)
    assert fp <= 1, (tp, fp, fn)
    tp0, fp0, fn0 = sphere_hits(detect(frame, _old_params()), truth)
    assert tp0 <= 3 or fp0 > 1, (tp0, fp0, fn0)


def test_a_blurred_speck_is_point_like_and_a_sphere_is_not():
    """Radial profiles (bins 0-0.25, ... R): a speck darkest at its centre, a bright
    glint, a ringed sphere and a defocused sphere with a flat core."""
    p = PopulationSphereParams()
    prof = np.array(
        [
            [-0.31, -0.29, -0.24, -0.18, -0.12, -0.08, -0.05, -0.03, -0.02, -0.01],
            [0.16, 0.15, 0.12, 0.09, 0.06, 0.04, 0.02, 0.01, 0.0, 0.0],
            [0.20, 0.0, -0.26, -0.36, -0.24, -0.09, 0.01, 0.02, 0.01, 0.0],
            [-0.24, -0.24, -0.24, -0.23, -0.21, -0.17, -0.12, -0.07, -0.03, -0.01],
        ]
    )
    assert point_like(prof, p).tolist() == [True, True, False, False]


@pytest.mark.parametrize("name", sorted(LOOKS))
def test_touching_pairs_are_found_in_a_weak_look(name):
    """Four touching pairs among eight free spheres, in the looks of tuning draws 8000
    and 8010 (both missed their pairs there): each sphere of a pair is found once its
    neighbour's image, the learned population template, is subtracted. The detector
    before this found none of the eight."""
    truth, world = pairs_scene()
    frame = Renderer(world, 11, LOOKS[name].render_params()).render(world)
    scene = detect(frame)
    pair_truth = truth["targets"][8:]
    found = [any(math.hypot(t.x - s["x"], t.y - s["y"]) < 3.1 for t in scene.targets) for s in pair_truth]
    assert sum(found) >= 7, found
    tp, fp, fn = sphere_hits(scene, truth)
    assert fp == 0 and tp >= 15, (tp, fp, fn)
