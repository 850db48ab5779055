"""The fast paths of detection give what their reference computations give."""

import cv2
import numpy as np
import pytest
from oetdm.pipeline.masks import component_stats, fill_holes, hysteresis
from scipy import ndimage as ndi


def _masks(seed: int, shape=(301, 257)) -> tuple[np.ndarray, np.ndarray]:
    """A clumpy random mask and a sparse one inside it (bool)."""
    rng = np.random.default_rng(seed)
    field = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    low = field > np.percentile(field, 70)
    high = low & (rng.random(shape) < 0.002)
    return low, high


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_component_stats_as_opencv(seed):
    low, _ = _masks(seed)
    n, labels, stats, cents = component_stats(low)
    n2, labels2, stats2, cents2 = cv2.connectedComponentsWithStats(low.astype(np.uint8), connectivity=8)
    assert n == n2 and np.array_equal(labels, labels2)
    assert np.array_equal(stats[1:], stats2[1:]) and stats[0, 4] == stats2[0, 4]
    np.testing.assert_allclose(cents[1:], cents2[1:], rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hysteresis_and_fill_as_scipy(seed):
    low, high = _masks(seed)
    lab, n = ndi.label(low, structure=np.ones((3, 3)))
    keep = np.zeros(n + 1, bool)
    keep[np.unique(lab[high])] = True
    keep[0] = False
    assert np.array_equal(hysteresis(low, high), keep[lab].astype(np.uint8))
    ring = np.zeros((40, 50), bool)
    cv2.circle(ring.view(np.uint8), (20, 20), 9, 1, 2)
    for m in (low, ~low, ring, np.zeros((5, 5), bool)):
        assert np.array_equal(fill_holes(m), ndi.binary_fill_holes(m).astype(np.uint8))


def test_dark_sectors_as_numpy():
    from oetdm.pipeline.detect_spheres import SphereDetectionParams, _ring_geometry
    from oetdm.pipeline.masks import dark_sectors

    p = SphereDetectionParams().scaled()
    geo = _ring_geometry(p.window_half, float(p.ring_max_radius), float(p.radius_px))
    rng = np.random.default_rng(5)
    n = 2 * p.window_half + 1
    for _ in range(400):
        # quantised values: ties and the even-count median's mean both occur
        win = (1 + np.round(rng.normal(0, 0.05, (n, n)) * 64) / 64 - 0.1 * (geo.rr < 3.5)).astype(np.float32)
        c = float(rng.uniform(0.0, 0.15))
        ref = sum(win[a].min() + c < np.median(win[b]) for a, b in geo.sectors)
        assert dark_sectors(win, geo.ins, geo.out, np.float32(c)) == ref


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_as_numpy(dtype):
    from oetdm.pipeline.median import median

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 11, 1000, 1001, 65536):
        a = np.round(rng.normal(1.0, 0.1, n) * 50).astype(dtype) / 50  # ties too
        for v in (a, a.reshape(-1, 1)[::2] if n > 1 else a):
            got, ref = median(v), np.median(v)
            assert got.dtype == ref.dtype and got == ref
    img = rng.random((64, 64)).astype(np.float32)
    assert median(img[::4, ::4]) == np.median(img[::4, ::4])
