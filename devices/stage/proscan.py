"""Prior ProScan XY stage driver (H117 stage in the paper), async, µm at the API.

Moves wait for the controller's ``R`` with a timeout sized to the move (trapezoid time
at the set speed and acceleration, times ``move_timeout_factor``, plus
``move_timeout_margin_s``). Blocking serial I/O runs in worker threads. A lost port is
reopened on the next call (with the ``COMP,0`` hand-shake; a move still running then is
stopped with ``I``), so the driver recovers when the controller comes back.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import anyio
from oetdm.devices.errors import DeviceDisconnected, DeviceError, DeviceProtocolError, DeviceReplyError, DeviceTimeout
from oetdm.devices.health import AsyncDriver, HealthTracker
from oetdm.devices.stage.motion import braking, move_duration_s
from oetdm.devices.stage.proscan_link import ProScanLink


@dataclass(frozen=True)
class ProScanSettings:
    """How to reach and drive the controller. ``full_*`` are the speed and acceleration at
    ``SMS,100`` / ``SAS,100`` (µm/s, µm/s²), measured for the stage fitted."""

    url: str
    baud: int = 9600
    steps_per_um: float = 1.0
    full_speed_um_s: float = 10_000.0
    full_accel_um_s2: float = 100_000.0
    speed_percent: int = 50
    accel_percent: int = 50
    travel_um: tuple[float, float, float, float] = (-60_000.0, -40_000.0, 60_000.0, 40_000.0)
    reply_timeout_s: float = 0.5
    move_timeout_factor: float = 1.5
    move_timeout_margin_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.steps_per_um > 0:
            raise ValueError(f"steps_per_um must be > 0, got {self.steps_per_um}")
        for name in ("speed_percent", "accel_percent"):
            v = getattr(self, name)
            if not 1 <= v <= 100:
                raise ValueError(f"{name} must be in 1..100, got {v}")


#: Health counters for the controller's own kinds of failure.
_COUNTERS = ((DeviceProtocolError, "garbage"), (DeviceReplyError, "device_errors"))


class ProScanStage(AsyncDriver):
    """The :class:`~devices.protocols.Stage` for a Prior ProScan controller."""

    kind = "stage"

    def __init__(self, settings: ProScanSettings, name: str = "stage", simulated: bool = False):
        self.settings = settings
        self.name = name
        self._link = ProScanLink(settings.url, settings.baud)
        self._health = HealthTracker(name, self.kind, simulated)
        self._lock = anyio.Lock()
        self._speed_percent = settings.speed_percent
        self._accel_percent = settings.accel_percent
        self.version: str | None = None

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        await self._call(self._connect_blocking)

    async def close(self) -> None:
        await anyio.to_thread.run_sync(self._link.close)
        self._health.set_connected(False)

    # ------------------------------------------------------------- settings
    @property
    def speed_um_s(self) -> float:
        return self.settings.full_speed_um_s * self._speed_percent / 100.0

    @property
    def accel_um_s2(self) -> float:
        return self.settings.full_accel_um_s2 * self._accel_percent / 100.0

    async def set_speed_um_s(self, speed_um_s: float) -> None:
        """Set the top speed (rounded to the controller's 1 % steps of full scale)."""
        pct = self._percent_of(speed_um_s, self.settings.full_speed_um_s, "speed_um_s")
        await self._call(lambda: self._command(f"SMS,{pct}", expect="0"))
        self._speed_percent = pct

    async def set_accel_um_s2(self, accel_um_s2: float) -> None:
        pct = self._percent_of(accel_um_s2, self.settings.full_accel_um_s2, "accel_um_s2")
        await self._call(lambda: self._command(f"SAS,{pct}", expect="0"))
        self._accel_percent = pct

    @staticmethod
    def _percent_of(value: float, full: float, name: str) -> int:
        pct = round(100.0 * value / full) if math.isfinite(value) else -1
        if not 1 <= pct <= 100:
            raise ValueError(f"{name}={value} is outside 1..100 % of full scale ({full})")
        return int(pct)

    # --------------------------------------------------------------- motion
    async def position_um(self) -> tuple[float, float]:
        return await self._call(self._position_blocking)

    async def move_to(self, xy_um: tuple[float, float]) -> tuple[float, float]:
        """Move to ``xy_um`` (µm), wait until the move ends, return the position reached."""
        target = self._checked_target(xy_um)
        return await self._call_move(lambda abort: self._move_blocking(target, abort))

    async def move_by(self, dxy_um: tuple[float, float]) -> tuple[float, float]:
        here = await self.position_um()
        return await self.move_to((here[0] + float(dxy_um[0]), here[1] + float(dxy_um[1])))

    async def stop(self) -> None:
        """Controlled stop (``I``: decelerate, empty the queue)."""
        await self._call(self._stop_blocking)

    async def halt(self) -> None:
        """Immediate halt (``K``)."""
        await self._call(lambda: self._command("K", expect="R"))

    def expected_move_s(self, distance_um: float) -> float:
        return move_duration_s(distance_um, self.speed_um_s, self.accel_um_s2)

    def move_timeout_s(self, distance_um: float) -> float:
        s = self.settings
        return self.expected_move_s(distance_um) * s.move_timeout_factor + s.move_timeout_margin_s

    def _checked_target(self, xy_um: tuple[float, float]) -> tuple[float, float]:
        x, y = float(xy_um[0]), float(xy_um[1])
        x0, y0, x1, y1 = self.settings.travel_um
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"stage target must be finite, got ({x}, {y})")
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ValueError(f"stage target ({x:.1f}, {y:.1f}) µm is outside travel {self.settings.travel_um}")
        return x, y

    # ------------------------------------------------- async -> thread glue
    async def _call(self, fn):
        async with self._lock:
            return await self._guarded(lambda: anyio.to_thread.run_sync(fn))

    async def _call_move(self, fn):
        """A move in a worker thread; if cancelled, the wait is abandoned and the stage stopped."""
        abort = threading.Event()
        async with self._lock:
            try:
                return await self._guarded(lambda: anyio.to_thread.run_sync(lambda: fn(abort), abandon_on_cancel=True))
            except anyio.get_cancelled_exc_class():
                abort.set()
                with anyio.CancelScope(shield=True), anyio.move_on_after(2.0):
                    await anyio.to_thread.run_sync(self._stop_blocking)
                raise

    async def _guarded(self, run):
        try:
            return await run()
        except (DeviceDisconnected, DeviceTimeout, DeviceProtocolError, DeviceReplyError) as e:
            self._health.failure(e, _COUNTERS)
            raise

    # --------------------------------------------------- blocking internals
    def _connect_blocking(self) -> None:
        with self._link.lock:
            self._link.open()
            self._link.discard_input(quiet_s=0.05)
            self._command("COMP,0", expect="0")
            self.version = self._command("VERSION")
            self._command(f"SMS,{self._speed_percent}", expect="0")
            self._command(f"SAS,{self._accel_percent}", expect="0")
            if self._command("$") != "0":  # a move we lost track of: stop it (safe hold)
                self._stop_blocking()
            self._health.set_connected(True)
            self._health.ok("connects")

    def _ensure_open(self) -> None:
        if not self._link.is_open:
            self._health.count("reconnect_attempts")
            self._connect_blocking()

    def _command(self, cmd: str, expect: str | None = None, timeout_s: float | None = None) -> str:
        self._ensure_open()
        reply = self._link.command(cmd, self.settings.reply_timeout_s if timeout_s is None else timeout_s)
        if expect is not None and reply != expect:
            raise DeviceProtocolError(f"ProScan answered {cmd!r} with {reply!r}, expected {expect!r}")
        self._health.ok("commands")
        return reply

    def _position_blocking(self) -> tuple[float, float]:
        reply = self._command("P")
        parts = reply.split(",")
        try:
            x, y = int(parts[0]), int(parts[1])
        except (ValueError, IndexError):
            raise DeviceProtocolError(f"ProScan answered 'P' with {reply!r}, not a position") from None
        k = self.settings.steps_per_um
        return x / k, y / k

    def _move_blocking(self, target: tuple[float, float], abort: threading.Event) -> tuple[float, float]:
        with self._link.lock:
            here = self._position_blocking()
            distance = math.hypot(target[0] - here[0], target[1] - here[1])
            k = self.settings.steps_per_um
            cmd = f"G,{round(target[0] * k)},{round(target[1] * k)}"
            deadline = time.monotonic() + self.move_timeout_s(distance)
            self._link.discard_input()
            self._link.write(cmd)
            reply = self._link.read_reply(cmd, deadline, abort)
            if reply != "R":
                raise DeviceProtocolError(f"ProScan answered {cmd!r} with {reply!r}, expected 'R'")
            self._health.ok("moves")
            return self._position_blocking()

    def _stop_blocking(self) -> None:
        with self._link.lock:
            timeout = braking(self.speed_um_s, self.accel_um_s2).duration_s + self.settings.reply_timeout_s
            self._command("I", expect="R", timeout_s=timeout)
            self._link.discard_input(quiet_s=0.05)  # a stop mid-move may answer "R" twice


__all__ = ["ProScanSettings", "ProScanStage", "DeviceError"]
