"""The projector window (headless EGL, or Xvfb) read back into the simulated world."""

from __future__ import annotations

import os
import threading

import anyio
import numpy as np
import pytest
from devices_fixtures import anyio_backend, gl_headless, world  # noqa: F401
from oetdm.devices.errors import DeviceDisconnected
from oetdm.devices.projector import DirectProjector, ProjectorSettings, ProjectorTwin, WindowProjector

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]

ROWS, COLS = 800, 1280


def disk(cx: float, cy: float, r: float, shape=(ROWS, COLS)) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (((xx - cx) ** 2 + (yy - cy) ** 2) <= r * r).astype(np.uint8) * 255


def centroid(image: np.ndarray) -> tuple[float, float]:
    ys, xs = np.nonzero(image > 127)
    return float(xs.mean()), float(ys.mean())


async def shown(p, image) -> tuple[int, np.ndarray]:
    seq = await p.show(image)
    await p.wait_presented(seq, timeout_s=2.0)
    for _ in range(100):
        rb = p.last_readback
        if rb is not None and rb[0] >= seq:
            return rb
        await anyio.sleep(0.01)
    raise AssertionError("no read-back")


@pytest.mark.gl
async def test_disk_drawn_lands_where_asked_and_reaches_the_world(world, gl_headless):
    async with ProjectorTwin(world, headless=gl_headless) as p:
        target = disk(412.0, 237.0, 30.0)
        seq, back = await shown(p, target)
        assert back.shape == (ROWS, COLS) and back.dtype == np.uint8
        assert np.array_equal(back, target), "the read-back must be the pattern, pixel for pixel"
        assert centroid(back) == pytest.approx((412.0, 237.0), abs=0.01)
        lit = world.light.sample(np.array([[412.0, 237.0]]))[0]
        dark = world.light.sample(np.array([[900.0, 600.0]]))[0]
        assert lit > 0.5 > dark
        # a corner pixel pins the orientation (rows top-down, columns left-right)
        corner = np.zeros((ROWS, COLS), np.uint8)
        corner[0:4, 0:8] = 200
        _, back = await shown(p, corner)
        assert back[0:4, 0:8].min() == 200 and back[4:, :].max() == 0 and back[:, 8:].max() == 0


@pytest.mark.gl
async def test_frame_timing_counts_presented_frames_at_the_set_rate(world, gl_headless):
    settings = ProjectorSettings(rate_hz=60.0)
    async with ProjectorTwin(world, settings, headless=gl_headless) as p:
        seq = await p.show(disk(100, 100, 10))
        await p.wait_presented(seq)
        assert p.timing().presented_seq == seq  # what the run clock paces itself by
        before = p.timing().presented
        await anyio.sleep(0.5)
        t = p.timing()
        # paced at the set rate, never faster; a busy machine may present fewer (the rate
        # itself is a figure of tests/bench, not a test)
        assert 1 <= t.presented - before <= 35
        assert t.mean_interval_s >= (1 / 60) * 0.85
        assert p.health().counters["presented"] == t.presented


def fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (root or CAP_SYS_NICE, an RLIMIT_RTPRIO)."""
    out: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            out.append(True)
        except OSError:
            out.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return out[0]


@pytest.mark.gl
async def test_the_window_thread_runs_at_the_real_time_priority_asked_for(world, gl_headless):
    settings = ProjectorSettings(realtime_priority=7)
    async with ProjectorTwin(world, settings, headless=gl_headless) as p:
        await p.wait_presented(await p.show(disk(100, 100, 10)))
        gl = next(t for t in threading.enumerate() if t.name.endswith("-gl"))
        policy = os.sched_getscheduler(gl.native_id)
        if fifo_allowed():
            assert p.priority == "SCHED_FIFO 7"
            assert policy == os.SCHED_FIFO and os.sched_getparam(gl.native_id).sched_priority == 7
        else:  # refused: the window still runs, at normal priority, and says why
            assert p.priority.startswith("normal (SCHED_FIFO refused")
            assert policy == os.SCHED_OTHER
    async with ProjectorTwin(world, headless=gl_headless) as p:  # nothing asked, nothing changed
        await p.wait_presented(await p.show(disk(100, 100, 10)))
        assert p.priority == "normal"


@pytest.mark.gl
async def test_newest_pattern_wins_and_bad_patterns_change_nothing(world, gl_headless):
    async with ProjectorTwin(world, headless=gl_headless) as p:
        # the window's thread waits while all six are handed in, so that the last one
        # replaces the others however fast or slow either thread runs (a busy machine)
        holding, release = threading.Event(), threading.Event()
        p.post(lambda _win: (holding.set(), release.wait(30)))
        assert await anyio.to_thread.run_sync(holding.wait, 30)
        for x in range(100, 600, 100):
            p.submit(disk(x, 300, 20))
        last = p.submit(disk(700, 300, 20))
        release.set()
        await p.wait_presented(last, timeout_s=30)
        await anyio.sleep(0.05)
        t = p.timing()
        assert t.submitted == 6 and t.replaced == 5
        assert centroid(p.last_readback[1]) == pytest.approx((700, 300), abs=0.01)
        with pytest.raises(ValueError, match=r"shape \(800, 1280\)"):
            await p.show(np.zeros((1080, 1920), np.uint8))
        with pytest.raises(ValueError, match="uint8"):
            await p.show(np.zeros((ROWS, COLS), np.float32))
        assert p.timing().submitted == 6


@pytest.mark.gl
async def test_window_lost_is_reported_goes_dark_and_recovers(world, gl_headless):
    settings = ProjectorSettings(reopen_interval_s=0.1)
    async with ProjectorTwin(world, settings, headless=gl_headless) as p:
        pattern = disk(640, 400, 60)
        await shown(p, pattern)
        p.faults.inject("window_lost")
        for _ in range(100):
            if not p.health().connected:
                break
            await anyio.sleep(0.01)
        h = p.health()
        assert not h.connected and "lost" in h.last_error and h.counters["windows_lost"] == 1
        assert world.light.is_dark
        with pytest.raises(DeviceDisconnected, match="lost"):
            await p.show(pattern)
        p.faults.clear()
        seq = p.timing().submitted
        await p.wait_presented(seq, timeout_s=30.0)  # a hang guard: a new window on a busy machine
        assert p.health().ok and p.health().counters["windows_opened"] == 2
        for _ in range(600):  # the read-back of what was presented follows it
            if np.array_equal(p.last_readback[1], pattern):
                break
            await anyio.sleep(0.05)
        assert np.array_equal(p.last_readback[1], pattern)
        assert not world.light.is_dark


class _ReadingWindow(WindowProjector):
    """The plain driver with a read-back hook, to see the pattern scaled to a 1080p screen."""

    last: np.ndarray | None = None

    def _after_draw(self, seq: int, new_pattern: bool) -> None:
        if new_pattern:
            self.last = self.read_framebuffer()


@pytest.mark.gl
async def test_window_driver_scales_the_pattern_to_its_screen(gl_headless):
    s = ProjectorSettings(fullscreen=False, window_size=(1920, 1080), headless=gl_headless)
    async with _ReadingWindow(s) as p:
        await p.wait_presented(await p.show(disk(320, 200, 40)))
        await anyio.sleep(0.05)
        assert p.window_size == (1920, 1080)
        cx, cy = centroid(p.last)
        assert cx == pytest.approx(320 * 1.5, abs=1.0) and cy == pytest.approx(200 * 1.35, abs=1.0)


async def test_direct_projector_hands_over_and_says_so(world):
    async with DirectProjector(world, reason="test") as p:
        assert "no GL" in p.health().notice
        seq = await p.show(disk(300, 300, 25))
        assert await p.wait_presented(seq) > 0
        assert world.light.sample(np.array([[300.0, 300.0]]))[0] > 0.5
        p.faults.inject("window_lost")
        with pytest.raises(DeviceDisconnected):
            await p.show(disk(300, 300, 25))
        assert not p.health().connected
        p.faults.clear()
        await p.show(disk(10, 10, 5))
        assert p.health().connected
