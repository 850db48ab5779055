"""The cargo check on rendered frames of the simulated rig: a sphere deep in a robot's
chamber is held, one in the slot is at the mouth, an empty chamber is gone; the watch
raises only after frames in a row without the target."""

from __future__ import annotations

import math

import numpy as np
import pytest
from oetdm.pipeline.cargo import CargoSeen, CargoWatch, chamber_spheres
from oetdm.pipeline.patterns import draw_robot_sprite
from oetdm.pipeline.scene import Robot
from oetdm.sim.layout import random_layout
from oetdm.sim.render import Renderer
from oetdm.sim.world import World


def _frame_with_cargo(seed: int, placements: dict[int, tuple[float, float]], lit: bool = True):
    """A rendered frame with sphere i placed at robot-frame offsets (µm) in robot k's
    chamber, for each ``k: offset``; the robots' traps lit or dark."""
    world = World(random_layout(seed, n_robots=3, n_spheres=6, debris="low"), seed=seed)
    if lit:
        img = np.zeros(world.params.optics.dmd_shape, np.uint8)
        for k in range(3):
            draw_robot_sprite(img, world.params.robot.shape, *world.rob_xy[k], world.rob_theta[k], world.sample_to_dmd)
        world.show(img)
    for i, (k, (u, v)) in enumerate(placements.items()):
        c, s = math.cos(world.rob_theta[k]), math.sin(world.rob_theta[k])
        world.sph_xy[i] = world.rob_xy[k] + (c * u - s * v, s * u + c * v)
    frame = Renderer(world, seed=seed).render(world)
    robots = []
    for k in range(3):
        x, y = world.camera.sample_to_camera(world.rob_xy[k])
        robots.append(Robot(float(x), float(y), 100 / world.params.pixel_size_um, float(world.rob_theta[k]), id=k))
    return frame, robots


@pytest.mark.parametrize("seed", [5, 40])
def test_held_mouth_and_gone_on_rendered_frames(seed):
    frame, robots = _frame_with_cargo(seed, {0: (-10.0, 8.0), 1: (40.0, 0.0)})
    held = chamber_spheres(frame, robots[0])
    assert held.state == "held", held
    ((u, v),) = held.local_um
    assert math.dist((u, v), (-10.0, 8.0)) < 2.0  # found where it is, in the robot's frame
    mouth = chamber_spheres(frame, robots[1])
    assert mouth.state == "mouth", mouth
    assert chamber_spheres(frame, robots[2]).state == "gone"


def test_a_sphere_outside_the_robot_is_not_cargo():
    # just behind the robot's rim, opposite the slot: outside, so the chamber is empty
    frame, robots = _frame_with_cargo(5, {0: (-115.0, 0.0)})
    assert chamber_spheres(frame, robots[0]).state == "gone"


def test_the_check_works_in_the_dark_too():
    frame, robots = _frame_with_cargo(17, {0: (5.0, -12.0)}, lit=False)
    assert chamber_spheres(frame, robots[0]).state == "held"


def test_the_watch_needs_frames_in_a_row():
    watch = CargoWatch(frames=3)
    gone, held = CargoSeen(1, "gone"), CargoSeen(1, "held")
    assert not watch.see(gone) and not watch.see(gone)
    assert not watch.see(held)  # a good frame resets the count
    assert not watch.see(gone) and not watch.see(CargoSeen(1, "mouth"))
    assert watch.see(gone)
    assert not watch.see(CargoSeen(2, "gone"))  # robots are counted apart
