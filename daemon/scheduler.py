"""The real-time pattern scheduler: steps every robot's trap along its trajectory.

Each tick, on an absolute deadline at the projector's rate, the scheduler advances the
*run clock* (which stops while paused and slows while a robot lags), places each robot's
sprite at its pose on its trajectory, lights the annuli of the stage, paints the image in
DMD pixels through the calibration and hands it to the projector. A stage ends when every
trajectory has ended and every robot has settled: stages are barriers.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import anyio
import anyio.from_thread
import anyio.lowlevel
import numpy as np
from oetdm.daemon.clock import Clock, WallClock
from oetdm.devices.realtime import request_fifo_priority
from oetdm.pipeline.mission import StagePlan
from oetdm.pipeline.patterns import PatternPainter

#: The interpreter switch interval the daemon runs with (s); Python's default is 5 ms.
TICK_SWITCH_INTERVAL_S = 0.0005


def tune_interpreter_for_ticks(switch_interval_s: float = TICK_SWITCH_INTERVAL_S) -> float:
    """Lower the interpreter's thread switch interval (``sys.setswitchinterval``) so a tick
    that wakes while another thread holds the GIL gets it back within ``switch_interval_s``
    (s) rather than Python's 5 ms. Call once at daemon start; never raises the interval.
    Returns the interval in force before (s)."""
    before = sys.getswitchinterval()
    if switch_interval_s < before:
        sys.setswitchinterval(switch_interval_s)
    return before


@dataclass
class TickStats:
    """Timing of the ticks so far (s): lateness is the tick's start after its deadline."""

    ticks: int = 0
    missed: int = 0
    waited: int = 0  # ticks that showed nothing new: the projector had not shown the last image yet
    render_s: list[float] = field(default_factory=list)
    lateness_s: list[float] = field(default_factory=list)

    def add(self, render_s: float, lateness_s: float) -> None:
        self.ticks += 1
        if len(self.render_s) >= 100_000:  # keep memory flat on long runs
            del self.render_s[:50_000], self.lateness_s[:50_000]
        self.render_s.append(render_s)
        self.lateness_s.append(lateness_s)

    def summary(self) -> dict:
        def q(values, p):
            return float(np.percentile(values, p)) * 1e3 if values else 0.0

        return {
            "ticks": self.ticks,
            "missed": self.missed,
            "waited": self.waited,
            "render_ms_median": q(self.render_s, 50),
            "render_ms_p99": q(self.render_s, 99),
            "jitter_ms_median": q(self.lateness_s, 50),
            "jitter_ms_p99": q(self.lateness_s, 99),
        }


@dataclass
class Governor:
    """Closed-loop pacing: the run clock slows when a robot lags its trap.

    Rate 1 while every robot is within ``follow_um`` of its trap, falling linearly to 0
    at ``wait_um``; beyond ``lost_um`` the robot is lost. A robot that keeps the run clock
    (nearly) stopped for ``max_wait_s``, lagging between ``wait_um`` and ``lost_um`` or
    never settling at the end of a stage, is lost too: it is stuck (on debris, a
    neighbour, a fouled electrode) and waiting longer will not free it. ``positions`` is
    refreshed by the tracking task (sample µm, robot id -> (x, y)); stale ones are ignored.

    A position is measured on a frame taken a little earlier (exposure, read-out and the
    tracker's own time: 0.1-0.3 s, more on a busy machine), while the trap has moved on;
    compared with the trap of *now*, a robot that follows within 2 µm would seem to lag
    by the distance the trap moved since (18-20 µm at 65 µm/s), and the clock would stop
    and start on that phantom. So the tracker hands over the trap the frame was taken
    under (``trap``), and the lag is measured against that one.
    """

    follow_um: float = 6.0
    wait_um: float = 20.0
    lost_um: float = 60.0
    stale_s: float = 1.0
    positions: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # id -> (x, y, t)
    missing: dict[int, int] = field(default_factory=dict)  # id -> frames in a row not found
    measured: dict[int, float] = field(default_factory=dict)  # id -> lag behind the frame's trap, µm
    missing_frames: int = 3
    max_wait_s: float = 10.0
    stalled_rate: float = 0.05  # below this rate the run clock counts as stopped

    def update(self, robot: int, x_um: float, y_um: float, t_s: float, trap: tuple[float, float] | None = None) -> None:
        """A tracked position (µm) from a frame taken at ``t_s``; ``trap``: where the
        robot's trap stood then (µm), the reference of its lag."""
        self.positions[robot] = (x_um, y_um, t_s)
        if trap is None:
            self.measured.pop(robot, None)
        else:
            self.measured[robot] = math.dist((x_um, y_um), trap)
        self.missing.pop(robot, None)

    def clear(self) -> None:
        """Forget every position (robots caught again, traps placed anew)."""
        self.positions.clear()
        self.missing.clear()
        self.measured.clear()

    def mark_missing(self, robot: int) -> None:
        """The tracker could not find this robot near where it was; after ``missing_frames``
        such frames in a row it counts as lost."""
        self.missing[robot] = self.missing.get(robot, 0) + 1

    def lags(self, traps: dict[int, tuple[float, float]], now_s: float) -> dict[int, float]:
        out = {}
        for k, (x, y) in traps.items():
            if self.missing.get(k, 0) >= self.missing_frames:
                out[k] = math.inf
                continue
            p = self.positions.get(k)
            if p is not None and now_s - p[2] <= self.stale_s:
                out[k] = self.measured[k] if k in self.measured else math.dist((x, y), p[:2])
        return out

    def rate(self, lags: dict[int, float]) -> float:
        worst = max(lags.values(), default=0.0)
        if worst <= self.follow_um:
            return 1.0
        return max(0.0, 1.0 - (worst - self.follow_um) / (self.wait_um - self.follow_um))


class RobotLost(Exception):
    """A robot fell too far behind its trap (closed loop): the rig must hold."""

    def __init__(self, robot: int, lag_um: float, waited_s: float | None = None):
        where = "not found near its trap" if math.isinf(lag_um) else f"{lag_um:.0f} µm behind its trap"
        if waited_s is not None:
            where += f" and not catching up for {waited_s:.0f} s"
        super().__init__(f"robot {robot} lost: {where}")
        self.robot = robot
        self.lag_um = lag_um
        self.waited_s = waited_s


class CargoLost(Exception):
    """A carrying robot's chamber no longer holds its target (closed loop): hold, find
    the target, collect it again."""

    def __init__(self, robot: int, target: int, state: str, where_um: tuple[float, float] | None = None):
        what = "at the chamber's mouth" if state == "mouth" else "no longer in the chamber"
        super().__init__(f"robot {robot}'s target {target} is {what}")
        self.robot = robot
        self.target = target
        self.state = state
        self.where_um = where_um


class PatternScheduler:
    """Steps stages on a projector. ``show`` hands an image to the projector (async).

    By default the ticks run on the event loop. Given ``submit`` (a thread-safe, non-blocking
    hand-over such as ``projector.submit``) each stage's ticks run on a dedicated ticker
    thread instead, which sleeps to its deadlines by itself, so other work on the loop
    cannot delay a tick; ``realtime_priority`` (1-99, Linux) asks for ``SCHED_FIFO`` for that
    thread, best effort (:attr:`priority` says what it got). ``on_tick`` then runs on the
    ticker thread; ``hold`` and ``blank`` always use ``show`` on the loop.

    Every deadline is on ``clock`` (:mod:`daemon.clock`; the wall clock by default), and so
    is the governor's time: a :class:`~oetdm.daemon.clock.SteppedClock` runs the ticks in
    simulated time, as fast as the CPU allows.

    Given ``presented`` (the sequence number of the newest pattern on screen) and a
    ``show`` / ``submit`` that return each pattern's number, the run clock keeps at most
    ``max_lead_ticks`` moving images ahead of the projector: a projector that falls behind
    (a busy machine starving its window) slows the traps instead of making them jump, each
    jump a kick under a carrying robot; between two images on screen a trap moves at most
    that many ticks' steps. A tick that finds the projector behind shows nothing new
    (:attr:`TickStats.waited`); after ``max_present_wait_s`` the ticks go on regardless (a
    projector that stopped is the health check's to report).
    """

    def __init__(
        self,
        painter: PatternPainter,
        show: Callable[[np.ndarray], Awaitable[object]],
        rate_hz: float = 60.0,
        max_speed_um_s: float = 1100.0,
        governor: Governor | None = None,
        clock: Clock | None = None,
        on_tick: Callable[[str, float, list], None] | None = None,
        submit: Callable[[np.ndarray], object] | None = None,
        realtime_priority: int | None = None,
        presented: Callable[[], int] | None = None,
        max_lead_ticks: int = 3,
        max_present_wait_s: float = 0.5,
    ):
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.painter = painter
        self.show = show
        self.submit = submit
        self.realtime_priority = realtime_priority
        self.priority = "normal"  # the ticker thread's scheduling, once one ran
        self.period_s = 1.0 / rate_hz
        self.max_speed_um_s = max_speed_um_s
        self.governor = governor  # None: open loop
        self.clock: Clock = clock if clock is not None else WallClock()
        if max_lead_ticks < 1:
            raise ValueError("max_lead_ticks must be >= 1")
        self.presented = presented
        self.max_present_wait_s = max_present_wait_s
        self._moving_seqs: deque[int] = deque(maxlen=max_lead_ticks)  # the last images that moved the traps
        self._behind_since: float | None = None  # projector behind since (clock s)
        self.on_tick = on_tick
        self.stats = TickStats()
        self.paused = False
        self.aborted = False
        self.last_poses: list[tuple[float, float, float]] = []
        self.last_annuli: list[tuple[float, float]] = []
        self.last_traps: dict[int, tuple[float, float]] = {}  # robot id -> trap centre shown, µm
        self.interrupt: BaseException | None = None  # raised by the next tick (set from outside)
        self.run_time_s = 0.0
        self.max_lag_um: dict[int, float] = {}
        self._lags: dict[int, float] = {}  # the last tick's, robot id -> µm
        self._stalled_since: float | None = None  # run clock stopped by a lagging robot, s

    # -------------------------------------------------------------- controls
    def pause(self) -> None:
        """Freeze every trap where it is."""
        self.paused = True
        self._stalled_since = None

    def resume(self) -> None:
        self.paused = False
        self._stalled_since = None  # robots get the full wait again

    def abort(self) -> None:
        """Stop the stage at the next tick, traps held where they are."""
        self.aborted = True

    # ------------------------------------------------------------------ runs
    def check_speeds(self, stage: StagePlan, dt_s: float = 0.05) -> None:
        """Refuse a stage whose trajectories move faster than the configured maximum."""
        for k, track in stage.tracks.items():
            ts = np.arange(0.0, track.duration_s + dt_s, dt_s)
            pts = np.array([track.pose_at(t)[:2] for t in ts])
            if len(pts) > 1:
                v = np.max(np.hypot(*np.diff(pts, axis=0).T)) / dt_s
                if v > self.max_speed_um_s * 1.01:
                    raise ValueError(
                        f"stage {stage.name}: robot {k} moves at {v:.0f} µm/s, "
                        f"above the maximum {self.max_speed_um_s:.0f} µm/s"
                    )

    async def run_stage(self, stage: StagePlan) -> float:
        """Run one stage to its end (all robots arrived and settled); returns its run time (s).

        Raises :class:`RobotLost` in closed loop when a robot falls too far behind.
        """
        self.check_speeds(stage)
        self._stalled_since = None
        if self.submit is not None:
            return await self._run_stage_on_thread(stage)
        tau = 0.0
        deadline = self.clock.now()
        while not self.aborted:
            deadline += self.period_s
            await self.clock.sleep_until(deadline)
            deadline, now, lateness = self._started(deadline)
            if self._projector_behind(now):
                continue
            tau, image, render = self._render(stage, tau, now)
            self._shown(await self.show(image))
            if self._ticked(stage, tau, now, render, lateness):
                break
        return tau

    def _projector_behind(self, now: float) -> bool:
        """Whether this tick waits for the projector to catch up with the moving images."""
        seqs = self._moving_seqs
        if self.presented is None or len(seqs) < (seqs.maxlen or 1):
            return False
        if self.presented() >= seqs[0]:
            self._behind_since = None
            return False
        if self._behind_since is None:
            self._behind_since = now
        elif now - self._behind_since > self.max_present_wait_s:
            self._behind_since = None
            return False
        self.stats.waited += 1
        return True

    def _shown(self, seq: object) -> None:
        """Book the number the projector gave the image just handed over (None: unknown,
        and nothing is waited for)."""
        if isinstance(seq, int) and not isinstance(seq, bool):
            self._moving_seqs.append(seq)
        else:
            self._moving_seqs.clear()

    def _started(self, deadline: float) -> tuple[float, float, float]:
        """A tick starts: (its deadline, now, lateness) in s; a whole period lost is
        counted as missed and the deadlines re-anchored on now."""
        now = self.clock.now()
        lateness = max(0.0, now - deadline)
        if lateness > self.period_s:
            self.stats.missed += int(lateness // self.period_s)
            deadline = now
        return deadline, now, lateness

    def _render(self, stage: StagePlan, tau: float, now: float) -> tuple[float, np.ndarray, float]:
        """Advance the run clock and paint the traps: (run time s, image, render time s)."""
        t0 = time.perf_counter()
        if self.interrupt is not None:
            exc, self.interrupt = self.interrupt, None
            raise exc
        rate = 0.0 if self.paused else self._rate(stage, tau, now)
        end = stage.duration_s + stage.settle_s
        if not self.paused:
            self._watch_stall(rate if tau < end else 0.0, now)
        tau = min(tau + self.period_s * rate, end)
        poses, annuli = self._frame(stage, tau)
        image = self.painter.paint(poses, annuli, stage.sprite_value)
        self.last_poses, self.last_annuli, self.run_time_s = poses, annuli, tau
        self.last_traps = {k: (p[0], p[1]) for k, p in zip(sorted(stage.tracks), poses)}
        return tau, image, time.perf_counter() - t0

    def _ticked(self, stage: StagePlan, tau: float, now: float, render: float, lateness: float) -> bool:
        """Book the shown tick; whether the stage is over."""
        self.stats.add(render, lateness)
        if self.on_tick is not None:
            self.on_tick(stage.name, tau, self.last_poses)
        return tau >= stage.duration_s + stage.settle_s and self._settled(stage, tau, now)

    # ---------------------------------------------------------- ticker thread
    async def _run_stage_on_thread(self, stage: StagePlan) -> float:
        """The stage's ticks on a dedicated thread; its result or error comes back here.
        Cancelling this stops the thread at its next tick."""
        token = anyio.lowlevel.current_token()
        done = anyio.Event()
        stop = threading.Event()
        out: dict[str, object] = {}

        def main() -> None:
            try:
                self.priority = request_fifo_priority(self.realtime_priority)
                out["tau"] = self._tick_on_thread(stage, stop)
            except BaseException as exc:  # handed to the awaiting task
                out["error"] = exc
            finally:
                try:
                    anyio.from_thread.run_sync(done.set, token=token)
                except RuntimeError:  # the loop is gone
                    pass

        thread = threading.Thread(target=main, name="pattern-ticker", daemon=True)
        thread.start()
        try:
            await done.wait()
        finally:
            stop.set()
            with anyio.CancelScope(shield=True):
                await anyio.to_thread.run_sync(thread.join, 1.0)
        if "error" in out:
            raise out["error"]  # type: ignore[misc]
        return float(out["tau"])  # type: ignore[arg-type]

    def _tick_on_thread(self, stage: StagePlan, stop: threading.Event) -> float:
        assert self.submit is not None
        tau = 0.0
        deadline = self.clock.now()
        while not (self.aborted or stop.is_set()):
            deadline += self.period_s
            self.clock.wait_until(deadline)
            deadline, now, lateness = self._started(deadline)
            if self._projector_behind(now):
                continue
            tau, image, render = self._render(stage, tau, now)
            self._shown(self.submit(image))
            if self._ticked(stage, tau, now, render, lateness):
                break
        return tau

    async def hold(self, duration_s: float) -> None:
        """Keep showing the last traps (a safe hold) for a while."""
        t_end = self.clock.now() + duration_s
        while self.clock.now() < t_end:
            await self.show(self.painter.paint(self.last_poses, self.last_annuli))
            await self.clock.sleep_until(min(self.clock.now() + self.period_s, t_end))

    async def blank(self) -> None:
        """Switch every trap off."""
        await self.show(self.painter.paint([], []))

    # -------------------------------------------------------------- internals
    def _frame(self, stage: StagePlan, tau: float):
        poses = [stage.tracks[k].pose_at(tau) for k in sorted(stage.tracks)]
        annuli = list(stage.hold_always)
        for k, point in stage.hold_until_arrival.items():
            if tau < stage.tracks[k].duration_s:
                annuli.append(point)
        return poses, annuli

    def _traps(self, stage: StagePlan, tau: float) -> dict[int, tuple[float, float]]:
        return {k: tr.pose_at(tau)[:2] for k, tr in stage.tracks.items()}

    def _rate(self, stage: StagePlan, tau: float, now: float) -> float:
        if self.governor is None:
            return 1.0
        lags = self._lags = self.governor.lags(self._traps(stage, tau), now)
        for k, lag in lags.items():
            self.max_lag_um[k] = max(self.max_lag_um.get(k, 0.0), lag)
            if lag > self.governor.lost_um:
                raise RobotLost(k, lag)
        return self.governor.rate(lags)

    def _watch_stall(self, rate: float, now: float) -> None:
        """Raise :class:`RobotLost` for the worst-lagging robot once the run clock has been
        stopped (``rate`` below the governor's ``stalled_rate``, or the stage over but not
        settled) for ``max_wait_s``; progress resets the wait."""
        g = self.governor
        if g is None or rate >= g.stalled_rate or not self._lags:
            self._stalled_since = None
            return
        if self._stalled_since is None:
            self._stalled_since = now
        elif now - self._stalled_since > g.max_wait_s:
            robot, lag = max(self._lags.items(), key=lambda kv: kv[1])
            raise RobotLost(robot, lag, waited_s=now - self._stalled_since)

    def _settled(self, stage: StagePlan, tau: float, now: float) -> bool:
        if self.governor is None:
            return True
        lags = self.governor.lags(self._traps(stage, tau), now)
        return all(lag <= self.governor.follow_um for lag in lags.values())
