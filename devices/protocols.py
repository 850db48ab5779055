"""One small protocol per device kind: what the daemon calls, real driver or simulated twin.

Everything that can block is ``async`` (anyio); drivers run blocking I/O in worker
threads. Each driver exposes ``health()`` returning a :class:`~devices.health.DeviceHealth`.
Units: µm for positions, µm/s for speeds, ms for exposures, Hz and volts peak-to-peak for
the field, seconds from ``time.monotonic()`` for timestamps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from oetdm.devices.health import DeviceHealth


@dataclass(frozen=True)
class CameraFrame:
    """One camera image with its timing.

    ``index`` counts frames the driver received; ``t_s`` is when the driver received it
    (monotonic s); ``device_index`` is the frame number the device reported, if any (gaps
    in it are dropped frames); ``metadata`` holds the core's tags.
    """

    image: np.ndarray
    index: int
    t_s: float
    exposure_ms: float
    device_index: int | None = None
    metadata: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ProjectorTiming:
    """Frame timing of a projector: patterns presented and intervals between them (s)."""

    presented: int
    submitted: int
    replaced: int  # patterns superseded in the queue before they were shown
    last_present_t: float | None
    mean_interval_s: float | None
    max_interval_s: float | None
    intervals_s: tuple[float, ...] = ()  # the most recent intervals, oldest first
    presented_seq: int = 0  # the number of the newest pattern on screen


@runtime_checkable
class Device(Protocol):
    name: str

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def health(self) -> DeviceHealth: ...


@runtime_checkable
class Camera(Device, Protocol):
    async def set_exposure_ms(self, exposure_ms: float) -> None: ...

    async def exposure_ms(self) -> float: ...

    async def set_binning(self, binning: int) -> None: ...

    async def snap(self, timeout_s: float | None = None) -> CameraFrame: ...

    async def start_stream(self) -> None: ...

    async def next_frame(self, timeout_s: float | None = None) -> CameraFrame: ...

    async def stop_stream(self) -> None: ...


@runtime_checkable
class Projector(Device, Protocol):
    shape: tuple[int, int]  # (rows, cols) of the pattern image, DMD pixels

    async def show(self, image: np.ndarray) -> int: ...

    def submit(self, image: np.ndarray) -> int:
        """:meth:`show` without the event loop (thread-safe, never blocks)."""
        ...

    async def wait_presented(self, seq: int, timeout_s: float = 1.0) -> float: ...

    def timing(self) -> ProjectorTiming: ...


@runtime_checkable
class Stage(Device, Protocol):
    async def position_um(self) -> tuple[float, float]: ...

    async def move_to(self, xy_um: tuple[float, float]) -> tuple[float, float]: ...

    async def move_by(self, dxy_um: tuple[float, float]) -> tuple[float, float]: ...

    async def stop(self) -> None: ...


@runtime_checkable
class FieldGenerator(Device, Protocol):
    async def identify(self) -> str: ...

    async def configure(self, frequency_hz: float, amplitude_vpp: float) -> None: ...

    async def set_output(self, on: bool) -> None: ...

    async def state(self) -> Mapping[str, Any]: ...
