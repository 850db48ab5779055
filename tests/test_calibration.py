"""Calibration on the distorted simulated rig: accuracy against the ground truth,
robustness to missing dots and stray spots, the file format."""

import json

import numpy as np
import pytest
from oetdm.pipeline.calibration import (
    Calibration,
    calibration_patterns,
    detect_dots,
    dot_grid,
    fit_calibration,
    ground_truth_error,
    run_calibration,
)
from oetdm.sim.layout import random_layout
from oetdm.sim.render import Renderer
from oetdm.sim.world import World


@pytest.fixture(scope="module")
def rig():
    world = World(random_layout(5, 3, 20, "medium"), seed=5)
    return world, Renderer(world, 5)


@pytest.fixture(scope="module")
def calibration(rig):
    world, renderer = rig
    return run_calibration(world.show, lambda: renderer.render(world), world.params.optics.dmd_shape)


def test_distortion_is_real(rig):
    world, _ = rig
    o = world.optics
    assert abs(o.k1) >= 0.008  # the sim really distorts: a homography would not do


def test_accuracy_against_ground_truth(rig, calibration):
    world, _ = rig
    dmd = world.params.optics.dmd_shape
    rms, mx = ground_truth_error(calibration, world.optics.dmd_to_camera, dmd, camera_shape=world.params.sensor_shape)
    assert rms <= 0.5 and mx < 1.5
    assert calibration.rms_px < 0.5 and calibration.holdout_rms_px < 0.6
    assert calibration.n_dots > 700
    # the inverse direction, camera px
    xs, ys = np.meshgrid(np.arange(40, 1240, 50.0), np.arange(40, 760, 50.0))
    d = np.stack([xs.ravel(), ys.ravel()], 1)
    err = np.hypot(*(calibration.dmd_to_camera(d) - world.optics.dmd_to_camera(d)).T)
    assert np.sqrt(np.mean(err**2)) < 0.75


def test_missing_dots_and_stray_spots(rig):
    world, renderer = rig
    dmd = world.params.optics.dmd_shape
    rng = np.random.default_rng(3)
    state = {"n": 0}

    def grab():
        f = renderer.render(world).astype(np.float32)
        state["n"] += 1
        f[300:520, 900:1200] = np.median(f)  # a region where no dot is seen (missing dots)
        for _ in range(6):  # stray bright spots that change from frame to frame
            x, y = rng.integers(50, 1990, 2)
            f[y - 3 : y + 4, x - 3 : x + 4] += 3000
        return f

    cal = run_calibration(world.show, grab, dmd)
    rms, _ = ground_truth_error(cal, world.optics.dmd_to_camera, dmd, camera_shape=world.params.sensor_shape)
    assert rms <= 0.5
    assert cal.n_rejected + (1000 - cal.extras["n_paired"]) > 20


def test_fit_rejects_mismatched_pairs(rig):
    world, _ = rig
    xs, ys = dot_grid(world.params.optics.dmd_shape)
    d = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    c = world.optics.dmd_to_camera(d) + np.random.default_rng(0).normal(0, 0.1, d.shape)
    bad = np.random.default_rng(1).choice(len(d), 40, replace=False)
    c[bad] += np.random.default_rng(2).uniform(-30, 30, (40, 2))
    cal = fit_calibration(c, d, world.params.optics.dmd_shape, world.params.sensor_shape)
    assert cal.n_rejected >= 35
    assert ground_truth_error(cal, world.optics.dmd_to_camera, world.params.optics.dmd_shape)[0] < 0.2
    with pytest.raises(ValueError, match="too few"):
        fit_calibration(c[:10], d[:10], (800, 1280), (2048, 2048))


def test_patterns_code_each_dot_uniquely():
    pats = calibration_patterns((800, 1280))
    kinds = [p.kind for p in pats]
    assert kinds[:2] == ["dark", "all"] and "row" in kinds and "col" in kinds
    assert kinds[2:6] == ["row", "row", "col", "col"]  # rows and columns alternate
    for p in pats[2:]:
        assert p.image.dtype == np.uint8 and p.image.shape == (800, 1280)
    blank = np.zeros((200, 200), np.float32)
    blank[50:55, 60:65] = 100
    assert np.allclose(detect_dots(blank + np.random.default_rng(0).normal(0, 1, blank.shape)), [[62, 52]], atol=0.3)


def test_save_load_round_trip(calibration, tmp_path):
    path = tmp_path / "calib.json"
    calibration.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "oetdm-calibration" and data["version"] == 1
    assert data["dmd_shape"] == [800, 1280] and data["camera_shape"] == [2048, 2048]
    back = Calibration.load(path)
    q = np.array([[1000.0, 900.0], [400.0, 1500.0]])
    assert np.allclose(back.camera_to_dmd(q), calibration.camera_to_dmd(q))
    assert np.allclose(back.dmd_to_camera(q / 2), calibration.dmd_to_camera(q / 2))
    data["version"] = 99
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="version"):
        Calibration.load(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        Calibration.load(path)


def test_the_bit_frames_read_at_the_dots_alone_give_the_whole_frames_blur():
    """Decoding reads each bit frame's blur at the dots only (no whole-frame blur or
    subtraction); the values are those of blurring the whole dark-subtracted frame and
    sampling it, inside, at the rim (reflected borders) and off the frame."""
    import cv2
    from oetdm.pipeline.calibration import _sample, blurred_at

    rng = np.random.default_rng(4)
    frame = rng.normal(3000, 300, (300, 420)).clip(0, 65535).astype(np.uint16)
    frame[100:110, 200:212] = 60000  # a bright dot
    dark = rng.normal(100, 10, frame.shape).astype(np.float32)
    xy = np.vstack(
        [
            rng.uniform(0, [419, 299], (500, 2)),
            rng.uniform(200, 212, (50, 2)),
            [[0.0, 0.0], [419.0, 299.0], [0.4, 150.2], [418.6, 3.3], [-0.6, 20.0], [30.0, 299.5], [-5, -5]],
        ]
    )
    for sigma, d in ((1.5, dark), (2.3, None)):
        diff = frame.astype(np.float32) - (0 if d is None else d)
        whole = _sample(cv2.GaussianBlur(diff, (0, 0), sigma), xy)
        got = blurred_at(frame, xy, sigma, d)
        assert got.shape == (len(xy),)
        np.testing.assert_allclose(got, whole, rtol=1e-6, atol=1e-3)
    assert whole[-1] == 0 and got[-1] == 0  # off the frame reads 0, as the remap does
