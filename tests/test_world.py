"""Physics of the simulated world: robots follow light, spheres diffuse, cage, ride and slip."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from oetdm.pipeline.patterns import annulus_radii_um, draw_annulus, draw_robot_sprite
from oetdm.sim.params import WorldParams
from oetdm.sim.world import DebrisShape, Layout, World

TICK = 1 / 60
Y = 1600.0


def sprite_image(world: World, poses, annuli=()) -> np.ndarray:
    img = np.zeros(world.params.optics.dmd_shape, np.uint8)
    for x, y, th in poses:
        draw_robot_sprite(img, world.params.robot.shape, x, y, th, world.sample_to_dmd)
    inner, outer = annulus_radii_um(world.params.sphere.radius_um)
    for x, y in annuli:
        draw_annulus(img, x, y, inner, outer, world.sample_to_dmd)
    return img


def move_trap(world: World, start, end, speed_um_s: float, dt_s: float = 0.005, settle_s: float = 0.3, robot: int = 0):
    """Slide robot ``robot``'s trap from ``start`` to ``end`` at ``speed_um_s``; returns the
    largest distance between trap and robot, and the trap's final point."""
    length = math.dist(start, end)
    duration = length / speed_um_s
    worst, t = 0.0, 0.0
    heading = math.atan2(end[1] - start[1], end[0] - start[0])
    while t < duration + settle_s:
        f = min(t / duration, 1.0)
        p = (start[0] + f * (end[0] - start[0]), start[1] + f * (end[1] - start[1]))
        world.show(sprite_image(world, [(p[0], p[1], heading)]))
        world.advance(TICK, dt_s)
        t += TICK
        worst = max(worst, math.dist(p, world.rob_xy[robot]))
    return worst, end


def one_robot(x=1000.0, y=Y, theta=0.0, spheres=(), debris=(), seed=0, params=None) -> World:
    return World(Layout(robots=[(x, y, theta)], spheres=list(spheres), debris=list(debris)), params=params, seed=seed)


def test_slow_trap_carries_robot_along_a_millimetre():
    w = one_robot()
    worst, end = move_trap(w, (1000.0, Y), (2000.0, Y), 65.0)
    assert worst < 5.0
    assert math.dist(w.rob_xy[0], end) < 2.0


def test_trap_faster_than_the_robot_loses_it():
    w = one_robot()
    _, end = move_trap(w, (1000.0, Y), (2000.0, Y), 5000.0)
    assert math.dist(w.rob_xy[0], end) > 500.0
    assert w.rob_lit[0] < 0.1  # the trap went on without it


@pytest.mark.parametrize("jump_um, follows", [(40.0, True), (180.0, False)])
def test_a_trap_that_jumps_beyond_the_capture_range_loses_its_robot(jump_um, follows):
    w = one_robot()
    w.show(sprite_image(w, [(1000.0 + jump_um, Y, 0.0)]))
    w.advance(1.0)
    assert (math.dist(w.rob_xy[0], (1000.0 + jump_um, Y)) < 2.0) is follows


def test_robot_turns_towards_a_rotated_sprite():
    w = one_robot(theta=0.0)
    w.show(sprite_image(w, [(1000.0, Y, 0.4)]))
    w.advance(2.0)
    assert abs(w.rob_theta[0] - 0.4) < 0.02
    assert math.dist(w.rob_xy[0], (1000.0, Y)) < 1.0


def test_held_sphere_stays_put_for_a_minute_while_a_free_one_drifts():
    w = World(Layout(spheres=[(1400.0, 1400.0), (1600.0, 1400.0)]), seed=3)
    w.show(sprite_image(w, [], annuli=[(1400.0, 1400.0)]))
    worst = 0.0
    for _ in range(600):
        w.advance(0.1, 0.01)
        worst = max(worst, math.dist(w.sph_xy[0], (1400.0, 1400.0)))
    assert worst < 1.0
    assert math.dist(w.sph_xy[1], (1600.0, 1400.0)) > 5.0


def test_sphere_diffusion_matches_stokes_einstein():
    params = replace(WorldParams(), sphere=replace(WorldParams().sphere, drift_um_s=(0.0, 0.0)))
    start = [(1000.0 + 30 * (i % 20), 1000.0 + 30 * (i // 20)) for i in range(400)]
    w = World(Layout(spheres=start), params=params, seed=5)
    w.advance(20.0, 0.05)
    msd = np.mean(np.sum((w.sph_xy - np.array(start)) ** 2, axis=1))
    expected = 4 * params.sphere.diffusion_um2_s * 20.0
    assert abs(msd / expected - 1) < 0.15


def carry_slips(speed_um_s: float, seeds=(0, 1, 2)) -> tuple[int, int]:
    """Slips and captures when carrying four spheres 300 µm at a speed."""
    slips = captures = 0
    for seed in seeds:
        offsets = [(0, 0), (10, 8), (-10, 6), (5, -12)]
        w = one_robot(spheres=[(1000.0 + dx, Y + dy) for dx, dy in offsets], seed=seed)
        move_trap(w, (1000.0, Y), (1300.0, Y), speed_um_s, settle_s=0.1)
        slips += sum(e.kind == "slipped" for e in w.events)
        captures += sum(e.kind == "captured" for e in w.events)
    return slips, captures


def test_spheres_slip_under_a_fast_robot_not_a_slow_one():
    slow_slips, slow_caught = carry_slips(65.0)
    fast_slips, fast_caught = carry_slips(700.0)
    assert slow_caught == fast_caught == 12
    assert slow_slips == 0
    assert fast_slips >= 4


def test_slip_rate_grows_with_speed():
    sp = WorldParams().sphere
    assert sp.slip_rate_per_s(65.0) * (1000 / 65.0) < 0.01  # 1 mm at 65 µm/s: < 1 % loss
    assert sp.slip_rate_per_s(500.0) * (1000 / 500.0) > 0.5  # 1 mm at 500 µm/s: often lost


def test_robot_stops_at_debris_and_records_the_contact():
    blob = np.array(
        [[1400.0 + 30 * math.cos(a), Y + 30 * math.sin(a)] for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)]
    )
    w = one_robot(debris=[DebrisShape(blob)])
    move_trap(w, (1000.0, Y), (1800.0, Y), 65.0)
    radius = w.params.robot.shape.outer_radius
    assert w.rob_xy[0, 0] < 1400.0 - 30.0 - radius + 3.0  # stopped short, not through
    assert w.rob_xy[0, 0] > 1200.0
    kinds = [e.kind for e in w.events]
    assert kinds.count("contact_debris") >= 1


def test_robots_do_not_pass_through_each_other():
    w = World(Layout(robots=[(1000.0, Y, 0.0), (1600.0, Y, math.pi)]), seed=0)
    for step in range(int(6.0 / TICK)):
        s = min(65.0 * step * TICK, 300.0)
        w.show(sprite_image(w, [(1000.0 + s, Y, 0.0), (1600.0 - s, Y, math.pi)]))
        w.advance(TICK)
    gap = math.dist(w.rob_xy[0], w.rob_xy[1])
    assert gap >= 2 * w.params.robot.shape.outer_radius - 1e-6
    assert any(e.kind == "contact_robot" for e in w.events)


def test_sphere_is_collected_carried_and_released_with_annuli():
    sphere = (1260.0, Y)
    w = one_robot(spheres=[sphere])
    # Collect: annulus holds the sphere while the robot comes over it, then goes off.
    for step in range(int(5.0 / TICK)):
        s = min(65.0 * step * TICK, 260.0)
        w.show(sprite_image(w, [(1000.0 + s, Y, 0.0)], annuli=[sphere] if s < 260.0 else []))
        w.advance(TICK)
    assert w.sph_carrier[0] == 0
    goal = (1560.0, Y)
    move_trap(w, sphere, goal, 65.0)
    assert math.dist(w.sph_xy[0], goal) < 5.0 and w.sph_carrier[0] == 0
    # Release: an annulus on the goal, the robot backs away.
    for step in range(int(5.0 / TICK)):
        s = min(65.0 * step * TICK, 260.0)
        w.show(sprite_image(w, [(goal[0] - s, Y, 0.0)], annuli=[goal]))
        w.advance(TICK)
    assert w.sph_carrier[0] == -1
    assert math.dist(w.sph_xy[0], goal) < 2.0
    assert [e.kind for e in w.events if e.kind in ("captured", "released")] == ["captured", "released"]


def test_same_seed_same_world():
    def run(seed):
        w = one_robot(spheres=[(1300.0, Y), (900.0, 1500.0)], seed=seed)
        move_trap(w, (1000.0, Y), (1200.0, Y), 200.0)
        return w.rob_xy.copy(), w.sph_xy.copy()

    a, b, c = run(4), run(4), run(5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])


def test_trajectory_converges_as_the_time_step_shrinks():
    params = replace(WorldParams(), brownian=False)

    def end_pose(dt):
        w = one_robot(params=params)
        track = []
        for step in range(int(2.0 / TICK)):
            s = 200.0 * step * TICK
            w.show(sprite_image(w, [(1000.0 + s, Y + 0.3 * s, 0.3)]))
            w.advance(TICK, dt)
            track.append(w.rob_xy[0].copy())
        return np.array(track)

    coarse, fine, finest = end_pose(TICK / 2), end_pose(TICK / 8), end_pose(TICK / 32)
    err_coarse = np.abs(coarse - finest).max()
    err_fine = np.abs(fine - finest).max()
    assert err_fine < 0.5
    assert err_fine <= err_coarse + 1e-9


def test_bad_projector_images_are_refused_and_change_nothing():
    w = one_robot()
    w.show(sprite_image(w, [(1000.0, Y, 0.0)]))
    before = w.light.intensity.copy()
    with pytest.raises(ValueError, match="shape"):
        w.show(np.zeros((10, 10), np.uint8))
    with pytest.raises(TypeError, match="uint8"):
        w.show(np.zeros(w.params.optics.dmd_shape, np.int32))
    assert np.array_equal(w.light.intensity, before)
    with pytest.raises(ValueError):
        w.step(0.0)


def test_overlapping_or_outside_robots_are_refused():
    with pytest.raises(ValueError, match="overlap"):
        World(Layout(robots=[(1000.0, Y, 0.0), (1100.0, Y, 0.0)]))
    with pytest.raises(ValueError, match="inside the device"):
        World(Layout(robots=[(20.0, Y, 0.0)]))


def test_light_moves_with_the_stage():
    """The DMD is fixed to the camera: moving the stage moves the light over the sample."""
    w = one_robot()
    img = sprite_image(w, [(1000.0, Y, 0.0)])
    w.show(img)
    lit_before = w.light_at(np.array([1000.0, Y + 60.0]))
    w.set_stage_offset_um((500.0, 0.0))
    assert w.light_at(np.array([1500.0, Y + 60.0])) == pytest.approx(lit_before, abs=1e-6)


def test_an_image_shown_ahead_of_the_world_acts_from_its_own_time():
    """A world stepped in chunks (a busy machine) takes each image from the time it was
    shown: the camera sees the newest at once, the robot feels it only from then on."""
    w = one_robot()
    w.show(sprite_image(w, [(1000.0, Y, 0.0)]))
    w.advance(0.3)
    held, before = w.rob_xy[0].copy(), w.light.intensity.copy()
    w.show(sprite_image(w, [(1030.0, Y, 0.0)]), at_s=w.t_s + 0.2)
    shown = w.light.intensity.copy()
    assert not np.array_equal(shown, before)  # what a camera sees: the new image
    w.advance(0.19)  # before the image's time: the robot stays in the old trap
    assert math.dist(w.rob_xy[0], held) < 0.5
    w.advance(0.5)
    assert math.dist(w.rob_xy[0], (1030.0, Y)) < 2.0
    assert np.array_equal(w.light.intensity, shown)


def test_an_image_acts_from_its_own_time_inside_a_long_step():
    """A catch-up in long steps still switches the light at each image's time: the step
    ends there. Before, a step took the light of its start for its whole length, and an
    image shown 15 ms into a 40 ms step had not acted at all by the step's end."""
    w = one_robot()
    w.show(sprite_image(w, [(1000.0, Y, 0.0)]))
    w.advance(0.3)
    start = w.rob_xy[0].copy()
    w.show(sprite_image(w, [(1030.0, Y, 0.0)]), at_s=w.t_s + 0.015)
    fine = one_robot()  # the same, stepped finely
    fine.show(sprite_image(fine, [(1000.0, Y, 0.0)]))
    fine.advance(0.3)
    fine.show(sprite_image(fine, [(1030.0, Y, 0.0)]), at_s=fine.t_s + 0.015)
    w.advance(0.04, dt_s=0.04)
    fine.advance(0.04, dt_s=0.0025)
    moved = w.rob_xy[0][0] - start[0]
    assert moved > 0.5, moved  # the new trap pulled it for the last 25 ms
    assert moved == pytest.approx(fine.rob_xy[0][0] - start[0], rel=0.25)
    assert w.t_s == pytest.approx(fine.t_s)


def test_a_real_time_world_takes_images_without_its_lock_and_in_time_order():
    """While the physics holds the world's lock, a projector hands images over at once
    (it used to wait for the chunk and miss frames); each is stamped with the world time
    of its showing, in order."""
    import threading

    from oetdm.devices.projector.pattern import show_on_world
    from oetdm.sim.clock import RealTimeWorld

    w = one_robot()
    rtw = RealTimeWorld(w).start()
    try:
        images = [sprite_image(w, [(1000.0 + 2.0 * i, Y, 0.0)]) for i in range(3)]
        with rtw.lock:  # a chunk of physics in progress
            done = threading.Event()
            t = threading.Thread(target=lambda: ([show_on_world(w, rtw.lock, im) for im in images], done.set()))
            t.start()
            assert done.wait(30), "the hand-over waited for the world's lock"
            stamps = [at for at, _ in w._pending_light]
            newest = w.light.intensity.copy()
        assert len(stamps) == 3 and stamps == sorted(stamps) and stamps[0] >= w.t_s
    finally:
        rtw.stop()
    assert w.time_source is None and not w._pending_light
    assert np.array_equal(w.light.intensity, newest)  # the last image is in force


def test_a_long_catch_up_is_done_in_short_chunks_and_no_time_is_lost():
    """The physics thread, behind by 1.5 s (a busy spell), steps at most ``max_chunk_s`` of
    world time between two pauses (at a real-time priority one long catch-up would keep a
    one-core machine's other threads off for about a second), and the rest stays owed:
    nothing is lost. A camera's catch-up before it looks still brings the world to now."""
    from oetdm.sim.clock import RealTimeWorld

    wall = [100.0]
    w = one_robot()
    rtw = RealTimeWorld(w, clock=lambda: wall[0])
    t0 = w.t_s
    wall[0] += 1.5
    rtw.catch_up(at_most_s=rtw.max_chunk_s)
    assert w.t_s - t0 == pytest.approx(rtw.max_chunk_s, abs=1e-9)
    rtw.catch_up(at_most_s=rtw.max_chunk_s)
    assert w.t_s - t0 == pytest.approx(2 * rtw.max_chunk_s, abs=1e-9)
    rtw.catch_up()  # the camera's: all that is owed
    assert w.t_s - t0 == pytest.approx(1.5, abs=1e-9) and rtw.time_lost_s == 0.0
    wall[0] += 3.0  # beyond the 2 s bound: the excess is lost, once
    rtw.catch_up(at_most_s=rtw.max_chunk_s)
    assert rtw.time_lost_s == pytest.approx(1.0, abs=1e-9)
    rtw.catch_up()
    assert w.t_s - t0 == pytest.approx(3.5, abs=1e-9) and rtw.time_lost_s == pytest.approx(1.0, abs=1e-9)


def _whole_image_light(image: np.ndarray, w: World) -> np.ndarray:
    """The light field's intensity worked out over the whole DMD (float32)."""
    import cv2

    o = w.params.optics
    f = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else np.clip(image.astype(np.float32), 0, 1)
    f = cv2.GaussianBlur(f, (0, 0), o.blur_dmd_px, borderType=cv2.BORDER_CONSTANT)
    return o.black_level + (1 - o.black_level) * f * w._gain


def test_light_field_worked_out_round_the_lit_parts_equals_the_whole_image():
    """The blur and gain are worked out only in windows round the lit pixels; the result
    is that of the whole image, to the bit, for traps, stray dots, edges and floats."""
    from oetdm.sim.optics import LightField

    w = one_robot()
    shape = w.params.optics.dmd_shape
    rng = np.random.default_rng(3)
    edges = np.zeros(shape, np.uint8)
    edges[0:3, :5] = 255
    edges[-2:, 600:700] = 9
    edges[400, -1] = 1
    images = [
        sprite_image(w, [(1000.0, Y, 0.3), (1400.0, Y + 300, 2.0)], [(1250.0, Y - 200)]),
        edges,
        ((rng.random(shape) > 0.999) * 200).astype(np.uint8),
        np.full(shape, 255, np.uint8),
        np.zeros(shape, np.uint8),
        np.where(rng.random(shape) > 0.998, rng.random(shape), 0.0).astype(np.float32),
    ]
    for img in images:
        light = LightField(img, w.params.optics, w._gain)
        assert light.intensity.dtype == np.float32
        assert np.array_equal(light.intensity, _whole_image_light(img, w))
        assert light.is_dark == (not img.any())
    boxes = LightField(images[0], w.params.optics, w._gain).boxes
    assert 1 <= len(boxes) <= 3 and sum((b[1] - b[0]) * (b[3] - b[2]) for b in boxes) < 0.2 * shape[0] * shape[1]


def test_light_sampled_from_its_windows_equals_a_remap_of_the_whole_dmd():
    """The physics samples the light from the lit windows alone (no whole-DMD array per
    tick); at every point, in a window, on its rim, between windows, on the DMD's edges
    and off it, the value is that of a remap of the whole intensity, to the bit."""
    import cv2
    from oetdm.sim.optics import LightField

    w = one_robot()
    shape = w.params.optics.dmd_shape
    h, wd = shape
    rng = np.random.default_rng(11)
    edges = np.zeros(shape, np.uint8)
    edges[0:3, :5] = 255
    edges[-2:, 600:700] = 9
    edges[400, -1] = 1
    edges[h // 2 - 20 : h // 2 + 20, wd // 2 - 30 : wd // 2 + 30] = 255
    images = [
        sprite_image(w, [(1000.0, Y, 0.3), (1400.0, Y + 300, 2.0)], [(1250.0, Y - 200)]),
        edges,
        ((rng.random(shape) > 0.9995) * 200).astype(np.uint8),
        np.full(shape, 255, np.uint8),
        np.zeros(shape, np.uint8),
    ]
    for img in images:
        light = LightField(img, w.params.optics, w._gain)
        pts = [rng.uniform([-3, -3], [wd + 3, h + 3], (20000, 2))]
        for y0, y1, x0, x1 in light.boxes:  # crowd the windows' rims, where a shortcut would show
            for bx, by in ((x0, y0), (x1, y1), (x0, y1), (x1, y0)):
                pts.append(np.array([bx, by]) + rng.uniform(-3, 3, (400, 2)))
        xy = np.vstack(pts).astype(np.float32)
        whole = cv2.remap(
            np.array(light.intensity), xy.reshape(1, -1, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        ).reshape(-1)
        got = light.sample(xy)
        assert got.dtype == np.float32 and got.shape == (len(xy),)
        assert np.array_equal(got, whole), (np.abs(got - whole).max(), int((got != whole).sum()))
        assert light.sample(xy.reshape(-1, 4, 2)).shape == (len(xy) // 4, 4)


def test_the_same_image_shown_again_keeps_its_light_field_a_new_one_gets_its_own():
    w = one_robot()
    a = sprite_image(w, [(1000.0, Y, 0.0)])
    w.show(a)
    first = w.light
    a[:] = 0  # the caller reuses its buffer: the world kept a copy
    w.show(sprite_image(w, [(1000.0, Y, 0.0)]))
    assert w.light is first
    b = sprite_image(w, [(1003.0, Y, 0.0)])
    w.show(b)
    assert w.light is not first and np.array_equal(w.light.intensity, _whole_image_light(b, w))
    w.show(b.astype(bool))  # the same pixels in another dtype are another image
    assert w.light is not first


def test_grid_lookup_kernel_matches_the_numpy_bilinear_expression():
    from oetdm.pipeline.gridlookup import grid_lookup

    rng = np.random.default_rng(5)
    table = rng.normal(size=(40, 60, 2)) * 100
    q = np.stack([rng.uniform(-20, 60 * 8 + 20, 5000), rng.uniform(-20, 40 * 8 + 20, 5000)], 1)
    out, ok = grid_lookup(table, (3.0, -2.0), 8.0, q)
    gx, gy = (q[:, 0] - 3.0) / 8.0, (q[:, 1] + 2.0) / 8.0
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    assert np.array_equal(ok, (ix >= 0) & (iy >= 0) & (ix < 59) & (iy < 39))
    ixc, iyc = np.clip(ix, 0, 58), np.clip(iy, 0, 38)
    fx, fy = (gx - ixc)[:, None], (gy - iyc)[:, None]
    t = table
    ref = (t[iyc, ixc] * (1 - fx) + t[iyc, ixc + 1] * fx) * (1 - fy) + (
        t[iyc + 1, ixc] * (1 - fx) + t[iyc + 1, ixc + 1] * fx
    ) * fy
    assert np.array_equal(out, ref)


def test_grid_raster_is_the_look_up_of_every_pixel_cast_to_float32():
    """The camera's remap maps come from one pass over the pixels; they are the numbers
    the look-up of the whole pixel grid gave, to the bit, inside and off the table."""
    from oetdm.pipeline.gridlookup import grid_lookup, grid_raster

    rng = np.random.default_rng(8)
    table = rng.normal(size=(12, 20, 2)) * 300
    origin, step, shape = (-16.0, -9.5), 8.0, (90, 170)  # the raster runs past the table's far edges
    mx, my, ok = grid_raster(table, origin, step, shape)
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    ref, ref_ok = grid_lookup(table, origin, step, np.stack([xs, ys], axis=-1))
    assert mx.dtype == my.dtype == np.float32 and mx.shape == shape
    assert np.array_equal(ok, ref_ok) and not ok.all() and ok.any()
    assert np.array_equal(mx, ref[..., 0].astype(np.float32)) and np.array_equal(my, ref[..., 1].astype(np.float32))
    with pytest.raises(ValueError, match="two values"):
        grid_raster(table[..., :1], origin, step, shape)


def test_a_real_time_world_has_its_physics_compiled_before_its_clock_starts():
    """Compiling inside the first real-time step took seconds the world then dropped as
    lost time (8 s in the first run of a fresh clone). In a fresh interpreter, with a clock
    that never moves (so the physics thread takes no step), every kernel of the step is
    compiled once ``start()`` returns."""
    import subprocess
    import sys

    script = """
import numba
from oetdm.sim import physics_kernels, world as world_module
from oetdm.sim.clock import RealTimeWorld
from oetdm.sim.world import Layout, World

inlined = {physics_kernels._smoothstep}  # compiled into the kernels that call it
kernels = [f for m in (physics_kernels, world_module) for f in vars(m).values()
           if isinstance(f, numba.core.registry.CPUDispatcher) and f.__module__ == m.__name__
           and f not in inlined]
assert kernels and all(not k.signatures for k in kernels), "compiled before start"
rtw = RealTimeWorld(World(Layout(robots=[(2000.0, 2000.0, 0.0)]), seed=1), clock=lambda: 0.0)
rtw.start()
try:
    print(sorted(k.__name__ for k in kernels if not k.signatures))
    print(rtw.steps)
finally:
    rtw.stop()
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    uncompiled, steps = out.stdout.split("\n")[:2]
    assert uncompiled == "[]", f"kernels left to compile in the first step: {uncompiled}"
    assert steps == "0"
