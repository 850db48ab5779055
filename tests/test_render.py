"""The brightfield renderer: ground truth agrees with the picture, frames are sane and
reproducible, the projected light lands where the optics say, the snapshot CLI works."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import tifffile
from oetdm.sim.layout import random_layout
from oetdm.sim.params import WorldParams
from oetdm.sim.render import CameraNoise, Renderer, RenderParams, multiply_window
from oetdm.sim.world import Layout, World

PARAMS = WorldParams()
SHAPE = PARAMS.robot.shape
PX = PARAMS.pixel_size_um
R_PX = SHAPE.outer_radius / PX


@pytest.fixture(scope="module")
def world() -> World:
    lay = random_layout(21, n_robots=4, n_spheres=30, debris="low", chamber_spheres=1, sphere_pairs=1)
    return World(lay, PARAMS, 21)


@pytest.fixture(scope="module")
def clean_world() -> World:
    """Robots and spheres without debris (for geometric checks)."""
    return World(random_layout(22, n_robots=5, n_spheres=40, debris="none"), PARAMS, 22)


def _noise_free(seed: int = 0) -> RenderParams:
    return replace(RenderParams(), camera=replace(CameraNoise(), enabled=False))


def test_frames_are_uint16_full_size_sane(world):
    frame = Renderer(world, 1).render(world)
    assert frame.dtype == np.uint16 and frame.shape == (2048, 2048)
    med = float(np.median(frame))
    assert 12000 < med < 24000
    assert frame.min() > 100 and frame.max() < 60000


def test_same_seed_same_frames_noise_differs(world):
    a, b = Renderer(world, 5), Renderer(world, 5)
    a1, a2 = a.render(world), a.render(world)
    b1, b2 = b.render(world), b.render(world)
    assert np.array_equal(a1, b1) and np.array_equal(a2, b2)
    diff = a1.astype(float) - a2.astype(float)
    rel = np.std(diff) / np.median(a1) / math.sqrt(2)
    assert 0.003 < rel < 0.03  # shot noise about 1 %: frames differ by noise only
    assert abs(np.mean(diff)) < 0.01 * np.median(a1)
    c1 = Renderer(world, 6).render(world)
    assert not np.array_equal(a1, c1)


def test_robot_centre_is_centre_of_its_dark_outline(clean_world):
    r = Renderer(clean_world, 2, _noise_free())
    t = r.transmission(clean_world).copy()
    truth = clean_world.truth()
    assert len(truth.robots) == 5
    for s in truth.targets:  # hide the spheres: only the robots' outlines count here
        cv2.circle(t, (int(round(s.x)), int(round(s.y))), 7, 1.0, -1)
    for rob in truth.robots:
        x0, y0 = int(rob.x) - 80, int(rob.y) - 80
        win = t[y0 : y0 + 161, x0 : x0 + 161]
        ys, xs = np.nonzero(win < 0.8)  # the dark refractive edges
        pts = np.stack([xs + x0, ys + y0], 1).astype(np.float32)
        (cx, cy), rad = cv2.minEnclosingCircle(pts)
        assert math.hypot(cx - rob.x, cy - rob.y) < 1.5, (rob, cx, cy)
        assert abs(rad - R_PX) < 3.0
        assert rob.radius == pytest.approx(R_PX)


def _dark_on_ray(t: np.ndarray, x: float, y: float, angle: float, r0: float, r1: float) -> int:
    rr = np.arange(r0, r1, 0.5)
    xs = np.round(x + rr * math.cos(angle)).astype(int)
    ys = np.round(y + rr * math.sin(angle)).astype(int)
    return int(np.sum(t[ys, xs] < 0.8))


def test_robot_heading_points_through_the_opening(clean_world):
    r = Renderer(clean_world, 2, _noise_free())
    t = r.transmission(clean_world).copy()
    for rob in clean_world.truth().robots:
        out = _dark_on_ray(t, rob.x, rob.y, rob.theta, 3, R_PX + 2)
        back = _dark_on_ray(t, rob.x, rob.y, rob.theta + math.pi, 3, R_PX + 2)
        side = _dark_on_ray(t, rob.x, rob.y, rob.theta + math.pi / 2, 3, R_PX + 2)
        assert out == 0 and back > 0 and side > 0, (rob, out, back, side)
        # The chamber is brighter than the body, which is brighter than the background.
        cham = t[int(rob.y), int(rob.x)]
        u = 0.5 * (SHAPE.chamber_radius + SHAPE.root_radius) / PX
        bx = int(round(rob.x - u * math.cos(rob.theta)))
        by = int(round(rob.y - u * math.sin(rob.theta)))
        assert cham > t[by, bx] > 1.0


def test_spheres_are_dark_rings_round_bright_cores(clean_world):
    frame = Renderer(clean_world, 3).render(clean_world).astype(np.float32)
    ys, xs = np.mgrid[-9:10, -9:10]
    rr = np.hypot(xs, ys)
    checked = 0
    for s in clean_world.truth().targets:
        ix, iy = int(round(s.x)), int(round(s.y))
        if not (20 < ix < 2028 and 20 < iy < 2028):
            continue
        win = frame[iy - 9 : iy + 10, ix - 9 : ix + 10]
        d = np.hypot(xs + ix - s.x, ys + iy - s.y)
        core = win[d < 1.0].mean()
        ring = win[(d > 2.2) & (d < 3.4)].mean()
        around = win[(rr > 7) & (rr < 9)].mean()
        assert ring < 0.85 * around and core > ring * 1.25, (s, core, ring, around)
        checked += 1
    assert checked >= 30


def test_debris_darkens_where_truth_says(world):
    r = Renderer(world, 4, _noise_free())
    t = r.transmission(world).copy()
    truth = world.truth()
    inside = [d for d in truth.debris if d.bbox[0] > 5 and d.bbox[1] > 5 and d.bbox[2] < 2040 and d.bbox[3] < 2040]
    assert len(inside) > 10
    for d in inside:
        x0, y0, x1, y1 = (int(math.floor(v)) for v in d.bbox)
        assert t[y0 : y1 + 2, x0 : x1 + 2].min() < 0.85, d
    # far from every object the substrate is clear
    assert np.median(t) == pytest.approx(1.0, abs=1e-3)


def test_projected_light_shows_where_the_optics_say():
    world = World(Layout(stage_offset_um=(3000.0, 3000.0)), PARAMS, 8)
    r = Renderer(world, 8, _noise_free())
    dark = r.render(world).astype(np.float32)
    img = np.zeros(PARAMS.optics.dmd_shape, np.uint8)
    spots = [(200, 150), (640, 400), (1100, 650)]
    for x, y in spots:
        cv2.circle(img, (x, y), 4, 255, -1)
    world.show(img)
    lit = r.render(world).astype(np.float32)
    gain = lit / dark - 1
    c = r.params.illumination.light_contrast
    for x, y in spots:
        cx, cy = world.optics.dmd_to_camera(np.array([x, y], float))
        ix, iy = int(round(cx)), int(round(cy))
        win = gain[iy - 15 : iy + 16, ix - 15 : ix + 16]
        assert 0.5 * c < win.max() < 1.2 * c
        m = cv2.moments(np.clip(win - 0.1 * c, 0, None))
        mx, my = m["m10"] / m["m00"] + ix - 15, m["m01"] / m["m00"] + iy - 15
        assert math.hypot(mx - cx, my - cy) < 0.7, (x, y, mx, my, cx, cy)
    expected = c * r.light_in_camera(world)  # everywhere else: black level only
    assert np.abs(gain - expected).max() < 0.1 * c


def test_render_with_truth_serialises_world_truth(world):
    frame, truth = Renderer(world, 9).render_with_truth(world)
    scene = world.truth()
    assert len(truth["robots"]) == len(scene.robots) and len(truth["targets"]) == len(scene.targets)
    for rec, rob in zip(truth["robots"], scene.robots):
        assert rec["x"] == rob.x and rec["theta"] == rob.theta and "cut_by_border" in rec
    for rec in truth["debris"]:
        assert set(rec) >= {"x", "y", "area", "bbox", "kind"} and len(rec["bbox"]) == 4
    json.dumps(truth)


def test_snapshot_cli_writes_frame_truth_preview(tmp_path):
    from oetdm.daemon.cli import main

    code = main(
        [
            "sim",
            "snapshot",
            "--seed",
            "3",
            "--out",
            str(tmp_path),
            "--robots",
            "2",
            "--spheres",
            "8",
            "--debris",
            "low",
            "--light",
            "none",
            "--preview",
        ]
    )
    assert code == 0
    frame = tifffile.imread(tmp_path / "frame_3.tif")
    assert frame.dtype == np.uint16 and frame.shape == (2048, 2048)
    truth = json.loads((tmp_path / "truth_3.json").read_text())
    assert len(truth["robots"]) == 2 and len(truth["targets"]) == 8
    assert set(truth["robots"][0]) >= {"x", "y", "radius", "theta", "cut_by_border"}
    assert (tmp_path / "preview_3.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "argv", [["--robots", "-1"], ["--debris", "lots"], ["--robots", "x"], ["--light-contrast", "2"]]
)
def test_snapshot_bad_arguments_exit_2(tmp_path, argv, capsys):
    from oetdm.daemon.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["sim", "snapshot", "--out", str(tmp_path), *argv])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_snapshot_impossible_request_exit_2(tmp_path, capsys):
    from oetdm.daemon.cli import main

    code = main(["sim", "snapshot", "--out", str(tmp_path), "--robots", "0", "--chamber-spheres", "1"])
    assert code == 2
    assert "robot" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_moving_the_stage_shifts_the_picture_by_the_same_amount(world):
    r = Renderer(world, 4, _noise_free())
    before = r.transmission(world).copy()
    start = world.stage_offset_um
    shift_px = (7.3, -4.6)
    try:
        world.set_stage_offset_um((start[0] + shift_px[0] * PX, start[1] + shift_px[1] * PX))
        after = r.transmission(world).copy()
    finally:
        world.set_stage_offset_um(start)
    # the sample moves the other way in the image: after(p) = before(p + shift)
    a, b = before[300:1700, 300:1700], after[300:1700, 300:1700]
    (dx, dy), _ = cv2.phaseCorrelate(np.float64(b - 1), np.float64(a - 1))
    assert dx == pytest.approx(shift_px[0], abs=0.15) and dy == pytest.approx(shift_px[1], abs=0.15)


# ------------------------------------------------------------------ appearance families
def test_paper_family_is_the_default_look(world):
    from oetdm.sim.appearance import FAMILIES

    a = Renderer(world, 4).render(world)
    b = Renderer(world, 4, FAMILIES["paper"].render_params()).render(world)
    assert np.array_equal(a, b)


def test_families_change_the_look_not_the_geometry(clean_world):
    """A dark body is darker than the substrate, a bright outline brighter at the rim; the
    8- and 12-bit cameras give their codes; the glow spreads light round the patterns."""
    from oetdm.sim.appearance import FAMILIES, random_appearance
    from oetdm.sim.snapshot import trap_pattern

    w = clean_world
    x, y = w.camera.sample_to_camera(w.rob_xy[:1])[0]
    th = float(w.rob_theta[0])

    def body_level(look):
        f = (
            Renderer(w, 1, replace(look.render_params(), camera=replace(look.render_params().camera, enabled=False)))
            .render(w)
            .astype(float)
        )
        # on the body, opposite the opening, between chamber and root radius
        r = 0.5 * (SHAPE.chamber_radius + SHAPE.root_radius) / PX
        px, py = int(round(x - r * math.cos(th))), int(round(y - r * math.sin(th)))
        return f[py - 2 : py + 3, px - 2 : px + 3].mean() / np.median(f)

    assert body_level(FAMILIES["paper"]) > 1.0 > body_level(FAMILIES["dark_body"])
    f8 = Renderer(w, 1, FAMILIES["usb_8bit"].render_params()).render(w)
    assert f8.dtype == np.uint8 and 60 < np.median(f8) < 200
    f12 = Renderer(w, 1, FAMILIES["defocus_12bit"].render_params()).render(w)
    assert f12.dtype == np.uint16 and f12.max() <= 4095 and np.median(f12) > 1000
    # glow: brighter just outside the lit patterns than the plain light contrast gives
    w.show(trap_pattern(w))
    try:
        lit = Renderer(w, 1, FAMILIES["glow"].render_params()).light_in_camera(w) > 0.5
        near = (cv2.dilate(lit.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0) & ~lit
        glow_rp = FAMILIES["glow"].render_params()
        plain = replace(glow_rp, illumination=replace(glow_rp.illumination, glow=0.0))
        g = Renderer(w, 1, glow_rp).illumination(w)
        p = Renderer(w, 1, plain).illumination(w)
        assert float((g[near] / p[near]).mean()) > 1.02
    finally:
        w.show(np.zeros(w.params.optics.dmd_shape, np.uint8))
    # random draws are seeded and stay in range
    a, b = random_appearance(np.random.default_rng(5)), random_appearance(np.random.default_rng(5))
    assert a == b and 0.85 <= a.pixel_scale <= 1.15 and a.bit_depth in (8, 12, 16)


def test_bad_appearance_is_refused():
    from oetdm.sim.appearance import Appearance, family

    with pytest.raises(ValueError, match="bit_depth"):
        Appearance(bit_depth=9)
    with pytest.raises(ValueError, match="pixel_scale"):
        Appearance(pixel_scale=3.0)
    with pytest.raises(ValueError, match="unknown appearance family 'nope'"):
        family("nope")


def _whole_frame_transmission(r: Renderer, w: World) -> np.ndarray:
    """``blur_psf(T)`` stamped and blurred over the whole frame."""
    canvas = r.debris_layer(w).copy()
    for patch, x0, y0 in r._patches(w):
        multiply_window(canvas, patch, x0, y0)
    return cv2.GaussianBlur(canvas, (0, 0), r.params.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)


def test_windowed_light_and_blur_equal_the_whole_frame_as_things_move(world):
    """The renderer works out the projected light only where the camera sees lit DMD
    windows and the PSF blur only round the sprites, over cached all-black and debris
    results; after the light changes, goes dark, the robots move and the stage moves,
    each equals the whole-frame computation to the bit."""
    from oetdm.sim.snapshot import trap_pattern

    w = world.frozen()
    r = Renderer(w, 4)
    c = r.params.illumination.light_contrast
    dmd = w.params.optics.dmd_shape
    corner = np.zeros(dmd, np.uint8)
    corner[:6, :9] = 255
    corner[-4:, -30:] = 255
    for step, image in enumerate([trap_pattern(w), np.zeros(dmd, np.uint8), corner, trap_pattern(w)]):
        w.show(image)
        if step == 3:
            w.rob_xy = w.rob_xy + (11.3, -6.7)
            w.sph_xy = w.sph_xy + (-3.2, 4.9)
        if step == 2:
            w.set_stage_offset_um((w.stage_offset_um[0] + 4.5, w.stage_offset_um[1] - 2.0))
        illum = r.illumination(w)
        ref = r._background * (1 + c * r.light_in_camera(w)) if not w.light.is_dark else r._background
        assert np.array_equal(illum, ref), step
        assert np.array_equal(r.transmission(w), _whole_frame_transmission(r, w)), step
