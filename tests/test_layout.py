"""Random layouts: counts, no overlaps, debris clear of robot centres and spheres, options."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from oetdm.sim.layout import LayoutOptions, debris_density_per_mm2, random_layout, working_area_for
from oetdm.sim.params import WorldParams
from oetdm.sim.world import World

PARAMS = WorldParams()
R = PARAMS.robot.shape.outer_radius
A = PARAMS.sphere.radius_um


def _signed_dist(poly: np.ndarray, xy) -> float:
    return cv2.pointPolygonTest(poly.astype(np.float32).reshape(-1, 1, 2), (float(xy[0]), float(xy[1])), True)


@pytest.fixture(scope="module")
def busy():
    return random_layout(11, n_robots=6, n_spheres=60, debris="high")


def test_counts_and_determinism(busy):
    assert len(busy.robots) == 6 and len(busy.spheres) == 60
    again = random_layout(11, n_robots=6, n_spheres=60, debris="high")
    assert np.array_equal(np.array(busy.robots), np.array(again.robots))
    assert np.array_equal(np.array(busy.spheres), np.array(again.spheres))
    assert len(busy.debris) == len(again.debris)
    other = random_layout(12, n_robots=6, n_spheres=60, debris="high")
    assert not np.allclose(np.array(busy.robots)[:, :2], np.array(other.robots)[:, :2])


def test_robots_inside_working_area_and_apart(busy):
    x0, y0, x1, y1 = working_area_for(11, PARAMS, busy.stage_offset_um)
    xy = np.array(busy.robots)[:, :2]
    assert np.all((xy[:, 0] - R >= x0) & (xy[:, 0] + R <= x1))
    assert np.all((xy[:, 1] - R >= y0) & (xy[:, 1] + R <= y1))
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 2 * R
    World(busy, PARAMS, 11)  # the world accepts it


def test_spheres_do_not_overlap_robots_or_each_other(busy):
    s = np.array(busy.spheres)
    rob = np.array(busy.robots)[:, :2]
    assert np.hypot(*(s[:, None] - rob[None]).transpose(2, 0, 1)).min() > R + A
    d = np.hypot(*(s[:, None] - s[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 2 * A


def test_debris_clear_of_robot_centres_and_spheres(busy):
    rob = np.array(busy.robots)[:, :2]
    for d in busy.debris:
        assert all(_signed_dist(d.polygon_um, p) < -R for p in rob)  # default: clear of robots
        near = [p for p in busy.spheres if math.dist(p, d.polygon_um.mean(axis=0)) < 500]
        assert all(_signed_dist(d.polygon_um, p) < -A for p in near)


def test_debris_shapes_and_sizes(busy):
    kinds = {d.kind for d in busy.debris}
    assert kinds == {"blob", "fibre"}
    for d in busy.debris:
        ext = d.polygon_um.max(axis=0) - d.polygon_um.min(axis=0)
        if d.kind == "blob":
            assert 3.0 <= ext.max() <= 62.0
    assert len(busy.debris) > 3 * len(random_layout(11, 6, 60, "low").debris)


def test_debris_spread_beyond_the_field(busy):
    cam = World(busy, PARAMS, 11).camera
    x0, y0, x1, y1 = cam.field_rect_um
    c = np.array([d.polygon_um.mean(axis=0) for d in busy.debris])
    outside = (c[:, 0] < x0) | (c[:, 0] > x1) | (c[:, 1] < y0) | (c[:, 1] > y1)
    assert 0.2 < outside.mean() < 0.8


def test_test_case_options():
    shape = PARAMS.robot.shape
    lay = random_layout(
        4,
        3,
        10,
        "none",
        sphere_pairs=1,
        chamber_spheres=2,
        fibre_across_robot=True,
        robot_cut_by_border=True,
        debris_touching_robots=2,
    )
    assert len(lay.robots) == 4 and len(lay.spheres) == 10
    rx, ry, th = lay.robots[0]
    c, s = math.cos(th), math.sin(th)
    for x, y in lay.spheres[:2]:  # chamber spheres come first
        u, v = c * (x - rx) + s * (y - ry), -s * (x - rx) + c * (y - ry)
        assert math.hypot(u, v) < shape.chamber_radius - A
    assert abs(math.dist(lay.spheres[2], lay.spheres[3]) - 2 * A) < 0.5  # the touching pair
    fibre = [d for d in lay.debris if d.kind == "fibre"]
    assert len(fibre) == 1
    gap = -_signed_dist(fibre[0].polygon_um, (rx, ry))
    assert 0.3 * R < gap < 0.85 * R  # across the body, off the centre
    touching = [d for d in lay.debris if d.kind == "blob"]
    assert len(touching) == 2
    for d in touching:
        dist = min(-_signed_dist(d.polygon_um, p[:2]) for p in lay.robots)
        assert R - 15 < dist < R  # on the rim, not on the centre
    world = World(lay, PARAMS, 4)
    cut = [r for r in world.truth().robots if r.cut_by_border]
    assert len(cut) == 1


def test_bad_requests_raise():
    with pytest.raises(ValueError, match="debris"):
        random_layout(0, debris="lots")
    with pytest.raises(ValueError):
        debris_density_per_mm2(-1)
    with pytest.raises(ValueError, match="robots"):
        random_layout(0, n_robots=200, debris="none")
    with pytest.raises(ValueError, match="robot"):
        random_layout(0, n_robots=0, debris="none", options=LayoutOptions(chamber_spheres=1))
