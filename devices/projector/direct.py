"""The projector without GL: the pattern image is handed to the simulated world directly.

For machines with no GL at all. It says so in its health notice: the window, its
upload and its read-back are not exercised. Fault (``faults``): ``"window_lost"``.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import anyio
import numpy as np
from oetdm.devices.errors import DeviceDisconnected, DeviceTimeout
from oetdm.devices.faults import FaultSwitch
from oetdm.devices.health import AsyncDriver, HealthTracker
from oetdm.devices.projector.pattern import checked_pattern, show_on_world
from oetdm.devices.projector.timing import PresentClock
from oetdm.devices.protocols import ProjectorTiming

if TYPE_CHECKING:
    from oetdm.sim.world import World

NOTICE = "no GL: patterns are handed to the world directly; the projector window is not exercised"


class DirectProjector(AsyncDriver):
    kind = "projector"

    def __init__(
        self,
        world: World | None,
        name: str = "projector",
        reason: str | None = None,
        world_lock: threading.Lock | threading.RLock | None = None,
        shape: tuple[int, int] = (800, 1280),
    ):
        self.world = world
        self.name = name
        rows, cols = world.params.optics.dmd_shape if world is not None else shape
        self.shape = (rows, cols)
        notice = NOTICE if reason is None else f"{NOTICE} ({reason})"
        self._health = HealthTracker(name, self.kind, simulated=True, notice=notice)
        self._clock = PresentClock()
        self._world_lock = world_lock or threading.RLock()
        self.faults = FaultSwitch(("window_lost",))
        self.last_pattern: np.ndarray | None = None

    async def open(self) -> None:
        self._health.set_connected(True)

    async def close(self) -> None:
        self._health.set_connected(False)

    def timing(self) -> ProjectorTiming:
        return self._clock.timing()

    async def show(self, image: np.ndarray) -> int:
        return self.submit(image)

    def submit(self, image: np.ndarray) -> int:
        pattern = checked_pattern(image, self.shape)
        if self.faults.active("window_lost"):
            self._health.error("projector output lost (fault 'window_lost')", counter="windows_lost", connected=False)
            raise DeviceDisconnected("projector output is lost (fault 'window_lost')")
        seq = self._clock.submitted_one(replaced=False)
        if self.world is not None:
            show_on_world(self.world, self._world_lock, pattern)
        self.last_pattern = pattern
        self._clock.presented_one(seq)
        self._health.ok("presented")
        return seq

    async def wait_presented(self, seq: int, timeout_s: float = 1.0) -> float:
        t = await anyio.to_thread.run_sync(self._clock.wait_for, seq, timeout_s, abandon_on_cancel=True)
        if t is None:
            raise DeviceTimeout(f"pattern {seq} was never handed over")
        return t
