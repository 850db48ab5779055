"""Whole frames of random looks (tuning draws 8030-8069 of ``tests/bench/eval_detect.py``)
in which the population search lost every sphere, and what it finds now:

* few ring-test spheres that are not typical of the frame (lit by the trap pattern): their
  median profile had been taken as the population's template without a look at the
  frame's own mode (draw 8042: 3 found of 49);
* spheres blurred into faint discs, below 8 x the pixel noise at their deepest but far
  above the noise of their radial profile (draws 8059, 8064: none found);
* a blurred population whose loose matches took in the specks round it, so that the
  median of the mode was point-like and no mode was sphere-like (draw 8067: none found).
"""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "bench"))
from eval_detect import eval_spheres, look_for, make_frame  # noqa: E402
from oetdm.pipeline.detect import detect  # noqa: E402


def _spheres(draw: int) -> tuple[int, int, int]:
    frame, truth, _ = make_frame(draw, look_for("random", draw))
    c, _ = eval_spheres(detect(frame), truth)
    return c.tp, c.fp, c.fn


def test_a_few_lit_ring_test_spheres_do_not_set_the_template():
    """Draw 8042 (PSF 1.2 px, trap light): the ring test finds 3 lit spheres; the other
    46 are a mode of the frame's own. The detector before (e8258fd) found 3, 0 false."""
    tp, fp, fn = _spheres(8042)
    assert tp >= 45 and fp == 0, (tp, fp, fn)


@pytest.mark.parametrize("draw, min_tp", [(8059, 14), (8064, 7)])
def test_faint_blurred_spheres_pass_on_their_profile_snr(draw, min_tp):
    """Draws 8059 (PSF 2.3 px, disc 0.05 deep at pixel noise 0.0075, 36 spheres) and
    8064 (PSF 2.1 px, a 0.027 deep donut, 11 spheres): the detector before found none,
    with 15 and 5 false ones."""
    tp, fp, fn = _spheres(draw)
    assert tp >= min_tp and fp == 0, (tp, fp, fn)


def test_a_blurred_population_among_specks_is_found():
    """Draw 8067 (PSF 2.5 px, 34 spheres among many specks of the same blurred disc):
    the detector before found none and 12 false ones; now most of them, but specks
    blurred into the very same disc still pass (27 false: left)."""
    tp, fp, fn = _spheres(8067)
    assert tp >= 24 and fp <= 30, (tp, fp, fn)
