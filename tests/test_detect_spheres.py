"""Microsphere and debris detection, occupancy grid, and frame validation."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from detect_scenes import hard_scene  # noqa: E402
from oetdm.pipeline.detect import detect, validate_frame  # noqa: E402
from oetdm.pipeline.detect_prep import FrameError  # noqa: E402
from oetdm.pipeline.frames import CameraModel  # noqa: E402
from oetdm.pipeline.occupancy import occupancy_from_mask  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    frame, truth, world = hard_scene()
    return frame, truth, detect(frame, keep_masks=True), world


def _found(targets, x, y, tol=1.5):
    return any(math.hypot(t.x - x, t.y - y) < tol for t in targets)


def test_free_spheres_found_precisely(scene):
    _, truth, det, _ = scene
    for x, y in [(1500, 300), (1700, 900), (300, 900), (1800, 1800), (900, 1700)]:
        assert _found(det.targets, x, y, 0.7)


def test_spheres_in_chambers_found(scene):
    _, truth, det, _ = scene
    carried = [
        t
        for t in truth["targets"]
        if min(math.hypot(t["x"] - a, t["y"] - b) for a, b in [(500, 500), (500, 1200)]) < 30
    ]
    assert len(carried) == 2
    for t in carried:
        assert _found(det.targets, t["x"], t["y"])


def test_touching_pair_both_found_at_their_positions(scene):
    _, truth, det, _ = scene
    pair = [t for t in truth["targets"] if math.hypot(t["x"] - 1503.2, t["y"] - 1500) < 5]
    assert len(pair) == 2
    near = [t for t in det.targets if math.hypot(t.x - 1503.2, t.y - 1500) < 8]
    assert len(near) == 2  # two spheres, not one in the middle
    for t in pair:
        assert _found(near, t["x"], t["y"], 1.5)


def test_no_sphere_on_debris_or_robots(scene):
    _, truth, det, _ = scene
    tru = [(t["x"], t["y"]) for t in truth["targets"]]
    for t in det.targets:
        assert min(math.hypot(t.x - a, t.y - b) for a, b in tru) < 2.0


def test_debris_found_and_robots_excluded(scene):
    _, truth, det, _ = scene
    for d in truth["debris"]:
        x0, y0, x1, y1 = d["bbox"]
        hit = any(x0 - 3 <= e.x <= x1 + 3 and y0 - 3 <= e.y <= y1 + 3 for e in det.debris)
        assert hit, f"debris at ({d['x']:.0f}, {d['y']:.0f}) missed"
    for e in det.debris:
        for r in truth["robots"]:
            assert math.hypot(e.x - r["x"], e.y - r["y"]) > 0.5 * r["radius"]


def test_occupancy_grid_blocks_debris_cells(scene):
    _, truth, det, world = scene
    cam = world.camera
    grid = occupancy_from_mask(det.extras["debris_mask"], cam, 10.0)
    assert grid.shape == (math.ceil(2048 * 1.61 / 10), math.ceil(2048 * 1.61 / 10))
    blob = [d for d in truth["debris"] if abs(d["x"] - 1300) < 15 and abs(d["y"] - 1300) < 15][0]
    xu, yu = cam.camera_to_sample(np.array([blob["x"], blob["y"]]))
    assert grid.blocked[grid.cell_of(xu, yu)]
    assert 0.0 < grid.blocked.mean() < 0.05
    r = truth["robots"][0]
    xu, yu = cam.camera_to_sample(np.array([r["x"], r["y"]]))
    assert not grid.blocked[grid.cell_of(xu, yu)]


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((100, 100), np.int32), "dtype"),
        (np.zeros((100, 100, 3), np.uint16), "2-D"),
        (np.full((100, 100), 7, np.uint16), "empty"),
        (np.zeros((10, 10), np.uint16) + np.eye(10, dtype=np.uint16), "too small"),
        (np.where(np.eye(100) > 0, np.nan, 1.0), "NaN"),
        ([[1, 2], [3, 4]], "numpy array"),
    ],
)
def test_validate_frame_rejects_bad_input(bad, message):
    with pytest.raises(FrameError, match=message):
        validate_frame(bad)
    with pytest.raises(FrameError):
        detect(bad)


def test_validate_frame_accepts_uint8_and_float():
    f = np.random.default_rng(1).random((80, 80))
    assert validate_frame(f).shape == (80, 80)
    assert validate_frame((f * 255).astype(np.uint8)[..., None]).shape == (80, 80)
    assert isinstance(detect((f * 255).astype(np.uint8)).robots, tuple)
    CameraModel()  # import check of the frames module used by occupancy


def test_otsu_threshold_is_skimages_to_the_bit():
    """The ring test's own Otsu threshold (numba) gives skimage's value, type and errors."""
    import warnings

    from oetdm.pipeline.otsu import threshold_otsu as ours
    from skimage.filters import threshold_otsu as theirs

    rng = np.random.default_rng(8)
    cases = [rng.random(int(rng.integers(2, 400))).astype(np.float32) for _ in range(300)]
    cases += [np.round(rng.random(200) * 5).astype(np.float32) / 5, rng.normal(0.9, 0.1, 361).astype(np.float32)]
    cases += [np.full(50, 0.5, np.float32), (np.full(80, 0.5) + (rng.random(80) > 0.9) * 1e-7).astype(np.float32)]
    cases += [np.array([1.0, np.nan], np.float32)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for v in cases:
            try:
                want = theirs(v)
            except ValueError:
                with pytest.raises(ValueError):
                    ours(v)
                continue
            got = ours(v)
            assert got == want and type(got) is type(want)
