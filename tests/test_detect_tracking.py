"""Tracking update: robots refreshed in windows, lost robots reported."""

import math
import time

import numpy as np
import pytest
from oetdm.pipeline.scene import Robot
from oetdm.pipeline.tracking import track_robots
from oetdm.sim.layout import random_layout
from oetdm.sim.render import Renderer
from oetdm.sim.world import World


@pytest.fixture(scope="module")
def frames():
    world = World(random_layout(11, 5, 20, "medium"), seed=11)
    r = Renderer(world, 11)
    _, t0 = r.render_with_truth(world)
    world.rob_xy += np.array([7.0, -5.0])
    world.rob_theta += 0.06
    f1, t1 = r.render_with_truth(world)
    return t0, f1, t1


def test_poses_follow_the_robots(frames):
    t0, f1, t1 = frames
    prev = [Robot(d["x"], d["y"], d["radius"], d["theta"], id=d["id"]) for d in t0["robots"]]
    res = track_robots(f1, prev)
    assert res.lost == ()
    for d, r in zip(t1["robots"], res.robots):
        assert r.id == d["id"]
        assert math.hypot(r.x - d["x"], r.y - d["y"]) < 0.5
        assert abs(math.degrees(math.remainder(r.theta - d["theta"], 2 * math.pi))) < 1.0


def test_a_missing_robot_is_lost(frames):
    t0, f1, _ = frames
    ghost = Robot(1800.0, 300.0, 62.1, 0.0, id=99)
    res = track_robots(f1, [ghost])
    assert res.lost == (99,) and res.robots[0] == ghost


def test_update_is_fast(frames):
    t0, f1, _ = frames
    prev = [Robot(d["x"], d["y"], d["radius"], d["theta"], id=d["id"]) for d in t0["robots"]]
    track_robots(f1, prev)
    best = min(_timed(lambda: track_robots(f1, prev)) for _ in range(5))
    assert best < 0.05  # generous on a shared machine; the bench measures the real number


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t
