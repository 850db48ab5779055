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

import asyncio
import selectors
import time
from collections.abc import Awaitable, Callable
from typing import Any, Protocol, TypeVar

import anyio
import anyio.lowlevel
import anyio.to_thread

T = TypeVar("T")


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


class LockstepLoop(asyncio.SelectorEventLoop):
    """An asyncio event loop on simulated time, for the lockstep simulation.

    :meth:`time` is a simulated clock (s, from 0) that moves only when the loop has
    nothing left to do now: no callback ready, no I/O ready and no worker thread of the
    watched limiter (:meth:`watch`, anyio's default one in :func:`run_lockstep`) at work.
    Then it jumps straight to the loop's next timer. So every ``anyio.sleep``, timeout
    and timer of the run is simulated time, a worker thread's work takes none (it is
    charged explicitly where it matters), and a run does the same at any load, as fast as
    the CPU allows. While a worker thread works, the loop waits for it in real time.

    While ``paced()`` (:meth:`pace`) is true, the simulated time follows the wall clock
    instead of jumping: a daemon waiting for an operator (idle, paused, holding) waits as
    long as it would on a rig, and its heartbeats do not race through simulated hours.
    """

    def __init__(self) -> None:
        self._sim_s = 0.0
        self._busy: Callable[[], bool] = lambda: False
        self._paced: Callable[[], bool] = lambda: False
        super().__init__(selector=_JumpingSelector(self))

    def time(self) -> float:
        return self._sim_s

    def watch(self, busy: Callable[[], bool]) -> None:
        """Time stands still while ``busy()`` is true (worker threads at work)."""
        self._busy = busy

    def pace(self, paced: Callable[[], bool]) -> None:
        """While ``paced()`` is true, simulated time follows the wall clock (waits are real)."""
        self._paced = paced

    def _jump(self, dt_s: float) -> None:
        self._sim_s += dt_s


class _JumpingSelector(selectors.DefaultSelector):
    """The selector of a :class:`LockstepLoop`: a wait with nothing ready moves the
    simulated time on by the wait instead of waiting (unless worker threads are busy)."""

    def __init__(self, loop: LockstepLoop):
        super().__init__()
        self._loop = loop

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        events = super().select(0)
        if events or timeout == 0:
            return events
        if self._loop._busy():  # a worker thread's result comes through the loop's self-pipe
            return super().select(0.05 if timeout is None else min(timeout, 0.05))
        if timeout is None:  # nothing scheduled: only another thread can wake the loop
            return super().select(None)
        if self._loop._paced():  # wait for real, and let the simulated time follow
            t0 = time.monotonic()
            events = super().select(timeout)
            self._loop._jump(min(timeout, time.monotonic() - t0))
            return events
        self._loop._jump(timeout)
        return []


def run_lockstep(fn: Callable[..., Awaitable[T]], *args: Any) -> T:
    """``anyio.run(fn, *args)`` on a :class:`LockstepLoop` whose time stands still while
    any of anyio's default worker threads works."""

    async def main() -> T:
        loop = asyncio.get_running_loop()
        assert isinstance(loop, LockstepLoop)
        limiter = anyio.to_thread.current_default_thread_limiter()
        loop.watch(lambda: limiter.borrowed_tokens > 0)
        return await fn(*args)

    return anyio.run(main, backend="asyncio", backend_options={"loop_factory": LockstepLoop})


def on_lockstep_loop() -> bool:
    """Whether the running event loop is a :class:`LockstepLoop` (simulated time)."""
    try:
        return isinstance(asyncio.get_running_loop(), LockstepLoop)
    except RuntimeError:
        return False


class LoopClock:
    """The running event loop's time as a :class:`Clock`: on a :class:`LockstepLoop`,
    the simulated time of the lockstep rig (``simulated`` is then True). Waits are the
    loop's timers, so the pattern ticks run on the loop (no ticker thread:
    :meth:`wait_until` refuses). Bind it inside the loop (:meth:`bind`, or the first
    :meth:`now` there); :meth:`now` may then be read from any thread."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None

    def bind(self) -> LoopClock:
        self._loop = asyncio.get_running_loop()
        return self

    @property
    def simulated(self) -> bool:
        return isinstance(self._loop, LockstepLoop)

    def now(self) -> float:
        if self._loop is None:
            self.bind()
        assert self._loop is not None
        return self._loop.time()

    async def sleep_until(self, t_s: float) -> None:
        await anyio.sleep(max(0.0, t_s - self.now()))

    def wait_until(self, t_s: float) -> None:
        raise RuntimeError("a LoopClock's waits are on the event loop: tick there (RunSettings.tick_thread=False)")

    async def sleep(self, dt_s: float) -> None:
        await anyio.sleep(dt_s)
