"""Time as a seam: what the pattern scheduler (and whatever paces itself by it) reads and
waits on.

:class:`WallClock` is the rig's: monotonic seconds, a deadline met by sleeping until just
before it and waiting out the last stretch precisely. :class:`SteppedClock` is simulated
time for tests: it stands still until the one task that drives it (the scheduler's ticks)
waits for a deadline, then jumps there at once; every other task that waits on it waits
for the driver to get there. Runs on a stepped clock go as fast as the CPU allows and do
the same at any load.
"""

from __future__ import annotations

import time
from typing import Protocol

import anyio
import anyio.lowlevel


class Clock(Protocol):
    """Seconds on one time line, and ways to wait for a point on it."""

    def now(self) -> float:
        """The time now, s."""
        ...

    async def sleep_until(self, t_s: float) -> None:
        """Return (on the event loop) once :meth:`now` has reached ``t_s``; a deadline
        already passed returns at once, after a checkpoint."""
        ...

    def wait_until(self, t_s: float) -> None:
        """Block the calling thread until :meth:`now` has reached ``t_s``."""
        ...

    async def sleep(self, dt_s: float) -> None:
        """Wait ``dt_s`` seconds of this clock's time (on the event loop)."""
        ...


class WallClock:
    """Monotonic wall time. ``spin_s``: the last stretch before a deadline is waited out
    by polling, since the event loop's timers and ``time.sleep`` are only good to about a
    millisecond. The poll keeps the GIL: giving it away to a busy thread costs up to a
    switch interval to get it back."""

    def __init__(self, spin_s: float = 0.002):
        self.spin_s = spin_s

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t_s: float) -> None:
        rest = t_s - time.monotonic() - self.spin_s
        if rest > 0:
            await anyio.sleep(rest)
        else:
            await anyio.lowlevel.checkpoint()
        while time.monotonic() < t_s:
            pass

    def wait_until(self, t_s: float) -> None:
        rest = t_s - time.monotonic() - self.spin_s
        if rest > 0:
            time.sleep(rest)
        while time.monotonic() < t_s:
            pass

    async def sleep(self, dt_s: float) -> None:
        await anyio.sleep(dt_s)


class SteppedClock:
    """Simulated time driven by one task (tests; single event loop).

    :meth:`sleep_until` moves the time straight to its deadline and yields once, so each
    task waiting on :meth:`sleep` (they poll at every checkpoint) sees every step the
    driver takes, in order: asyncio runs ready tasks first come, first served. Only the
    driver may call :meth:`sleep_until` or :meth:`wait_until`; a task calling
    :meth:`sleep` with no driver running waits for ever (guard the test with a timeout).
    """

    def __init__(self, start_s: float = 0.0):
        self._t = float(start_s)

    def now(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> None:
        """Move the time on by ``dt_s`` (s, ≥ 0) without waiting."""
        if dt_s < 0:
            raise ValueError(f"time does not run backwards (dt_s={dt_s})")
        self._t += dt_s

    async def sleep_until(self, t_s: float) -> None:
        self._t = max(self._t, t_s)
        await anyio.lowlevel.checkpoint()

    def wait_until(self, t_s: float) -> None:
        self._t = max(self._t, t_s)

    async def sleep(self, dt_s: float) -> None:
        t_end = self._t + dt_s
        while self._t < t_end:
            await anyio.lowlevel.checkpoint()
