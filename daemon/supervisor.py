"""The supervisor: named anyio tasks restarted with backoff, health, signals, cleanup.

- Each task runs in a restart loop: when it raises, it is restarted after an exponential
  backoff (``initial_backoff_s`` × ``factor``ⁿ, at most ``max_backoff_s``) that resets once
  a run lasted ``stable_after_s``. ``max_failures`` failures (of all tasks) within
  ``window_s`` end the supervisor with :class:`SupervisorGaveUp`, so the process exits with
  an error and systemd's ``Restart=on-failure`` takes over. A task that returns is done.
- Critical tasks check in with :meth:`TaskHandle.beat`; :meth:`Supervisor.healthy` is True
  while every critical task runs and beat within its ``heartbeat_timeout_s``. ``READY=1``
  is sent once every critical task has beaten; ``WATCHDOG=1`` only while healthy.
- SIGTERM / SIGINT (``anyio.open_signal_receiver``) -> ``STOPPING=1``, cancel all tasks,
  then the cleanup callbacks (last registered first) under a shielded cancel scope with
  a deadline of ``cleanup_deadline_s``.

Needs to run in the main thread for signals (``handle_signals=False`` otherwise).
"""

from __future__ import annotations

import inspect
import signal
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import anyio
import structlog
from oetdm.daemon.notify import Notifier, watchdog_loop

log = structlog.get_logger(__name__)

TaskFn = Callable[["TaskHandle"], Awaitable[None]]
Cleanup = Callable[[], Awaitable[None] | None]
FailureCallback = Callable[[str, BaseException], None]


class SupervisorGaveUp(RuntimeError):
    """Too many task failures within the window; the process should exit with an error."""


@dataclass(frozen=True)
class RestartPolicy:
    """Backoff and give-up thresholds (seconds)."""

    initial_backoff_s: float = 0.5
    max_backoff_s: float = 30.0
    factor: float = 2.0
    stable_after_s: float = 30.0
    max_failures: int = 5
    window_s: float = 60.0


@dataclass
class TaskState:
    """What the supervisor knows about one task."""

    name: str
    critical: bool
    heartbeat_timeout_s: float
    running: bool = False
    done: bool = False
    starts: int = 0
    failures: int = 0
    last_error: str | None = None
    started_at: float = 0.0
    last_beat: float | None = None
    next_backoff_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            k: getattr(self, k)
            for k in ("name", "critical", "running", "done", "starts", "failures", "last_error", "last_beat")
        }


class TaskHandle:
    """Given to each task: ``beat()`` to check in, ``name`` for logs."""

    def __init__(self, state: TaskState, clock: Callable[[], float]) -> None:
        self._state = state
        self._clock = clock

    @property
    def name(self) -> str:
        return self._state.name

    def beat(self) -> None:
        """Check in: this task is making progress."""
        self._state.last_beat = self._clock()


@dataclass
class _Spec:
    name: str
    fn: TaskFn
    state: TaskState
    restart: bool = True


@dataclass
class _Failures:
    times: list[float] = field(default_factory=list)

    def add(self, t: float, window_s: float) -> int:
        self.times = [x for x in self.times if t - x <= window_s] + [t]
        return len(self.times)


class Supervisor:
    """Runs tasks until a signal, :meth:`stop`, all tasks done, or too many failures."""

    def __init__(
        self,
        policy: RestartPolicy = RestartPolicy(),
        *,
        notifier: Notifier | None = None,
        cleanup_deadline_s: float = 3.0,
        handle_signals: bool = True,
        on_failure: FailureCallback | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy = policy
        self.notifier = notifier or Notifier()
        self.cleanup_deadline_s = cleanup_deadline_s
        self.handle_signals = handle_signals
        self.on_failure = on_failure
        self.stop_reason: str | None = None
        self.is_ready = False
        self._clock = clock
        self._specs: dict[str, _Spec] = {}
        self._cleanups: list[tuple[str, Cleanup]] = []
        self._failures = _Failures()
        self._gave_up: SupervisorGaveUp | None = None
        self._scope: anyio.CancelScope | None = None
        self._live = 0

    # ---------------------------------------------------------------- setup
    def add(
        self, name: str, fn: TaskFn, *, critical: bool = False, heartbeat_timeout_s: float = 5.0, restart: bool = True
    ) -> TaskHandle:
        """Register task ``fn(handle)`` before :meth:`run`."""
        if name in self._specs:
            raise ValueError(f"task {name!r} already registered")
        state = TaskState(
            name=name,
            critical=critical,
            heartbeat_timeout_s=heartbeat_timeout_s,
            next_backoff_s=self.policy.initial_backoff_s,
        )
        self._specs[name] = _Spec(name, fn, state, restart)
        return TaskHandle(state, self._clock)

    def add_cleanup(self, fn: Cleanup, name: str | None = None) -> None:
        """Run ``fn()`` (sync or async) at shutdown; last registered runs first."""
        self._cleanups.append((name or str(getattr(fn, "__name__", repr(fn))), fn))

    # ---------------------------------------------------------------- health
    def tasks(self) -> dict[str, TaskState]:
        return {name: spec.state for name, spec in self._specs.items()}

    def unhealthy(self) -> list[str]:
        """Critical tasks that are not running or have not beaten within their timeout."""
        now = self._clock()
        bad = []
        for spec in self._specs.values():
            st = spec.state
            if not st.critical or (st.done and st.last_error is None):
                continue
            if not st.running or st.last_beat is None or now - st.last_beat > st.heartbeat_timeout_s:
                bad.append(st.name)
        return bad

    def healthy(self) -> bool:
        return not self.unhealthy()

    # ---------------------------------------------------------------- running
    def stop(self, reason: str = "stop requested") -> None:
        """Cancel every task (then clean up); call it from the event loop's thread (a task
        or a callback), not from another thread."""
        if self.stop_reason is None:
            self.stop_reason = reason
            log.info("supervisor stopping", reason=reason)
            self.notifier.stopping(reason)
        if self._scope is not None:
            self._scope.cancel()

    async def run(self) -> None:
        """Run until stopped; raises :class:`SupervisorGaveUp` after too many failures.
        Cleanup always runs, within ``cleanup_deadline_s``."""
        try:
            async with anyio.create_task_group() as tg:
                self._scope = tg.cancel_scope
                if self.stop_reason is not None:  # stopped before it started
                    tg.cancel_scope.cancel()
                if self.handle_signals:
                    tg.start_soon(self._watch_signals)
                tg.start_soon(
                    watchdog_loop, self.notifier, self.healthy, None, lambda: "stalled: " + ", ".join(self.unhealthy())
                )
                tg.start_soon(self._announce_ready)
                self._live = len(self._specs)
                for spec in self._specs.values():
                    tg.start_soon(self._keep_running, spec, name=f"task:{spec.name}")
                if not self._specs:
                    self.stop("no tasks")
        finally:
            self._scope = None
            with anyio.CancelScope(shield=True):
                await self._clean_up()
        if self._gave_up is not None:
            raise self._gave_up

    async def _keep_running(self, spec: _Spec) -> None:
        st, policy = spec.state, self.policy
        handle = TaskHandle(st, self._clock)
        try:
            while True:
                st.running, st.starts, st.started_at = True, st.starts + 1, self._clock()
                structlog.contextvars.bind_contextvars(task=spec.name)
                try:
                    await spec.fn(handle)
                except Exception as exc:
                    st.running = False
                    if not self._after_failure(spec, exc) or not spec.restart:
                        return
                    log.warning(
                        "task failed; restarting", task=spec.name, error=st.last_error, backoff_s=st.next_backoff_s
                    )
                    await anyio.sleep(st.next_backoff_s)
                    st.next_backoff_s = min(st.next_backoff_s * policy.factor, policy.max_backoff_s)
                    continue
                st.running, st.done = False, True
                log.info("task finished", task=spec.name)
                return
        finally:
            st.running = False
            self._live -= 1
            if self._live == 0:
                self.stop("all tasks finished")

    def _after_failure(self, spec: _Spec, exc: BaseException) -> bool:
        """Record a failure; False when the supervisor gives up."""
        st, policy = spec.state, self.policy
        now = self._clock()
        st.failures += 1
        st.last_error = f"{type(exc).__name__}: {exc}"
        if now - st.started_at >= policy.stable_after_s:
            st.next_backoff_s = policy.initial_backoff_s
        log.error("task raised", task=spec.name, error=st.last_error, exc_info=(type(exc), exc, exc.__traceback__))
        if self.on_failure is not None:
            try:
                self.on_failure(spec.name, exc)
            except Exception:
                log.exception("on_failure callback failed")
        recent = self._failures.add(now, policy.window_s)
        if recent >= policy.max_failures:
            msg = f"{recent} task failures within {policy.window_s:g} s (last: {spec.name}: {st.last_error})"
            self._gave_up = SupervisorGaveUp(msg)
            self.stop(f"gave up: {msg}")
            return False
        if not spec.restart:
            st.done = True
        return True

    async def _watch_signals(self) -> None:
        with anyio.open_signal_receiver(signal.SIGTERM, signal.SIGINT) as signals:
            async for signum in signals:
                self.stop(f"signal {signal.Signals(signum).name}")
                return

    async def _announce_ready(self) -> None:
        critical = [s.state for s in self._specs.values() if s.state.critical]
        while any(st.last_beat is None for st in critical):
            await anyio.sleep(0.02)
        self.notifier.ready("running")
        self.is_ready = True
        log.info("supervisor ready", tasks=list(self._specs))

    async def _clean_up(self) -> None:
        """Run cleanups (LIFO) until the shared deadline; report what did not finish."""
        pending = list(reversed(self._cleanups))
        with anyio.move_on_after(self.cleanup_deadline_s) as scope:
            while pending:
                name, fn = pending[0]
                try:
                    result = fn()
                    if inspect.isawaitable(result):
                        await result
                except Exception:
                    log.exception("cleanup failed", cleanup=name)
                pending.pop(0)
        if scope.cancelled_caught:
            log.error("cleanup deadline passed", deadline_s=self.cleanup_deadline_s, unfinished=[n for n, _ in pending])
