"""Run a :class:`~sim.world.World` against the wall clock, as a rig would.

The devices' twins (camera, projector, stage) act on the world from other threads while a
physics thread advances it by the time that has passed. Everything touching the world
holds :attr:`RealTimeWorld.lock`. If a step falls behind (the machine is busy) the world
catches up by the time that passed, up to ``max_lag_s`` (2 s), in steps of ``dt_s``
(10 ms) that also end at each image's time, ``max_chunk_s`` (0.1 s) of them between two
short pauses; beyond that simulated time slows
down, and :attr:`RealTimeWorld.time_lost_s` says by how much. Lost time is a trap jump as
the sample sees it (the patterns of the lost time never act): with 0.1 s, a busy 2-core
machine lost 9 % of a run's time and the carrying robots lurched at 300-600 µm/s where a
sphere slips out within a second or two; with 0.5 s and 10 ms catch-up steps, a 5-robot
demo beside four other busy processes (niced) lost 62 s of its 170 s, and its spheres
slipped out of its robots. A world that cannot keep up loses time whatever the bound: only
a world that sets the daemon's clock (lockstep) avoids it.

While it runs, the world reads the time of each projector image from it
(:attr:`World.time_source <sim.world.World.time_source>`): an image shown while the
physics is stepping acts from the world time of its showing, so a chunk of physics that
catches up after a busy spell still sees each pattern for as long as it was up, instead of
the last one for the whole chunk (which moved the traps in jumps of a chunk's length).
A camera brings the world up to now before it looks (:meth:`RealTimeWorld.catch_up`), so
the world seen is never older than the frame's time however far the physics thread fell
behind.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from oetdm.sim.world import World, compile_physics


class RealTimeWorld:
    """A world stepped in real time on its own thread (``with rtw.lock:`` to touch it)."""

    def __init__(
        self,
        world: World,
        dt_s: float = 0.01,
        max_lag_s: float = 2.0,
        clock=time.monotonic,
        lock: threading.RLock | None = None,
        thread_setup: Callable[[], str] | None = None,
    ):
        self.world = world
        self.dt_s = dt_s
        #: called first on the physics thread (a real-time priority, say); what it returned
        self.thread_setup = thread_setup
        self.thread_set_up_as: str | None = None
        self.max_lag_s = max_lag_s
        self.clock = clock
        self.lock = lock if lock is not None else threading.RLock()
        self.time_lost_s = 0.0
        self.min_pause_s = 0.002
        self.max_chunk_s = 0.1  # world time the physics thread steps at once before it pauses
        self.steps = 0
        self._anchor = (self.clock(), world.t_s)  # (wall s, world s) the physics is stepping to
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> RealTimeWorld:
        if self._thread is None:
            compile_physics()  # before the clock runs: compiling in the first step is time lost
            self._stop.clear()
            self._anchor = (self.clock(), self.world.t_s)
            self.world.time_source = self.world_time_now
            self.world.catch_up = self.catch_up
            self._thread = threading.Thread(target=self._loop, name="sim-physics", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            if self.world.time_source == self.world_time_now:
                self.world.time_source = None
                self.world.catch_up = None
            self.world.settle_light()

    def world_time_now(self) -> float:
        """The world time (s) that corresponds to now on the wall clock."""
        return self._world_time_at(self.clock())

    def _world_time_at(self, wall_s: float) -> float:
        wall, world_s = self._anchor
        return world_s + (wall_s - wall)

    def __enter__(self) -> RealTimeWorld:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def catch_up(self, at_most_s: float | None = None) -> None:
        """Advance the world to the time that corresponds to now (up to ``max_lag_s`` at
        once; beyond that the time is lost). The physics thread calls this in a loop; a
        camera calls it before it looks (:attr:`World.catch_up`), so a frame never shows
        the world as it was a chunk of physics ago (a robot would seem to lag its trap).
        ``at_most_s``: advance by no more than this world time now; the rest is still owed
        and done by the next calls (not lost)."""
        with self.lock:
            now = self.clock()
            behind = self._world_time_at(now) - self.world.t_s
            if behind > self.max_lag_s:
                self.time_lost_s += behind - self.max_lag_s
                behind = self.max_lag_s
            self._anchor = (now, self.world.t_s + max(behind, 0.0))
            if at_most_s is not None:
                behind = min(behind, at_most_s)
            if behind > 0:
                # never in longer steps: the robots' response is explicit in the light of a
                # step's start, and with 40 ms steps a held robot shook at 800 µm/s
                self.world.advance(behind, self.dt_s)
                self.steps += 1

    def _loop(self) -> None:
        if self.thread_setup is not None:
            self.thread_set_up_as = self.thread_setup()
        while not self._stop.is_set():
            started = self.clock()
            # In chunks, with a pause between: at a real-time priority a whole 2 s catch-up
            # (about 1 s of CPU) would hold a one-core machine's other threads off that long.
            self.catch_up(at_most_s=self.max_chunk_s)
            # Always pause a little: a thread that takes the lock straight back starves the
            # camera and projector threads waiting on it (Python's locks are not fair).
            spare = self.dt_s - (self.clock() - started)
            self._stop.wait(max(spare, self.min_pause_s))


class LockstepWorld:
    """A world with no thread of its own: stepped, on demand, to the time of a clock the
    daemon obeys (``now``, s: the simulated time of a
    :class:`~oetdm.daemon.clock.LockstepLoop`). It is brought up to ``now`` before a
    camera looks (:attr:`World.catch_up <sim.world.World.catch_up>`) and before each
    projector image is stamped (:attr:`World.time_source <sim.world.World.time_source>`),
    so an image acts from the simulated time it was shown and a frame shows the world at
    the simulated time of its snap. The same ``lock`` / ``world`` / ``stop`` as
    :class:`RealTimeWorld`, so the devices' twins need not know which one runs; nothing
    is ever lost (:attr:`time_lost_s` stays 0).
    """

    thread_set_up_as: str | None = None  # no physics thread

    def __init__(self, world: World, now: Callable[[], float], dt_s: float = 0.01, lock: threading.RLock | None = None):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.world = world
        self.now = now
        self.dt_s = dt_s
        self.lock = lock if lock is not None else threading.RLock()
        self.time_lost_s = 0.0
        self.steps = 0
        self._anchor = (now(), world.t_s)  # (clock s, world s)

    def start(self) -> LockstepWorld:
        self._anchor = (self.now(), self.world.t_s)
        self.world.time_source = self.world_time_now
        self.world.catch_up = self.catch_up
        return self

    def stop(self) -> None:
        with self.lock:
            self.catch_up()
            if self.world.time_source == self.world_time_now:
                self.world.time_source = None
                self.world.catch_up = None
            self.world.settle_light()

    def __enter__(self) -> LockstepWorld:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def world_time_now(self) -> float:
        """The world time (s) of the clock's now, the world first brought up to it (so an
        image shown now acts from now on, and no image waits in the world's queue)."""
        self.catch_up()
        return self._world_time()

    def _world_time(self) -> float:
        clock_s, world_s = self._anchor
        return world_s + (self.now() - clock_s)

    def catch_up(self, at_most_s: float | None = None) -> None:
        """Step the world to the clock's now (in steps of at most ``dt_s``)."""
        with self.lock:
            behind = self._world_time() - self.world.t_s
            if at_most_s is not None:
                behind = min(behind, at_most_s)
            if behind > 1e-9:
                self.world.advance(behind, self.dt_s)
                self.steps += 1
