"""The Micro-Manager camera driver against the simulated camera device in the same core."""

from __future__ import annotations

import math
import time
from pathlib import Path

import anyio
import numpy as np
import pytest
from devices_fixtures import anyio_backend  # noqa: F401
from oetdm import devices
from oetdm.devices.camera import MMCamera, MMCameraSettings, twin_camera
from oetdm.devices.errors import DeviceDisconnected, DeviceFrameTooLarge, DeviceTimeout
from oetdm.sim.render import Renderer
from oetdm.sim.world import Layout, World

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

SIM_CFG = Path(devices.__file__).parent / "data" / "sim_camera.cfg"


@pytest.fixture
def scene() -> World:
    """A robot and two spheres in the field of view, and a trap lit under the robot."""
    w = World(
        Layout(
            robots=[(2200.0, 3100.0, 0.4)],
            spheres=[(2600.0, 3000.0), (1800.0, 3500.0)],
            stage_offset_um=(1000.0, 2000.0),
        ),
        seed=7,
    )
    img = np.zeros(w.params.optics.dmd_shape, np.uint8)
    img[300:360, 500:560] = 255
    w.show(img)
    return w


def settings(**kw) -> MMCameraSettings:
    # Generous call and frame limits: on a busy machine a render of the simulated frame
    # took more than 3 s, and these tests are about what the driver does, not how fast the
    # machine is (frame rates are benchmark figures). The tests of timeouts set their own.
    base = dict(exposure_ms=5.0, call_timeout_s=30.0, frame_timeout_s=30.0)
    base.update(kw)
    return MMCameraSettings(**base)


async def test_a_frame_from_the_core_is_the_worlds_render(scene):
    cam, _ = twin_camera(scene, Renderer(scene, seed=11), settings())
    async with cam:
        frame = await cam.snap()
        reference = Renderer(scene, seed=11).render(scene)  # same seed, same world state
        assert frame.image.dtype == np.uint16 and frame.image.shape == (2048, 2048)
        assert np.array_equal(frame.image, reference)
        assert cam.health().counters["frames"] == 1 and cam.health().ok


async def test_exposure_and_binning(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=1), settings())
    async with cam:
        await cam.set_exposure_ms(60.0)
        assert await cam.exposure_ms() == pytest.approx(60.0)
        t0 = time.monotonic()
        await cam.snap()
        assert time.monotonic() - t0 >= 0.06
        await cam.set_exposure_ms(5.0)
        await cam.set_binning(2)
        binned = (await cam.snap()).image
        assert binned.shape == (1024, 1024)
        full = Renderer(scene, seed=1)
        full.render(scene)  # the camera rendered one frame before this one
        expected = full.render(scene).reshape(1024, 2, 1024, 2).mean(axis=(1, 3)).astype(np.uint16)
        assert np.array_equal(binned, expected)
        with pytest.raises(ValueError, match=r"binning 3 .*allowed: 1, 2, 4"):
            await cam.set_binning(3)
        with pytest.raises(ValueError, match="exposure"):
            await cam.set_exposure_ms(-1.0)
        assert device.get_binning() == 2 and device.get_exposure() == 5.0


async def test_continuous_acquisition_has_ordered_timestamped_frames(scene):
    cam, _ = twin_camera(scene, Renderer(scene, seed=2), settings(exposure_ms=25.0))
    async with cam:
        await cam.start_stream()
        frames = [await cam.next_frame() for _ in range(12)]
        await cam.stop_stream()
    idx = [f.device_index for f in frames]
    assert idx == list(range(idx[0], idx[0] + 12))
    dt = np.diff([f.t_s for f in frames])
    # never faster than the exposure; how much slower depends on how busy the machine is
    # (the frame rate itself is a figure of tests/bench, not a test)
    assert np.all(dt > 0) and np.median(dt) >= 0.025 - 0.002
    assert frames[-1].metadata["Camera"] == "Camera"
    assert cam.health().counters.get("dropped", 0) == 0


async def test_event_loop_keeps_running_while_a_snap_hangs(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=3), settings())
    async with cam:
        ticks = 0

        async def tick():
            nonlocal ticks
            while True:
                ticks += 1
                await anyio.sleep(0.01)

        device.faults.inject("timeout", mode="hang")
        async with anyio.create_task_group() as tg:
            tg.start_soon(tick)
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout, match="did not finish"):
                await cam.snap(timeout_s=0.4)
            took = time.monotonic() - t0
            tg.cancel_scope.cancel()
        # timed out (0.4 s; well under 10 s at any load) while the loop kept turning: a snap
        # that blocked the loop would leave the ticker at its first tick
        assert took < 10.0 and ticks >= 5, (took, ticks)
        h = cam.health()
        assert not h.ok and h.counters["timeouts"] == 1
        with pytest.raises(DeviceTimeout, match="busy"):
            await cam.snap(timeout_s=0.2)  # the hung call still holds the camera: fail fast
        device.faults.clear()
        for _ in range(600):  # until the hung call has let the camera go (it wakes on the clear)
            try:
                frame = await cam.snap()
                break
            except DeviceTimeout:
                await anyio.sleep(0.05)
        assert frame.image.shape == (2048, 2048)
        assert cam.health().ok


async def test_timeout_that_raises(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=3), settings())
    async with cam:
        device.faults.inject("timeout", mode="raise", times=1)
        with pytest.raises(DeviceTimeout, match="fault 'timeout'"):
            await cam.snap()
        await cam.snap()
        assert cam.health().counters["timeouts"] == 1 and cam.health().ok


async def test_dropped_frames_are_counted(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=4), settings())
    async with cam:
        await cam.start_stream()
        await cam.next_frame()
        device.faults.inject("drop", times=3)
        frames = [await cam.next_frame() for _ in range(8)]
        await cam.stop_stream()
        idx = [f.device_index for f in frames]
        assert idx[-1] - idx[0] == 7 + 3  # the counter skipped the three lost frames
        c = cam.health().counters
        assert c["dropped_by_device"] == 3 and c["dropped"] == 3


async def test_unplug_gives_disconnect_then_recovers(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=5), settings())
    async with cam:
        await cam.snap()
        device.faults.inject("unplug")
        with pytest.raises(DeviceDisconnected, match="not connected"):
            await cam.snap()
        assert not cam.health().connected
        with pytest.raises(DeviceDisconnected):
            await cam.snap()  # reload attempted, still unplugged
        device.faults.clear()
        await cam.snap()
        h = cam.health()
        assert h.connected and h.ok and h.counters["loads"] >= 2


async def test_unplug_during_a_stream_ends_it_clearly_and_it_restarts(scene):
    cam, device = twin_camera(scene, Renderer(scene, seed=6), settings())
    async with cam:
        await cam.start_stream()
        await cam.next_frame()
        device.faults.inject("unplug")
        with pytest.raises(DeviceDisconnected, match="stream stopped"):
            for _ in range(200):
                await cam.next_frame()
        device.faults.clear()
        await cam.start_stream()
        assert (await cam.next_frame()).image.shape == (2048, 2048)
        await cam.stop_stream()


async def test_a_frame_larger_than_allowed_is_refused_before_it_is_exposed(scene):
    # 2048² is 4.2 Mpx; the rig allows 1 Mpx, so only a binned frame may be taken.
    cam, device = twin_camera(scene, Renderer(scene, seed=3), settings(max_frame_pixels=1_000_000))
    async with cam:
        with pytest.raises(DeviceFrameTooLarge, match=r"2048 × 2048 px \(4.2 Mpx\) is larger than the 1.0 Mpx"):
            await cam.snap()
        with pytest.raises(DeviceFrameTooLarge, match="camera.max_frame_pixels"):
            await cam.start_stream()
        assert device.frame_counter == 0  # nothing was exposed or read out
        await cam.set_binning(4)
        assert (await cam.snap()).image.shape == (512, 512)
        assert device.frame_counter == 1 and cam.health().ok


def test_the_frame_bound_is_a_checked_rig_setting():
    with pytest.raises(ValueError, match="max_frame_pixels must be >= 1"):
        MMCameraSettings(max_frame_pixels=0)


async def test_a_rig_config_file_loads_the_simulated_camera():
    cam = MMCamera(settings(config_file=str(SIM_CFG)))
    async with cam:
        assert cam.label == "Camera"
        frame = await cam.snap()
        assert frame.image.shape == (2048, 2048) and math.isfinite(float(frame.image.mean()))
    with pytest.raises(ValueError, match="config_file"):
        MMCamera(MMCameraSettings())


def test_the_simulated_camera_renders_without_holding_the_worlds_lock():
    """A frame is rendered from a copy of the world taken under its lock, not under the
    lock: a 2048² render takes a good part of a second on a busy machine, and the physics
    thread, waiting on the lock, fell behind until the world lost time. Here the renderer
    stops until the test has taken the lock itself (the old code held it: the wait below
    timed out), and the frame shows the world as it was when the snap began."""
    import threading

    from oetdm.devices.camera.mm_twin import WorldCamera

    world = World(Layout(), seed=0)
    lock = threading.RLock()
    rendering, go_on = threading.Event(), threading.Event()

    class Paused(Renderer):
        def render(self, w):
            rendering.set()
            assert go_on.wait(30), "the test never let the render go on"
            return np.full(w.params.sensor_shape, 7, np.uint16)

    cam = WorldCamera(world, Paused(world, seed=0), world_lock=lock)
    buffer = np.zeros(world.params.sensor_shape, np.uint16)
    snap = threading.Thread(target=cam.snap, args=(buffer,))
    snap.start()
    try:
        assert rendering.wait(30)
        took = lock.acquire(timeout=5.0)  # the physics thread, stepping the world meanwhile
        assert took, "the camera held the world's lock while it rendered"
        lock.release()
    finally:
        go_on.set()
        snap.join(30)
    assert (buffer == 7).all()
