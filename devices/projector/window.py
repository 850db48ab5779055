"""The projector as a pyglet window: fullscreen on a chosen screen, showing the pattern
image (uint8, DMD pixels) handed to it, redrawn every display refresh.

All GL calls happen on the window's own thread. Patterns reach it through a one-slot
mailbox (newest wins; superseded patterns are counted as ``replaced``) and GL-side
requests through a queue. The pattern is uploaded with ``glTexSubImage2D`` into a
single-channel texture (nearest filtering, so DMD pixels stay sharp) and drawn scaled to
the window. If the window is lost (closed by the system, display gone) the driver
reports it and reopens the window every ``reopen_interval_s``, redrawing the last pattern.
"""

from __future__ import annotations

import ctypes
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import anyio
import numpy as np
from oetdm.devices.errors import DeviceDisconnected, DeviceTimeout
from oetdm.devices.health import AsyncDriver, HealthTracker
from oetdm.devices.projector.gl_backend import configure_pyglet
from oetdm.devices.projector.pattern import checked_pattern
from oetdm.devices.projector.timing import PresentClock
from oetdm.devices.protocols import ProjectorTiming
from oetdm.devices.realtime import request_fifo_priority


@dataclass(frozen=True)
class ProjectorSettings:
    """Window and pacing. ``window_size`` is (width, height) px when not fullscreen (default:
    the pattern size); ``rate_hz`` paces drawing when there is no vsync (headless), 0 = unpaced;
    ``realtime_priority`` (1-99, Linux) asks ``SCHED_FIFO`` for the window's thread, so busy
    work beside it cannot hold a pattern back (best effort: :attr:`WindowProjector.priority`
    says what it got)."""

    pattern_shape: tuple[int, int] = (800, 1280)  # rows, cols (ViewSonic LS800HD: 1280 x 800)
    screen: int = 0
    fullscreen: bool = True
    window_size: tuple[int, int] | None = None
    headless: bool = False
    rate_hz: float = 60.0
    reopen_interval_s: float = 0.5
    open_timeout_s: float = 10.0
    realtime_priority: int | None = None


class WindowProjector(AsyncDriver):
    """The :class:`~devices.protocols.Projector` for a DLP projector driven as a display."""

    kind = "projector"
    _sprite: Any  # the pyglet sprite drawn each frame, set with the GL (None once the window is closed)

    def __init__(self, settings: ProjectorSettings | None = None, name: str = "projector", simulated: bool = False):
        self.settings = settings or ProjectorSettings()
        self.name = name
        rows, cols = self.settings.pattern_shape
        self.shape = (rows, cols)
        self._health = HealthTracker(name, self.kind, simulated)
        self._clock = PresentClock()
        self._mail_lock = threading.Lock()
        self._pending: tuple[int, np.ndarray] | None = None
        self._requests: queue.Queue[Callable[[Any], None]] = queue.Queue()
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._thread: threading.Thread | None = None
        self._window: Any = None
        self._lost = False
        self._current: tuple[int, np.ndarray] = (0, np.zeros(self.shape, np.uint8))
        self.window_size: tuple[int, int] | None = None
        self.priority = "normal"  # the GL thread's scheduling, once it runs

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Start the window thread and wait until the window is up."""
        configure_pyglet(self.settings.headless)
        if self._thread is None:
            self._stop.clear()
            self._opened.clear()
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-gl", daemon=True)
            self._thread.start()
        up = await anyio.to_thread.run_sync(self._opened.wait, self.settings.open_timeout_s)
        if not up or self._window is None:
            err = self._health.snapshot().last_error or "no window after the open timeout"
            await self.close()
            raise DeviceDisconnected(f"projector window could not be opened: {err}")

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await anyio.to_thread.run_sync(self._thread.join, 5.0)
            self._thread = None
        self._health.set_connected(False)

    def timing(self) -> ProjectorTiming:
        return self._clock.timing()

    # -------------------------------------------------------------- patterns
    async def show(self, image: np.ndarray) -> int:
        """Queue ``image`` (uint8 or bool, ``pattern_shape``) for display; return its sequence
        number. Raises ``ValueError`` for a bad image, ``DeviceDisconnected`` while the window
        is lost (the pattern is still kept and shown when the window returns)."""
        return self.submit(image)

    def submit(self, image: np.ndarray) -> int:
        """:meth:`show` without the event loop (thread-safe)."""
        pattern = checked_pattern(image, self.shape)
        with self._mail_lock:
            seq = self._clock.submitted_one(replaced=self._pending is not None)
            self._pending = (seq, pattern)
        if not self._health.snapshot().connected:
            raise DeviceDisconnected(f"projector window is lost; pattern {seq} will show when it returns")
        return seq

    async def wait_presented(self, seq: int, timeout_s: float = 1.0) -> float:
        """Wait until pattern ``seq`` has been presented; return when (monotonic s)."""
        t = await anyio.to_thread.run_sync(self._clock.wait_for, seq, timeout_s, abandon_on_cancel=True)
        if t is None:
            h = self._health.snapshot()
            why = "window lost" if not h.connected else "not presented in time"
            raise DeviceTimeout(f"pattern {seq} not presented within {timeout_s} s ({why})")
        return t

    def post(self, fn: Callable[[Any], None]) -> None:
        """Run ``fn(window)`` on the GL thread before the next frame."""
        self._requests.put(fn)

    # ------------------------------------------------------- the GL thread
    def _run(self) -> None:
        self.priority = request_fifo_priority(self.settings.realtime_priority)
        try:
            while not self._stop.is_set():
                if self._window is None and not self._try_open():
                    self._stop.wait(self.settings.reopen_interval_s)
                    continue
                self._frame()
        finally:
            self._close_window()

    def _try_open(self) -> bool:
        try:
            self._window = self._open_window()
            self._setup_gl()
        except Exception as e:  # noqa: BLE001 - any failure to open is a lost display
            self._close_window()
            self._health.error(f"projector window could not be opened: {e}", counter="open_failures", connected=False)
            self._opened.set()
            return False
        self._lost = False
        self._health.set_connected(True)
        self._health.ok("windows_opened")
        self._opened.set()
        self._next_t = time.monotonic()
        return True

    def _open_window(self) -> Any:
        """Create the pyglet window (on the GL thread). Twins override to inject faults."""
        import pyglet.gl as gl
        import pyglet.window

        s = self.settings
        display = pyglet.display.get_display()
        screens = display.get_screens()
        if not 0 <= s.screen < len(screens):
            raise DeviceDisconnected(f"screen {s.screen} does not exist ({len(screens)} screens)")
        screen = screens[s.screen]
        config = self._gl_config(gl, screen)
        kwargs: dict[str, Any] = dict(screen=screen, config=config, caption=self.name, vsync=not s.headless)
        if s.fullscreen:
            win = pyglet.window.Window(fullscreen=True, **kwargs)
            win.set_mouse_visible(False)
        else:
            w, h = s.window_size or (self.shape[1], self.shape[0])
            win = pyglet.window.Window(width=w, height=h, **kwargs)
        win.push_handlers(on_close=self._on_close)
        return win

    @staticmethod
    def _gl_config(gl: Any, screen: Any) -> Any:
        """8 bits per channel (the headless default can be RGB565, which would quantise the pattern)."""
        for attrs in (
            dict(red_size=8, green_size=8, blue_size=8, alpha_size=8, double_buffer=True),
            dict(red_size=8, green_size=8, blue_size=8, double_buffer=True),
            dict(red_size=8, green_size=8, blue_size=8),
        ):
            try:
                return screen.get_best_config(gl.Config(**attrs))
            except Exception:  # noqa: BLE001 - pyglet raises NoSuchConfigException variants
                continue
        return None

    def _on_close(self) -> bool:
        self._lost = True
        return True  # handled: do not let pyglet close it under us

    def _setup_gl(self) -> None:
        import pyglet.gl as gl
        import pyglet.image
        import pyglet.sprite

        rows, cols = self.shape
        win = self._window
        win.switch_to()
        tex = pyglet.image.Texture.create(
            cols, rows, internalformat=gl.GL_R8, fmt=gl.GL_RED, min_filter=gl.GL_NEAREST, mag_filter=gl.GL_NEAREST
        )
        gl.glBindTexture(tex.target, tex.id)
        swizzle = (gl.GLint * 4)(gl.GL_RED, gl.GL_RED, gl.GL_RED, gl.GL_ONE)
        gl.glTexParameteriv(tex.target, gl.GL_TEXTURE_SWIZZLE_RGBA, swizzle)
        region = tex.get_transform(flip_y=True)  # numpy rows run top-down, GL rows bottom-up
        w, h = win.get_framebuffer_size()
        self.window_size = (w, h)
        sprite = pyglet.sprite.Sprite(region, x=0, y=h)
        sprite.scale_x, sprite.scale_y = w / cols, h / rows
        self._gl = gl
        self._texture, self._sprite = tex, sprite
        self._upload(self._current[1])

    def _upload(self, pattern: np.ndarray) -> None:
        gl, tex = self._gl, self._texture
        rows, cols = self.shape
        gl.glBindTexture(tex.target, tex.id)
        gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
        gl.glPixelStorei(gl.GL_UNPACK_ROW_LENGTH, 0)
        gl.glTexSubImage2D(
            tex.target, 0, 0, 0, cols, rows, gl.GL_RED, gl.GL_UNSIGNED_BYTE, pattern.ctypes.data_as(ctypes.c_void_p)
        )

    def _frame(self) -> None:
        win = self._window
        self._check_faults(win)
        while True:
            try:
                self._requests.get_nowait()(win)
            except queue.Empty:
                break
        win.switch_to()
        win.dispatch_events()
        if self._lost or win.has_exit:
            self._window_lost()
            return
        with self._mail_lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._current = pending
            self._upload(pending[1])
        seq = self._current[0]
        new = seq != self._clock.presented_seq
        win.clear()
        self._sprite.draw()
        self._after_draw(seq, new)
        win.flip()
        self._gl.glFinish()  # the frame is really done: honest timing, no runaway command queue
        self._pace()
        self._clock.presented_one(seq)
        self._health.ok("presented")

    def _pace(self) -> None:
        """Without vsync, hold the frame rate at ``rate_hz`` (drift-free)."""
        if not self.settings.headless or self.settings.rate_hz <= 0:
            return
        self._next_t += 1.0 / self.settings.rate_hz
        delay = self._next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next_t = time.monotonic()

    def _check_faults(self, window: Any) -> None:
        """Twins inject faults here (on the GL thread)."""

    def _after_draw(self, seq: int, new_pattern: bool) -> None:
        """Called with the frame drawn and not yet flipped (read back here)."""

    def read_framebuffer(self) -> np.ndarray:
        """The drawn frame as uint8 (rows, cols) top-down, red channel. GL thread only."""
        gl = self._gl
        assert self.window_size is not None  # set with the GL
        w, h = self.window_size
        buf = np.empty((h, w, 4), np.uint8)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        gl.glReadPixels(0, 0, w, h, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, buf.ctypes.data_as(ctypes.c_void_p))
        return np.ascontiguousarray(buf[::-1, :, 0])

    def _window_lost(self) -> None:
        self._close_window()
        self._health.error(
            "projector window lost (closed by the system or display gone)", counter="windows_lost", connected=False
        )

    def _close_window(self) -> None:
        win, self._window = self._window, None
        self._sprite = None
        if win is not None:
            try:
                win.close()
            except Exception:  # noqa: BLE001 - a window that is already gone
                pass
