"""Region shape features (sim/tissue/features.py) on shapes with known answers."""

import math

import cv2
import numpy as np
import pytest
from oetdm.sim.tissue.features import FEATURES, label_features, region_features, skeleton_branches
from oetdm.sim.tissue.grow import fit_to_area, grow_region


def _disk(r: int) -> np.ndarray:
    m = np.zeros((2 * r + 5, 2 * r + 5), np.uint8)
    cv2.circle(m, (r + 2, r + 2), r, 1, -1)
    return m


def test_disk_features():
    f = dict(zip(FEATURES, region_features(_disk(20), pixel_size_um=2.0)))
    assert f["area"] == pytest.approx(math.pi * 40**2, rel=0.03)
    assert f["major_axis"] == pytest.approx(80, rel=0.03)
    assert f["minor_axis"] == pytest.approx(80, rel=0.03)
    assert f["solidity"] > 0.95
    assert f["thickness"] == pytest.approx(80, rel=0.06)
    assert f["branches"] == 1


def test_line_and_cross():
    line = np.zeros((20, 120), np.uint8)
    line[8:12, 10:110] = 1
    f = dict(zip(FEATURES, region_features(line, 1.0)))
    assert f["fibre_length"] == pytest.approx(100, abs=6)
    assert f["branches"] == 1
    assert f["thickness"] == pytest.approx(4, abs=1.5)
    cross = np.zeros((101, 101), np.uint8)
    cross[49:52, 5:96] = 1
    cross[5:96, 49:52] = 1
    from skimage.morphology import skeletonize

    assert skeleton_branches(skeletonize(cross > 0)) == 4
    assert region_features(cross, 1.0)[FEATURES.index("solidity")] < 0.2


def test_label_features_rows_follow_ids():
    lab = np.zeros((60, 60), np.int32)
    lab[5:10, 5:10] = 1
    lab[20:40, 20:40] = 3
    ids, x = label_features(lab, 1.0)
    assert ids.tolist() == [1, 3]
    assert x[:, 0].tolist() == [25.0, 400.0]


def test_grown_region_matches_sampled_area():
    rng = np.random.default_rng(1)
    for area, thick, length, sol, br in [(300.0, 8.0, 40.0, 0.5, 3), (80.0, 9.0, 4.0, 0.95, 1)]:
        values = np.array([area, length, thick, sol, thick, length, br])
        mask = grow_region(values, 1.0, rng)
        assert mask.sum() == pytest.approx(area, abs=1)
        n, _ = cv2.connectedComponents(mask, connectivity=8)
        assert n == 2  # one region
    assert fit_to_area(_disk(10), 50).sum() == 50
    assert fit_to_area(np.pad(_disk(3), 10), 200).sum() == 200
