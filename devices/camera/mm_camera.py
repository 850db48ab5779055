"""Camera over Micro-Manager (pymmcore-plus ``UniMMCore``): a rig's ``.cfg``, exposure,
binning, snaps and continuous acquisition with frame timestamps and drop counting.

Core calls run in worker threads under one lock, each with a deadline, so a camera that
hangs gives :class:`DeviceTimeout` instead of blocking the event loop; while a hung call
has not returned, further calls fail fast with "busy". After a disconnect the next call
reloads the camera (config file or Python device) and re-applies exposure and binning.
Drops are counted from gaps in the core's ``ImageNumber`` (buffer overrun) and in the
device's own frame counter (``CameraFrameIndex``, frames lost before the core).
"""

from __future__ import annotations

import atexit
import re
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import anyio
import numpy as np
import pymmcore
from oetdm.devices.camera.mm_twin import FRAME_INDEX_KEY
from oetdm.devices.errors import DeviceDisconnected, DeviceError, DeviceFrameTooLarge, DeviceTimeout
from oetdm.devices.frame_files import MAX_FRAME_PIXELS
from oetdm.devices.health import AsyncDriver, HealthTracker
from oetdm.devices.protocols import CameraFrame
from pymmcore_plus.experimental.unicore import Device, UniMMCore

T = TypeVar("T")
_GONE = re.compile(r"not connected|disconnect|unplug|no camera|not initiali", re.I)
POLL_S = 0.001

#: Cores still loaded: unloaded at exit, before interpreter teardown (a core left loaded at
#: exit can abort the process with "FATAL: exception not rethrown").
_LIVE_CORES: weakref.WeakSet[UniMMCore] = weakref.WeakSet()


@atexit.register
def _unload_live_cores() -> None:
    for core in list(_LIVE_CORES):
        try:
            core.unloadAllDevices()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


@dataclass(frozen=True)
class MMCameraSettings:
    """``config_file``: the rig's Micro-Manager ``.cfg``; ``mm_path``: the Micro-Manager
    folder with the device adapters; ``camera_label``: default the config's core camera."""

    config_file: str | None = None
    camera_label: str | None = None
    mm_path: str | None = None
    exposure_ms: float = 10.0
    binning: int = 1
    call_timeout_s: float = 2.0  # plus the exposure, for snaps
    frame_timeout_s: float = 2.0
    buffer_mb: int = 256
    #: Largest frame (rows × cols, after binning) the daemon takes from the camera; a
    #: larger one is refused before it is read out (a mistyped ROI or a swapped camera).
    max_frame_pixels: int = MAX_FRAME_PIXELS

    def __post_init__(self) -> None:
        if not self.exposure_ms > 0:
            raise ValueError(f"exposure_ms must be > 0, got {self.exposure_ms}")
        if self.binning < 1:
            raise ValueError(f"binning must be >= 1, got {self.binning}")
        if self.max_frame_pixels < 1:
            raise ValueError(f"max_frame_pixels must be >= 1, got {self.max_frame_pixels}")


class MMCamera(AsyncDriver):
    """The :class:`~devices.protocols.Camera` over a Micro-Manager core."""

    kind = "camera"

    def __init__(
        self,
        settings: MMCameraSettings | None = None,
        name: str = "camera",
        simulated: bool = False,
        py_devices: Mapping[str, Device] | None = None,
    ):
        self.settings = settings or MMCameraSettings()
        if self.settings.config_file is None and not py_devices:
            raise ValueError("MMCamera needs a Micro-Manager config_file or a Python camera device")
        self.name = name
        self._py_devices = dict(py_devices or {})
        self._health = HealthTracker(name, self.kind, simulated)
        self._lock = threading.Lock()
        self.core: UniMMCore | None = None
        self.label: str = ""
        self._exposure_ms = self.settings.exposure_ms
        self._binning = self.settings.binning
        self._frames = 0
        self._streaming = False
        self._stream_t0 = 0.0
        self._last_image_number: int | None = None
        self._last_device_index: int | None = None

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        await self._call(self._load_blocking, "open", self.settings.call_timeout_s + 10.0, reconnect=False)

    async def close(self) -> None:
        """Stop any stream and unload the devices. The core itself is released here on the
        event-loop thread: its C++ destructor must not run on a worker thread at exit."""
        if self.core is not None:
            with anyio.move_on_after(5.0):
                await anyio.to_thread.run_sync(self._unload_blocking, abandon_on_cancel=True)
            self.core = None
        self._streaming = False
        self._health.set_connected(False)

    def _unload_blocking(self) -> None:
        with self._lock:
            core = self._core()
            if core.isSequenceRunning():
                core.stopSequenceAcquisition()
            core.unloadAllDevices()

    # -------------------------------------------------------------- settings
    async def exposure_ms(self) -> float:
        return await self._call(lambda: float(self._core().getExposure()), "get exposure")

    async def set_exposure_ms(self, exposure_ms: float) -> None:
        if not (isinstance(exposure_ms, (int, float)) and exposure_ms > 0):
            raise ValueError(f"exposure must be > 0 ms, got {exposure_ms!r}")
        await self._call(lambda: self._core().setExposure(float(exposure_ms)), "set exposure")
        self._exposure_ms = float(exposure_ms)

    async def set_binning(self, binning: int) -> None:
        allowed = await self._call(self._allowed_binnings, "read binnings")
        if allowed and str(binning) not in allowed:
            raise ValueError(f"binning {binning} is not offered by the camera (allowed: {', '.join(allowed)})")
        await self._call(lambda: self._core().setProperty(self.label, "Binning", int(binning)), "set binning")
        self._binning = int(binning)

    def _allowed_binnings(self) -> tuple[str, ...]:
        core = self._core()
        if not core.hasProperty(self.label, "Binning"):
            return ()
        return tuple(core.getAllowedPropertyValues(self.label, "Binning"))

    # ----------------------------------------------------------------- snaps
    async def snap(self, timeout_s: float | None = None) -> CameraFrame:
        """One image (exposure + readout), or :class:`DeviceTimeout` after ``timeout_s``."""
        if self._streaming:
            raise DeviceError("camera is streaming; stop_stream() before snap()")
        t = timeout_s if timeout_s is not None else self.settings.call_timeout_s + self._exposure_ms / 1000
        return await self._call(self._snap_blocking, "snap", t)

    def _snap_blocking(self) -> CameraFrame:
        core = self._core()
        self._check_frame_size(core)
        core.snapImage()
        image = core.getImage()
        self._frames += 1
        self._health.ok("frames")
        return CameraFrame(image=image, index=self._frames, t_s=time.monotonic(), exposure_ms=self._exposure_ms)

    # ---------------------------------------------------------------- stream
    async def start_stream(self) -> None:
        """Continuous acquisition into the core's circular buffer; read with :meth:`next_frame`."""
        await self._call(self._start_stream_blocking, "start stream")

    async def next_frame(self, timeout_s: float | None = None) -> CameraFrame:
        """The next frame of the stream, in order; :class:`DeviceTimeout` if none comes in time,
        :class:`DeviceDisconnected` if the stream has stopped."""
        if not self._streaming:
            raise DeviceError("camera is not streaming; call start_stream() first")
        t = timeout_s if timeout_s is not None else self.settings.frame_timeout_s
        cancel = threading.Event()
        try:
            return await self._call(
                lambda: self._next_frame_blocking(time.monotonic() + t, cancel), "next frame", t + 0.5
            )
        finally:
            cancel.set()

    async def stop_stream(self) -> None:
        def stop() -> None:
            core = self._core()
            if core.isSequenceRunning():
                core.stopSequenceAcquisition()

        self._streaming = False
        await self._call(stop, "stop stream", reconnect=False)

    def _start_stream_blocking(self) -> None:
        core = self._core()
        self._check_frame_size(core)
        core.startContinuousSequenceAcquisition(0)
        self._streaming = True
        self._stream_t0 = time.monotonic()
        self._last_image_number = None
        self._last_device_index = None

    def _check_frame_size(self, core: UniMMCore) -> None:
        """Refuse, before any exposure, a frame larger than ``max_frame_pixels``."""
        rows, cols = int(core.getImageHeight()), int(core.getImageWidth())
        limit = self.settings.max_frame_pixels
        if rows * cols > limit:
            raise DeviceFrameTooLarge(
                f"camera frame {rows} × {cols} px ({rows * cols / 1e6:.1f} Mpx) is larger than the "
                f"{limit / 1e6:.1f} Mpx allowed (camera.max_frame_pixels); not taken"
            )

    def _next_frame_blocking(self, deadline: float, cancel: threading.Event) -> CameraFrame:
        core = self._core()
        while core.getRemainingImageCount() == 0:
            if not core.isSequenceRunning():
                self._streaming = False
                raise DeviceDisconnected("camera stream stopped (device lost?)")
            if cancel.is_set() or time.monotonic() > deadline:
                raise DeviceTimeout("camera delivered no frame in time")
            self._lock.release()  # let other calls in while waiting
            try:
                time.sleep(POLL_S)
            finally:
                self._lock.acquire()
        md = pymmcore.Metadata()
        image = core.popNextImageMD(md)
        tags = {k: md.GetSingleTag(k).GetValue() for k in md.GetKeys()}
        return self._stream_frame(image, tags)

    def _stream_frame(self, image: np.ndarray, tags: dict[str, str]) -> CameraFrame:
        number = _int_or_none(tags.get("ImageNumber"))
        device_index = _int_or_none(tags.get(FRAME_INDEX_KEY))
        self._count_gap("dropped_in_core", self._last_image_number, number)
        self._count_gap("dropped_by_device", self._last_device_index, device_index)
        self._last_image_number, self._last_device_index = number, device_index
        elapsed = _float_or_none(tags.get("ElapsedTime-ms"))
        t = self._stream_t0 + elapsed / 1000.0 if elapsed is not None else time.monotonic()
        self._frames += 1
        self._health.ok("frames")
        return CameraFrame(
            image=image,
            index=self._frames,
            t_s=t,
            exposure_ms=self._exposure_ms,
            device_index=device_index,
            metadata=tags,
        )

    def _count_gap(self, counter: str, last: int | None, now: int | None) -> None:
        if last is not None and now is not None and now > last + 1:
            self._health.count(counter, now - last - 1)
            self._health.count("dropped", now - last - 1)

    # ------------------------------------------------------- loading the core
    def _core(self) -> UniMMCore:
        if self.core is None:
            raise DeviceDisconnected("camera is not open")
        return self.core

    def _load_blocking(self) -> None:
        s = self.settings
        if self.core is None:
            self.core = UniMMCore(mm_path=s.mm_path or str(Path(__file__).resolve().parent))
            _LIVE_CORES.add(self.core)
        core = self.core
        if core.isSequenceRunning():
            core.stopSequenceAcquisition()
        core.unloadAllDevices()
        if s.config_file is not None:
            core.loadSystemConfiguration(s.config_file)
        for label, device in self._py_devices.items():
            core.loadPyDevice(label, device)
        core.initializeAllDevices()
        label = s.camera_label or core.getCameraDevice() or next(iter(self._py_devices), "")
        if not label:
            raise DeviceError("no camera in the Micro-Manager configuration (set camera_label)")
        core.setCameraDevice(label)
        self.label = label
        core.setCircularBufferMemoryFootprint(s.buffer_mb)
        core.setExposure(self._exposure_ms)
        if self._binning != 1 or core.hasProperty(label, "Binning"):
            core.setProperty(label, "Binning", self._binning)
        self._streaming = False
        self._health.set_connected(True)
        self._health.ok("loads")

    # ------------------------------------------------------- async -> thread
    async def _call(self, fn: Callable[[], T], what: str, timeout_s: float | None = None, reconnect: bool = True) -> T:
        t = self.settings.call_timeout_s if timeout_s is None else timeout_s

        def guarded() -> T:
            if not self._lock.acquire(timeout=t):
                raise DeviceTimeout(f"camera busy: an earlier call has not returned ({what})")
            try:
                if reconnect and not self._health.snapshot().connected and self.core is not None:
                    self._health.count("reload_attempts")
                    self._load_blocking()
                return fn()
            except DeviceError:
                raise
            except Exception as e:  # noqa: BLE001 - the core raises plain errors; classify them
                raise _classify(e, what) from e
            finally:
                self._lock.release()

        try:
            with anyio.fail_after(t + 0.1):
                return await anyio.to_thread.run_sync(guarded, abandon_on_cancel=True)
        except TimeoutError:
            e = DeviceTimeout(f"camera {what} did not finish within {t:.2f} s")
            self._health.error(e, counter="timeouts")
            raise e from None
        except DeviceError as e:
            if isinstance(e, DeviceDisconnected):
                self._streaming = False
            self._health.failure(e)
            raise


def _classify(e: BaseException, what: str) -> DeviceError:
    msg = f"camera {what} failed: {type(e).__name__}: {e}"
    if isinstance(e, ConnectionError) or _GONE.search(str(e)):
        return DeviceDisconnected(msg)
    if isinstance(e, TimeoutError):
        return DeviceTimeout(msg)
    return DeviceError(msg)


def _int_or_none(v: Any) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def _float_or_none(v: Any) -> float | None:
    try:
        return float(v)
    except (TypeError, ValueError):
        return None
