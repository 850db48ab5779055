"""Robot detection on a hand-built hard scene (rendered once per module)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from detect_scenes import angle_error_deg, hard_scene  # noqa: E402
from oetdm.pipeline.detect import detect  # noqa: E402
from oetdm.pipeline.detect_prep import prepare_frame  # noqa: E402
from oetdm.pipeline.detect_robots import (  # noqa: E402
    RobotDetectionParams,
    aspect_ratio,
    count_branches,
    detect_robots,
    fill_holes,
    solidity,
)


@pytest.fixture(scope="module")
def scene():
    frame, truth, _ = hard_scene()
    return frame, truth, detect(frame)


def _nearest(robots, x, y):
    return min(robots, key=lambda r: math.hypot(r.x - x, r.y - y))


def test_every_robot_found_once_with_pose(scene):
    _, truth, det = scene
    assert len(det.robots) == len(truth["robots"])
    for t in truth["robots"]:
        r = _nearest(det.robots, t["x"], t["y"])
        assert math.hypot(r.x - t["x"], r.y - t["y"]) < 1.5
        assert angle_error_deg(r.theta, t["theta"]) < 3.0
        assert r.cut_by_border == t["cut_by_border"]


def test_sphere_in_chamber_and_fibre_across_do_not_hide_robots(scene):
    _, truth, det = scene
    for x, y in [(500, 500), (1000, 500), (1126, 506)]:  # chamber sphere; fibre; touching pair
        r = _nearest(det.robots, x, y)
        assert math.hypot(r.x - x, r.y - y) < 1.5


def test_cut_robot_is_flagged(scene):
    _, _, det = scene
    r = _nearest(det.robots, 30, 1600)
    assert r.cut_by_border and abs(r.x - 30) < 2


def test_no_robot_in_an_empty_frame():
    rng = np.random.default_rng(0)
    frame = (20000 + rng.normal(0, 150, (512, 512))).astype(np.uint16)
    assert detect_robots(prepare_frame(frame)) == []


def test_shape_measures_on_a_cogwheel_mask():
    p = RobotDetectionParams()
    shape = p.shape.scaled(0.2)  # 40 px across, as at the 4x-downsampled search
    import cv2
    from oetdm.pipeline.shapes import place

    m = np.zeros((60, 60), np.uint8)
    outline = place(shape.outline(720), 30, 30, 0.3)
    cv2.fillPoly(m, [np.round(outline * 16).astype(np.int32)], 1, shift=4)
    chamber = place(shape.chamber_outline(), 30, 30, 0.3)
    cv2.fillPoly(m, [np.round(chamber * 16).astype(np.int32)], 0, shift=4)
    assert aspect_ratio(m) < p.max_aspect_ratio
    assert p.min_solidity < solidity(m) < p.max_solidity
    assert count_branches(m) >= p.min_branches
    assert m[30, 30] == 0  # empty centre
    disk = np.zeros((40, 40), np.uint8)
    cv2.circle(disk, (20, 20), 12, 1, -1)
    assert solidity(disk) > p.max_solidity  # a filled disk is no robot
    ring = disk.copy()
    cv2.circle(ring, (20, 20), 5, 0, -1)
    assert fill_holes(ring).sum() == disk.sum()


def test_robots_with_centre_outside_the_image_are_found_and_debris_is_not():
    from detect_scenes import border_scene

    frame, truth, _ = border_scene()
    det = detect(frame)
    assert len(det.robots) == len(truth["robots"]) == 3
    for t in truth["robots"]:
        r = _nearest(det.robots, t["x"], t["y"])
        assert r.cut_by_border == t["cut_by_border"]
        assert math.hypot(r.x - t["x"], r.y - t["y"]) < (2.0 if t["cut_by_border"] else 1.5)
    assert sum(r.cut_by_border for r in det.robots) == 2
    assert min(r.x for r in det.robots) < 0 and min(r.y for r in det.robots) < 0


@pytest.mark.parametrize("look", ["bright_outline", "dark_body"])
def test_robots_centred_outside_are_found_in_looks_without_a_bright_body(look):
    """The paper's border source looks for a bright body meeting the border; in these
    looks only the contour shows, and the contour's candidate map stopped at the frame's
    edge (the detector before found neither robot centred outside). From the quarter of a
    contour that shows, the centre is looser than a whole robot's (here 2.3 px)."""
    from detect_scenes import border_scene
    from oetdm.sim.appearance import FAMILIES
    from oetdm.sim.render import Renderer

    _, truth, world = border_scene()
    det = detect(Renderer(world, 5, FAMILIES[look].render_params()).render(world))
    assert len(det.robots) == 3
    for t in truth["robots"]:
        r = _nearest(det.robots, t["x"], t["y"])
        assert r.cut_by_border == t["cut_by_border"]
        assert math.hypot(r.x - t["x"], r.y - t["y"]) < (3.0 if t["cut_by_border"] else 1.5)


def test_a_faint_robot_beside_opaque_debris_is_a_candidate():
    """Tuning draw 8108 of ``bright_outline``: an opaque blob touching a robot's rim has
    far more edge energy than the robot's thin outline, and the candidates' NCC ranked by
    that contrast put the robot below the frame's bar (the detector before missed it)."""
    sys.path.insert(0, str(Path(__file__).parent / "bench"))
    from eval_detect import look_for, make_frame

    frame, truth, _ = make_frame(8108, look_for("bright_outline", 8108))
    det = detect(frame)
    t = next(r for r in truth["robots"] if abs(r["x"] - 1056.6) < 2)
    r = _nearest(det.robots, t["x"], t["y"])
    assert math.hypot(r.x - t["x"], r.y - t["y"]) < 1.5
    assert len(det.robots) == len(truth["robots"])


def test_masked_ncc_over_a_rectangle_equals_the_direct_sums():
    """The contour match's NCC over the part of a window inside the frame is taken from
    box sums of integral images and one cross-correlation; it must equal the NCC summed
    directly over the valid pixels at every offset (cut robots and centres outside)."""
    from oetdm.pipeline.detect_robots_edges import _masked_ncc

    rng = np.random.default_rng(4)
    t = rng.random((21, 23), dtype=np.float32)
    for rect in [(0, 30, 0, 33), (7, 30, 0, 33), (0, 19, 5, 27), (12, 30, 10, 33)]:
        win = np.zeros((30, 33), np.float32)
        r0, r1, c0, c1 = rect
        win[r0:r1, c0:c1] = rng.random((r1 - r0, c1 - c0), dtype=np.float32)
        valid = np.zeros(win.shape, bool)
        valid[r0:r1, c0:c1] = True
        got = _masked_ncc(win, rect, t)
        assert got.shape == (10, 11)
        for i in range(10):
            for j in range(11):
                m = valid[i : i + 21, j : j + 23]
                if m.sum() < 0.25 * t.size:
                    assert got[i, j] == -1.0
                    continue
                a = win[i : i + 21, j : j + 23][m].astype(np.float64)
                b = t[m].astype(np.float64)
                a, b = a - a.mean(), b - b.mean()
                want = (a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum())
                assert got[i, j] == pytest.approx(want, abs=1e-4)


@pytest.mark.parametrize("sources", ["paper", "edges"])
def test_each_robot_source_alone_finds_every_robot_with_its_heading(sources):
    """Each source by itself on the hard scene (a sphere in a chamber, a fibre across a
    robot, robots touching, one cut by the border): the paper's modes through the
    chamber seeds (a seed matching clearly is taken from its own point), the contour
    match through its half-resolution screen, size estimate and full-resolution fit."""
    from dataclasses import replace

    from oetdm.pipeline.detect import DetectionParams

    frame, truth, _ = hard_scene()
    det = detect(frame, replace(DetectionParams(), robot_sources=sources))
    assert len(det.robots) == len(truth["robots"])
    for t in truth["robots"]:
        r = _nearest(det.robots, t["x"], t["y"])
        assert math.hypot(r.x - t["x"], r.y - t["y"]) < (3.0 if t["cut_by_border"] else 1.5)
        if not t["cut_by_border"]:
            assert angle_error_deg(r.theta, t["theta"]) < 3.0


def test_the_contour_match_alone_finds_robots_centred_outside_in_a_dark_body_look():
    """The contour match by itself where the paper's border source has no bright body to
    follow: windows crossing the border take the NCC over their inside only."""
    from dataclasses import replace

    from detect_scenes import border_scene
    from oetdm.pipeline.detect import DetectionParams
    from oetdm.sim.appearance import FAMILIES
    from oetdm.sim.render import Renderer

    _, truth, world = border_scene()
    frame = Renderer(world, 5, FAMILIES["dark_body"].render_params()).render(world)
    det = detect(frame, replace(DetectionParams(), robot_sources="edges"))
    assert len(det.robots) == 3
    for t in truth["robots"]:
        r = _nearest(det.robots, t["x"], t["y"])
        assert r.cut_by_border == t["cut_by_border"]
        assert math.hypot(r.x - t["x"], r.y - t["y"]) < (3.0 if t["cut_by_border"] else 1.5)
        if not t["cut_by_border"]:
            assert angle_error_deg(r.theta, t["theta"]) < 3.0
