"""The simulated projector: the real window, headless (EGL), read back and handed to the world.

:class:`ProjectorTwin` runs :class:`WindowProjector` unchanged on a headless pbuffer the
size of the pattern; after each new pattern is drawn it reads the framebuffer back
(``glReadPixels``, rows flipped to top-down) and calls ``world.show(read_back)``, so the
simulated sample receives exactly what the window drew. Fault (``twin.faults``):
``"window_lost"``: the window is closed as the system would close it (the sample goes dark,
as a projector with no signal does), and cannot be reopened until the fault is cleared.

The twin runs headless (EGL) by default; ``headless=False`` runs it on ``$DISPLAY`` (Xvfb).
"""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from oetdm.devices.errors import DeviceDisconnected
from oetdm.devices.faults import FaultSwitch
from oetdm.devices.projector.pattern import show_on_world
from oetdm.devices.projector.window import ProjectorSettings, WindowProjector

if TYPE_CHECKING:
    from oetdm.sim.world import World

FAULT_KINDS = ("window_lost",)


class ProjectorTwin(WindowProjector):
    def __init__(
        self,
        world: World | None,
        settings: ProjectorSettings | None = None,
        name: str = "projector",
        world_lock: threading.Lock | threading.RLock | None = None,
        readback_every_frame: bool = False,
        headless: bool = True,
    ):
        base = settings or ProjectorSettings()
        if world is not None:
            rows, cols = world.params.optics.dmd_shape
            base = replace(base, pattern_shape=(rows, cols))
        rows, cols = base.pattern_shape
        super().__init__(
            replace(base, headless=headless, fullscreen=False, window_size=(cols, rows)), name=name, simulated=True
        )
        self.world = world
        self._world_lock = world_lock or threading.RLock()
        self.faults = FaultSwitch(FAULT_KINDS)
        self.readback_every_frame = readback_every_frame
        self._readback_lock = threading.Lock()
        self._last_readback: tuple[int, np.ndarray] | None = None

    @property
    def last_readback(self) -> tuple[int, np.ndarray] | None:
        """``(seq, image)`` of the latest read-back frame (DMD pixels, uint8, top-down)."""
        with self._readback_lock:
            return self._last_readback

    def _open_window(self) -> Any:
        if self.faults.active("window_lost"):
            raise DeviceDisconnected("simulated display is unplugged (fault 'window_lost')")
        return super()._open_window()

    def _check_faults(self, window: Any) -> None:
        if self.faults.active("window_lost"):
            window.dispatch_event("on_close")

    def _after_draw(self, seq: int, new_pattern: bool) -> None:
        if not (new_pattern or self.readback_every_frame):
            return
        image = self.read_framebuffer()
        with self._readback_lock:
            self._last_readback = (seq, image)
        self._health.count("readbacks")
        self._to_world(image)

    def _to_world(self, image: np.ndarray) -> None:
        if self.world is not None:
            show_on_world(self.world, self._world_lock, image)

    def _window_lost(self) -> None:
        self._to_world(np.zeros(self.shape, np.uint8))  # dark first: whoever sees the loss sees the dark
        super()._window_lost()
