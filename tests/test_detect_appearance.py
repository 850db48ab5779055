"""Detection across brightfield looks (``sim.appearance``): the failure modes of a
detector that assumes one look — a robot darker than the substrate, a robot in a bright
projector glow, a defocused frame, an 8-bit frame, another pixel size — each on the hard
scene (contacts, a carried sphere, a fibre across a robot, a robot cut by the border)."""

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from detect_scenes import angle_error_deg, hard_scene, sphere_hits  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.sim.appearance import FAMILIES, Appearance  # noqa: E402
from oetdm.sim.layout import random_layout  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.snapshot import trap_pattern  # noqa: E402
from oetdm.sim.world import World  # noqa: E402


@pytest.fixture(scope="module")
def scene_world():
    _, truth, world = hard_scene()
    return world, truth


def _render(world: World, look: Appearance, light: bool = False, seed: int = 3) -> np.ndarray:
    if light:
        world.show(trap_pattern(world))
    try:
        return Renderer(world, seed, look.render_params()).render(world)
    finally:
        if light:
            world.show(np.zeros(world.params.optics.dmd_shape, np.uint8))


def _check_robots(scene, truth, min_score: float = 0.4) -> None:
    """Every whole robot found once, centre within 1.5 px and heading within 3°; no
    robot where there is none; every whole robot scored confidently."""
    tr = [r for r in truth["robots"] if not r["cut_by_border"]]
    found = [r for r in scene.robots if not r.cut_by_border]
    assert len(found) == len(tr), [(round(r.x), round(r.y)) for r in scene.robots]
    for t in tr:
        d = [math.hypot(r.x - t["x"], r.y - t["y"]) for r in found]
        k = int(np.argmin(d))
        assert d[k] <= 1.5, (t, found[k])
        assert angle_error_deg(found[k].theta, t["theta"]) <= 3.0, (t, found[k])
        assert found[k].score is not None and found[k].score >= min_score
    # the robot cut by the left border is found too
    assert any(r.cut_by_border for r in scene.robots)


@pytest.mark.parametrize(
    "name,light",
    [("dark_body", False), ("glow", True), ("defocus_12bit", False), ("usb_8bit", False), ("bright_outline", False)],
)
def test_robots_in_every_look(scene_world, name, light):
    world, truth = scene_world
    frame = _render(world, FAMILIES[name], light)
    scene = detect(frame)
    _check_robots(scene, truth)
    # robots are not boxed as debris
    for r in scene.robots:
        for d in scene.debris:
            assert math.hypot(d.x - r.x, d.y - r.y) > 0.5 * r.radius


def test_the_bright_body_assumption_alone_fails_on_a_dark_body(scene_world):
    """The paper's modes tuned for a body brighter than the substrate miss dark-body
    robots; the contour match is what finds them (the test above could fail)."""
    world, truth = scene_world
    frame = _render(world, FAMILIES["dark_body"])
    paper = detect(frame, DetectionParams(robot_sources="paper"))
    both = detect(frame)
    assert len(paper.robots) < len(both.robots) == len(truth["robots"])


def test_8bit_frame_is_uint8_and_detected(scene_world):
    world, truth = scene_world
    frame = _render(world, FAMILIES["usb_8bit"])
    assert frame.dtype == np.uint8 and frame.max() < 255
    assert len(detect(frame).targets) >= 0.7 * len(truth["targets"])


def test_other_pixel_size_measured():
    """Pixel size 15 % larger than the rig config says: robots look 13 % smaller; they are
    found and their radius follows."""
    look = replace(FAMILIES["paper"], name="big_px", pixel_scale=1.15, body_gain=0.95)
    wp = replace(look.world_params(), sensor_shape=(1024, 1024))
    layout = random_layout(21, 2, 8, "low", params=wp)
    world = World(layout, wp, seed=21)
    frame, truth = Renderer(world, 21, look.render_params()).render_with_truth(world)
    scene = detect(frame)
    assert len(scene.robots) == len(truth["robots"]) == 2
    for t in truth["robots"]:
        r = min(scene.robots, key=lambda r: math.hypot(r.x - t["x"], r.y - t["y"]))
        assert math.hypot(r.x - t["x"], r.y - t["y"]) <= 1.5
        assert abs(r.radius - t["radius"]) < 0.04 * t["radius"]


def test_defocused_spheres_without_a_ring_are_found(scene_world):
    """Defocus blurs a sphere's ring into a dark disc the paper's ring test cannot pass;
    the matched radial-profile search finds them, and not the debris specks the same
    blur turns into discs of another contrast."""
    world, truth = scene_world
    frame = _render(world, FAMILIES["defocus_12bit"])
    params = DetectionParams()
    tp, fp, fn = sphere_hits(detect(frame, params), truth)
    # 9 spheres: a touching pair (the blur merges it into one disc), two in chambers,
    # five free; at least the free ones and one in a chamber must be found
    assert tp >= 0.65 * (tp + fn), (tp, fp, fn)
    assert fp <= 1, (tp, fp, fn)
    # without the profile and population searches the ring test alone sees (almost) none of them
    off = replace(
        params,
        spheres=replace(
            params.spheres,
            profile=replace(params.spheres.profile, enabled=False),
            population=replace(params.spheres.population, enabled=False),
        ),
    )
    tp0, _, fn0 = sphere_hits(detect(frame, off), truth)
    assert tp0 < 0.3 * (tp0 + fn0), (tp0, fn0)
