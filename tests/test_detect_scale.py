"""Spheres detected at the frame's scale: a rig whose pixel size is off the rig config's
nominal one (another objective or camera) shows every object larger or smaller in px;
the robots' contour match measures that scale and the sphere and debris detectors work
at it (``pipeline.detect.frame_scale``, ``SphereDetectionParams.at_scale``)."""

import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "bench"))
from eval_detect import eval_spheres, look_for, make_frame  # noqa: E402
from oetdm.pipeline.detect import SCALE_RANGE, DetectionParams, detect, frame_scale  # noqa: E402
from oetdm.pipeline.detect_debris import DebrisDetectionParams  # noqa: E402
from oetdm.pipeline.detect_robots_edges import EdgeFit  # noqa: E402
from oetdm.pipeline.detect_spheres import SphereDetectionParams  # noqa: E402

SHAPE = (2048, 2048)


def _fit(x: float, y: float, size: float, score: float = 0.8) -> EdgeFit:
    return EdgeFit(x=x, y=y, theta=0.0, size=size, score=score, visible=1.0)


def test_frame_scale_is_the_median_of_whole_confident_robots():
    p = DetectionParams()
    fits = [
        _fit(500, 500, 1.10),
        _fit(505, 500, 0.90, score=0.7),  # a weaker fit of the same robot: not counted
        _fit(1000, 1000, 1.12),
        _fit(1500, 500, 1.08),
        _fit(1500, 1500, 0.85, score=0.3),  # below the contour match's score
        _fit(10, 1000, 0.85),  # cut by the border
    ]
    assert frame_scale(fits, p.robots, p.edges, SHAPE) == pytest.approx(1.10)
    assert frame_scale([_fit(1000, 1000, 0.7)], p.robots, p.edges, SHAPE) == SCALE_RANGE[0]
    assert frame_scale([], p.robots, p.edges, SHAPE) is None


def test_sizes_in_px_follow_the_scale():
    p = SphereDetectionParams()
    assert p.at_scale(1.0) is p
    big = p.at_scale(1.15)
    assert big.radius_px == pytest.approx(1.15 * p.radius_px)
    assert big.search_radius_px == pytest.approx(big.radius_px)
    assert big.ring_max_radius == pytest.approx(1.15 * p.ring_max_radius)
    assert big.window_half == 7 and big.max_filled_area == round(90 * 1.15**2)
    small = p.at_scale(0.87)
    assert small.radius_px == pytest.approx(0.87 * p.radius_px)
    assert small.search_radius_px == pytest.approx(p.radius_px)  # a blurred disc does not shrink
    d = DebrisDetectionParams()
    assert d.at_scale(1.15, p.radius_px).sphere_margin_px == pytest.approx(1.15 * d.sphere_margin_px)
    # the disc cleared round a sphere never shrinks below the nominal one
    r = 0.87 * p.radius_px + d.at_scale(0.87, p.radius_px).sphere_margin_px
    assert r == pytest.approx(p.radius_px + d.sphere_margin_px)


def test_blurred_spheres_on_a_rig_with_smaller_pixels():
    """Tuning draw 8034's look (PSF 2.5 px, a shallow donut, 12-bit) on a rig whose pixels
    are 13 % smaller than the config says (``pixel_scale`` 0.87: objects 1.15 x their
    nominal size in px), frame seed 8034. The robots measure the scale (1.13); at the
    nominal radius the population search found 25 of 29, 0 false (commit 61757d2), at
    the measured one all 29."""
    look = replace(look_for("random", 8034), pixel_scale=0.87)
    frame, truth, _ = make_frame(8034, look)
    scene = detect(frame)
    assert scene.extras["scale"] == pytest.approx(1 / 0.87, abs=0.05)
    c, _ = eval_spheres(scene, truth)
    assert c.tp >= 28 and c.fp == 0, (c.tp, c.fp, c.fn)


def test_a_scale_within_the_tolerance_changes_nothing():
    """The default look's robots measure 0.975-0.98 (the contour match's own bias): within
    ``scale_tolerance`` the spheres are searched at the nominal size, as before."""
    frame, truth, _ = make_frame(8200, None)
    scene = detect(frame)
    assert scene.extras["scale"] is not None and abs(scene.extras["scale"] - 1) <= 0.03
    assert scene.extras["sphere_scale"] == 1.0
    off = detect(frame, DetectionParams(sphere_scale=False))
    assert [(t.x, t.y) for t in scene.targets] == [(t.x, t.y) for t in off.targets]
    assert [(d.x, d.y, d.area) for d in scene.debris] == [(d.x, d.y, d.area) for d in off.debris]
