"""Health records: what each driver reports about its device, and the tracker that keeps them."""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from oetdm.devices.errors import DeviceDisconnected, DeviceError, DeviceTimeout


@dataclass(frozen=True)
class DeviceHealth:
    """A snapshot of one device's health.

    Times are ``time.monotonic()`` seconds; ``last_ok_t`` is the last successful
    operation (frame, move, presented pattern, command), ``None`` if none yet.
    """

    name: str
    kind: str  # "camera", "projector", "stage", "field"
    connected: bool
    simulated: bool
    last_error: str | None = None
    last_error_t: float | None = None
    last_ok_t: float | None = None
    counters: Mapping[str, int] = field(default_factory=dict)
    notice: str | None = None  # a standing remark, e.g. "no GL: pattern handed over directly"

    @property
    def ok(self) -> bool:
        """Connected and the last event was not an error."""
        if not self.connected:
            return False
        if self.last_error_t is None:
            return True
        return self.last_ok_t is not None and self.last_ok_t > self.last_error_t


class HealthTracker:
    """Thread-safe, mutable source of :class:`DeviceHealth` snapshots for one driver."""

    def __init__(self, name: str, kind: str, simulated: bool = False, notice: str | None = None):
        self._lock = threading.Lock()
        self._name, self._kind, self._simulated = name, kind, simulated
        self._connected = False
        self._last_error: str | None = None
        self._last_error_t: float | None = None
        self._last_ok_t: float | None = None
        self._counters: dict[str, int] = {}
        self._notice = notice

    def set_connected(self, connected: bool) -> None:
        with self._lock:
            self._connected = connected

    def set_notice(self, notice: str | None) -> None:
        with self._lock:
            self._notice = notice

    def ok(self, counter: str | None = None, t: float | None = None) -> None:
        """Record a successful operation (and count it under ``counter``)."""
        with self._lock:
            self._last_ok_t = time.monotonic() if t is None else t
            self._connected = True
            if counter:
                self._counters[counter] = self._counters.get(counter, 0) + 1

    def error(self, exc: BaseException | str, counter: str = "errors", connected: bool | None = None) -> None:
        """Record a failure: its message, time, a counter, and optionally the link state."""
        with self._lock:
            self._last_error = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
            self._last_error_t = time.monotonic()
            self._counters[counter] = self._counters.get(counter, 0) + 1
            if connected is not None:
                self._connected = connected

    def failure(self, exc: DeviceError, kinds: tuple[tuple[type[DeviceError], str], ...] = ()) -> None:
        """Record a driver error under the counter its kind names: ``kinds`` (the
        driver's own, checked first), then disconnects (link down), timeouts, errors."""
        checks: tuple[tuple[type[DeviceError], str], ...] = (
            *kinds,
            (DeviceDisconnected, "disconnects"),
            (DeviceTimeout, "timeouts"),
        )
        for kind, counter in checks:
            if isinstance(exc, kind):
                self.error(exc, counter=counter, connected=False if isinstance(exc, DeviceDisconnected) else None)
                return
        self.error(exc, counter="errors")

    def count(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self._counters[counter] = self._counters.get(counter, 0) + n

    def counter(self, name: str) -> int:
        with self._lock:
            return self._counters.get(name, 0)

    def snapshot(self) -> DeviceHealth:
        with self._lock:
            return DeviceHealth(
                name=self._name,
                kind=self._kind,
                connected=self._connected,
                simulated=self._simulated,
                last_error=self._last_error,
                last_error_t=self._last_error_t,
                last_ok_t=self._last_ok_t,
                counters=MappingProxyType(dict(self._counters)),
                notice=self._notice,
            )


class AsyncDriver:
    """What every driver shares: ``async with driver:`` opens and closes it, and
    ``health()`` snapshots the :class:`HealthTracker` the driver keeps in ``_health``."""

    _health: HealthTracker

    async def open(self) -> None:  # pragma: no cover - every driver defines it
        raise NotImplementedError

    async def close(self) -> None:  # pragma: no cover - every driver defines it
        raise NotImplementedError

    async def __aenter__(self):
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def health(self) -> DeviceHealth:
        return self._health.snapshot()
