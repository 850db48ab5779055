"""The simulated camera: a Python Micro-Manager camera device whose frames are the
simulated world's renders.

Loaded into the same core as a real camera (``UniMMCore.loadPyDevice``, or a ``.cfg``
line ``#py pyDevice,Camera,oetdm.devices.camera.mm_twin,WorldCamera``), so snaps and
sequences go through the ordinary core code path. Frames are uint16, the world's sensor
shape divided by the binning (binned by averaging). Each frame carries the device's own
frame counter (``CameraFrameIndex``) and the world time. A frame takes at least the
exposure time. Faults (``camera.faults.inject(kind, times=None, **params)``):

* ``"timeout"``: ``mode="hang"`` (default) blocks the snap until the fault is cleared (at
  most ``max_s``, default 30 s); ``mode="raise"`` raises :class:`TimeoutError`.
* ``"drop"``: a frame is read out and lost (the frame counter skips one).
* ``"unplug"``: snaps and initialisation raise :class:`ConnectionError` until cleared.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from oetdm.devices.faults import FaultSwitch
from pymmcore_plus.experimental.unicore import SimpleCameraDevice

if TYPE_CHECKING:
    from oetdm.sim.world import World

FAULT_KINDS = ("timeout", "drop", "unplug")
FRAME_INDEX_KEY = "CameraFrameIndex"
BINNINGS = (1, 2, 4)


class WorldCamera(SimpleCameraDevice):
    """A camera that photographs a :class:`sim.world.World` through :class:`sim.render.Renderer`."""

    def __init__(
        self,
        world: World | None = None,
        renderer: Any = None,
        world_lock: threading.Lock | threading.RLock | None = None,
        seed: int = 0,
    ):
        super().__init__()
        self.faults = FaultSwitch(FAULT_KINDS)
        self._world = world
        self._renderer = renderer
        self._seed = seed
        self._world_lock = world_lock or threading.RLock()
        self._exposure_ms = 10.0
        self._binning = 1
        self.frame_counter = 0
        self._released = threading.Event()
        self.sequence_error: BaseException | None = None
        self.set_property_allowed_values("Binning", list(BINNINGS))

    # --------------------------------------------------------------- world
    def attach(
        self, world: World, renderer: Any = None, world_lock: threading.Lock | threading.RLock | None = None
    ) -> None:
        """Photograph ``world`` (with ``renderer``, default ``sim.render.Renderer(world, seed)``)."""
        self._world, self._renderer = world, renderer
        if world_lock is not None:
            self._world_lock = world_lock

    def _scene(self) -> tuple[World, Any]:
        if self._world is None:  # loaded from a .cfg with no world attached: an empty one
            from oetdm.sim.world import Layout, World

            self._world = World(Layout(), seed=self._seed)
        if self._renderer is None:
            from oetdm.sim.render import Renderer

            self._renderer = Renderer(self._world, seed=self._seed)
        return self._world, self._renderer

    # -------------------------------------------------- device interface
    def initialize(self) -> None:
        if self.faults.active("unplug"):
            raise ConnectionError("camera not connected (fault 'unplug')")

    def sensor_shape(self) -> tuple[int, int]:
        if self._world is not None:
            h, w = self._world.params.sensor_shape
        else:
            from oetdm.sim.params import WorldParams

            h, w = WorldParams().sensor_shape
        return (h // self._binning, w // self._binning)

    def dtype(self) -> np.dtype:
        return np.dtype(np.uint16)

    def get_exposure(self) -> float:
        return self._exposure_ms

    def set_exposure(self, exposure: float) -> None:
        if not exposure > 0:
            raise ValueError(f"exposure must be > 0 ms, got {exposure}")
        self._exposure_ms = float(exposure)

    def get_binning(self) -> int:
        return self._binning

    def set_binning(self, value: int) -> None:
        v = int(value)
        if v not in BINNINGS:
            raise ValueError(f"binning must be one of {BINNINGS}, got {value}")
        self._binning = v

    def snap(self, buffer: np.ndarray) -> Mapping:
        t0 = time.monotonic()
        self._apply_faults()
        if self.faults.take("drop") is not None:
            self._expose(t0)  # read out and lost on the way
            self.frame_counter += 1
            t0 = time.monotonic()
        frame, world_t = self._expose(t0)
        buffer[...] = frame
        self.frame_counter += 1
        return {
            FRAME_INDEX_KEY: str(self.frame_counter),
            "WorldTime-s": f"{world_t:.6f}",
            "Exposure-ms": f"{self._exposure_ms:.3f}",
        }

    def start_sequence(
        self, n: int | None, get_buffer: Callable[[Sequence[int], Any], np.ndarray]
    ) -> Iterator[Mapping]:
        """As the base class, but in a sequence (``n != 1``; a snap is ``n == 1``) a device
        failure ends it quietly, kept in ``sequence_error``, instead of dying with a
        traceback on the core's acquisition thread."""
        self.sequence_error = None
        try:
            yield from super().start_sequence(n, get_buffer)
        except (ConnectionError, TimeoutError) as e:
            if n == 1:
                raise
            self.sequence_error = e

    # ----------------------------------------------------------- helpers
    def _apply_faults(self) -> None:
        if self.faults.active("unplug"):
            raise ConnectionError("camera not connected (fault 'unplug')")
        hang = self.faults.peek("timeout")
        if hang is None:
            return
        if hang.get("mode", "hang") == "raise":
            self.faults.take("timeout")
            raise TimeoutError("camera did not deliver a frame (fault 'timeout')")
        end = time.monotonic() + float(hang.get("max_s", 30.0))
        while self.faults.active("timeout") and time.monotonic() < end:
            time.sleep(0.005)
        if self.faults.active("unplug"):
            raise ConnectionError("camera not connected (fault 'unplug')")

    def _expose(self, t0: float) -> tuple[np.ndarray, float]:
        world, renderer = self._scene()
        with self._world_lock:
            if world.catch_up is not None:  # run in real time: the world as it is now
                world.catch_up()
            seen = world.frozen()
            world_t = float(world.t_s)
        # rendered outside the lock: a 2048² frame takes a good part of a second on a busy
        # machine, and the physics thread waited on the lock all that time (the world lost it)
        frame = renderer.render(seen)
        b = self._binning
        if b > 1:
            h, w = frame.shape
            frame = frame.reshape(h // b, b, w // b, b).mean(axis=(1, 3)).astype(np.uint16)
        rest = self._exposure_ms / 1000.0 - (time.monotonic() - t0)
        if rest > 0:
            time.sleep(rest)
        return frame, world_t
