"""The ring test's seed level from the frame's own spheres (``frame_core_level``).

A candidate used to need a smoothed core above a fixed level (0.952 of the substrate at
the default ``contrast_scale``); in a moderately blurred look (random tuning draw 8042 of
``tests/bench/eval_detect.py``: PSF 1.2 px, 1.10 x nominal size) the cores are
0.92-0.95, so the ring test found only the 3 spheres lit by the trap pattern and the rest
were left to the population search. The ring test is run alone here (population and
profile searches off).
"""

import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "bench"))
from eval_detect import eval_spheres, look_for, make_frame  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.pipeline.detect_spheres import SphereDetectionParams, frame_core_level  # noqa: E402

_BASE = SphereDetectionParams()
RING_ONLY = DetectionParams(
    spheres=replace(
        _BASE, population=replace(_BASE.population, enabled=False), profile=replace(_BASE.profile, enabled=False)
    )
)


def test_shallow_cores_are_found_by_the_ring_test():
    """Draw 8042's look and frame: 49 spheres; the ring test before (ab57a1f) found 3."""
    frame, truth, _ = make_frame(8042, look_for("random", 8042))
    c, _ = eval_spheres(detect(frame, RING_ONLY), truth)
    assert c.tp >= 42 and c.fp == 0, (c.tp, c.fp, c.fn)


def test_the_default_look_keeps_the_fixed_level():
    """Bright cores: the level stays the fixed one and no darker-cored passer is kept."""
    frame, truth, _ = make_frame(8200, look_for("paper", 8200))
    c, _ = eval_spheres(detect(frame, RING_ONLY), truth)
    assert c.tp == 27 and c.fp == 0, (c.tp, c.fp, c.fn)


def test_frame_core_level():
    p = SphereDetectionParams().scaled()
    assert frame_core_level([0.5, 0.6], p) == p.core_level  # too few passers: fixed
    assert frame_core_level([1.2, 1.25, 1.3, 1.22, 0.9], p) == p.core_level  # bright cores
    level = frame_core_level([0.93, 0.94, 0.92, 0.95, 0.935], p)
    assert level == pytest.approx(0.935 - 0.05, abs=0.02) and level < 0.92
