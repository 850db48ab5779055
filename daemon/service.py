"""``oetdm run``: the rig as a service — what systemd starts.

A :class:`~daemon.supervisor.Supervisor` keeps the tasks running: the Zenoh bus (command
queryables, state, events, previews), a steady state publisher, the camera preview, and
the device-health watch that puts the rig on hold when a device fails. Commands start
work in the background and answer at once; one run at a time. With ``--sim`` every
device is its simulated twin on a seeded world stepped in real time; with ``--sim
--lockstep`` the world is stepped on simulated time instead (``docs/lockstep.md``): a
run goes as fast as the CPU allows, and waiting for an operator goes at the wall
clock's pace.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import anyio
import cv2
import numpy as np
import structlog
from oetdm.daemon.bus import Bus, BusConfig
from oetdm.daemon.calibrate_run import CalibrateRun
from oetdm.daemon.clock import LockstepLoop, LoopClock, on_lockstep_loop, run_lockstep
from oetdm.daemon.detect_run import DetectRun
from oetdm.daemon.engine import Plan, RunEngine
from oetdm.daemon.harvest_run import HarvestRun
from oetdm.daemon.heap import freeze_startup_objects, trim_heap
from oetdm.daemon.outcomes import Outcome
from oetdm.daemon.recorder import Recorder, machine_to_recording
from oetdm.daemon.run import RunSettings, SwapRun
from oetdm.daemon.state import CommandRefused, State, StateMachine
from oetdm.daemon.supervisor import RestartPolicy, Supervisor, TaskHandle
from oetdm.devices.config import RigConfig
from oetdm.devices.errors import DeviceError
from oetdm.devices.rig import Rig, open_rig, start_lockstep_world, start_world
from oetdm.pipeline.calibration import Calibration

if TYPE_CHECKING:
    from oetdm.daemon.run_index import RunIndex
    from oetdm.sim.clock import LockstepWorld, RealTimeWorld

log = structlog.get_logger(__name__)


@dataclass
class ServiceOptions:
    """Where the service keeps its files, how it talks, and how runs go."""

    record_dir: Path = Path("runs")
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)
    run: RunSettings = dataclasses.field(default_factory=RunSettings)
    calibration_file: Path | None = None
    run_index: Path | None = None  # default: record_dir / "runs.sqlite" (keeps a reserve)
    #: A run needs this much free space in ``record_dir`` to start, and holds when less is
    #: left while it runs, MiB.
    min_free_mb: float = 256.0
    storage_period_s: float = 2.0  # how often the free space is looked at during a run
    state_period_s: float = 1.0
    preview_period_s: float = 2.0
    health_period_s: float = 0.5
    stage_poll_s: float = 2.0  # during the moves: is the stage still there, and still?
    stage_tolerance_um: float = 2.0
    abort_wait_s: float = 120.0  # an abort waits this long for a step that cannot stop at once
    handle_signals: bool = True
    #: the simulated rig on simulated time: serve on a LockstepLoop (:func:`serve_lockstep`)
    lockstep: bool = False


class RigService:
    """One rig, its state machine, its bus, and the run in progress (if any)."""

    def __init__(self, config: RigConfig, options: ServiceOptions = ServiceOptions(), world=None):
        self.config = config
        self.options = options
        self.world = world
        self.machine = StateMachine()
        self.rig: Rig | None = None
        self.bus: Bus | None = None
        self.calibration: Calibration | None = None
        self.run: RunEngine | None = None
        self.run_settings = options.run
        self.reports: list[dict] = []
        self._work: anyio.abc.TaskGroup | None = None
        self.index: RunIndex | None = None  # opened by serve()
        self._storage_pending: str | None = None  # a storage fault waiting for a run to hold
        self._space_low = False  # latched until the free space is back above the floor
        self._reserve_said = False  # the run index's reserve use was reported
        self._clock: LoopClock | None = None  # the lockstep rig's simulated time (serve())
        if options.calibration_file is not None and options.calibration_file.exists():
            self.calibration = Calibration.load(options.calibration_file)

    # ------------------------------------------------------------------ main
    async def serve(self, ready: Any = None) -> None:
        """Open the rig and the bus, run the supervised tasks until told to stop."""
        import asyncio

        from oetdm.daemon.run_index import RunIndex
        from oetdm.pipeline.planning import warm_up

        warm_up()  # the planning kernels compile here, before ready, never in a plan's time limit
        self._loop = asyncio.get_running_loop()
        config = self._config_for_clock()
        self.options.record_dir.mkdir(parents=True, exist_ok=True)
        self.index = RunIndex(self.options.run_index or self.options.record_dir / "runs.sqlite")
        for lost in self.index.recover():
            log.warning("run interrupted by a previous stop", run_id=lost.run_id)
        rig = open_rig(config, self.world)
        self.rig = rig
        physics: RealTimeWorld | LockstepWorld | None = None
        if rig.world is not None and self._clock is not None:
            physics = start_lockstep_world(rig.world, rig.world_lock, self._clock.now)
        elif rig.world is not None:
            physics = start_world(rig.world, rig.world_lock)
        try:
            async with rig, Bus(self.options.bus, state=self.machine) as bus:
                self.bus = bus
                self._register(bus)
                sup = Supervisor(
                    RestartPolicy(),
                    handle_signals=self.options.handle_signals,
                    on_failure=self._task_failed,
                    clock=self.now,
                )
                sup.add("bus", self._bus_task, critical=True, heartbeat_timeout_s=10.0)
                sup.add("state", self._state_task, critical=True, heartbeat_timeout_s=10.0)
                sup.add("health", self._health_task, critical=True, heartbeat_timeout_s=10.0)
                sup.add("preview", self._preview_task)
                sup.add("storage", self._storage_task, critical=True, heartbeat_timeout_s=30.0)
                sup.add("work", self._work_task, critical=True, heartbeat_timeout_s=3600.0)
                sup.add_cleanup(self._hold_traps, "hold traps")
                self.supervisor = sup
                freeze_startup_objects()  # full collections no longer stall the ticks
                if ready is not None:
                    ready(self)
                await sup.run()
        finally:
            if physics is not None:
                physics.stop()
            self.index.close()

    def _config_for_clock(self) -> RigConfig:
        """The rig config to open; on the lockstep rig, the clock set up too: the state,
        the runs and the supervisor read simulated time, the projector hands its images
        straight to the world (a window draws at wall-clock moments), and the loop keeps
        the wall clock's pace except while a run works by itself (:attr:`working`)."""
        if not self.options.lockstep:
            return self.config
        if not (self.config.sim and on_lockstep_loop()):
            raise RuntimeError("a lockstep service runs the simulated rig on a LockstepLoop (serve_lockstep)")
        self._clock = LoopClock().bind()
        self.machine.use_clock(self._clock.now)
        loop = self._loop
        assert isinstance(loop, LockstepLoop)
        loop.pace(lambda: not self.working)
        return dataclasses.replace(self.config, rig=dataclasses.replace(self.config.rig, gl="none"))

    @property
    def working(self) -> bool:
        """Whether a run is under way by itself: calibrating, detecting, planning, running
        or winding down after an abort, not idle, paused or holding for an operator."""
        run = self.run
        waiting = (State.IDLE, State.PAUSED, State.HOLDING)
        return run is not None and not run.finished.is_set() and self.machine.state not in waiting

    def now(self) -> float:
        """The service's time, s: monotonic, or the lockstep rig's simulated time."""
        return self._clock.now() if self._clock is not None else time.monotonic()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop the service from any thread (as SIGTERM would)."""
        sup = getattr(self, "supervisor", None)
        if sup is not None:
            self._loop.call_soon_threadsafe(sup.stop, reason)

    def _task_failed(self, name: str, exc: BaseException) -> None:
        log.error("task failed", task=name, error=f"{type(exc).__name__}: {exc}")
        self.machine_event("task_failed", task=name, error=str(exc))

    def machine_event(self, kind: str, **info) -> None:
        if self.bus is not None:
            self.bus.publish_event({"kind": kind, "time_s": self.now(), **info})

    # ----------------------------------------------------------------- tasks
    async def _bus_task(self, handle: TaskHandle) -> None:
        assert self.bus is not None
        async with anyio.create_task_group() as tg:
            await tg.start(self.bus.serve)
            while True:
                handle.beat()
                await anyio.sleep(1.0)

    async def _state_task(self, handle: TaskHandle) -> None:
        """Publish the whole state at a steady rate (changes are published at once)."""
        while True:
            handle.beat()
            if self.bus is not None:
                self.bus.publish_state(self.machine.snapshot)
            await anyio.sleep(self.options.state_period_s)

    async def _health_task(self, handle: TaskHandle) -> None:
        """A device that fails during a run puts the rig on hold, traps where they are.

        The run uses the stage only when it looks, so during the moves the stage is asked
        where it is every ``stage_poll_s``: a stage that stops answering, or that moved
        (someone touched the joystick: the camera no longer sees where the plan thinks),
        holds the rig too."""
        assert self.rig is not None
        last_poll = 0.0
        while True:
            handle.beat()
            busy = self.machine.state in (State.RUNNING, State.PAUSED)
            moving = busy and self.run is not None and self.run.moving
            moved = None
            if moving and self.now() - last_poll >= self.options.stage_poll_s:
                last_poll = self.now()
                moved = await self._stage_moved()
            bad = {name: h for name, h in self.rig.health().items() if not h.connected}
            if (bad or moved) and moving and self.machine.state is not State.HOLDING:
                assert self.run is not None and self.run.scheduler is not None  # a moving run has its scheduler
                self.run.scheduler.pause()
                if bad:
                    reason = "; ".join(f"{n}: {h.last_error or 'disconnected'}" for n, h in bad.items())
                    self.machine.fault(reason, next(iter(bad)))
                elif moved is not None:  # not bad: the stage moved
                    self.machine.fault(moved, "stage")
            await anyio.sleep(self.options.health_period_s)

    async def _stage_moved(self) -> str | None:
        """Why the stage is not where the run's camera model put it, or None. A stage that
        does not answer is left to its health (the driver records the error)."""
        assert self.rig is not None and self.run is not None
        cam = self.run.camera_model
        try:
            x, y = await self.rig.stage.position_um()
        except Exception:
            return None
        if cam is None:
            return None
        d = math.dist((x, y), cam.stage_offset_um)
        if d <= self.options.stage_tolerance_um:
            return None
        return (
            f"stage: moved {d:.1f} µm during the run (now at ({x:.1f}, {y:.1f}) µm); the camera no "
            f"longer sees where the plan thinks, so the rig holds"
        )

    async def _preview_task(self, handle: TaskHandle) -> None:
        """Binned 8-bit previews at a low rate while the camera is not needed by a run.
        While the camera is away there are none (its health says why): a failed snap is
        not this task failing, which would count towards the supervisor giving up."""
        assert self.rig is not None and self.bus is not None
        away = False
        while True:
            handle.beat()
            if self.machine.state in (State.IDLE, State.HOLDING):
                try:
                    frame = (await self.rig.camera.snap()).image
                except DeviceError as exc:
                    if not away:
                        log.warning("previews paused: the camera is not answering", error=str(exc))
                    away = True
                else:
                    if away:
                        log.info("previews resumed")
                    away = False
                    self.bus.publish_frame(preview_u8(frame), self.now())
            await anyio.sleep(self.options.preview_period_s)

    async def _work_task(self, handle: TaskHandle) -> None:
        """Hosts the runs the commands start."""
        async with anyio.create_task_group() as tg:
            self._work = tg
            while True:
                handle.beat()
                await anyio.sleep(1.0)

    async def _hold_traps(self) -> None:
        """On shutdown: keep showing the last traps (the rig goes dark when the process ends)."""
        if self.run is not None and self.run.scheduler is not None:
            self.run.scheduler.pause()

    # -------------------------------------------------------------- commands
    def _register(self, bus: Bus) -> None:
        for verb in ("status", "detect", "calibrate", "swap", "harvest", "pause", "resume", "abort", "config"):
            bus.on(verb, getattr(self, f"cmd_{verb}"))

    def _start(self, fn, *args) -> None:
        if self._work is None:
            raise RuntimeError("the service is still starting")
        self._work.start_soon(fn, *args)

    async def cmd_status(self, _req) -> dict:
        assert self.rig is not None
        return {
            "state": self.machine.snapshot.to_json(),
            "health": {n: health_json(h) for n, h in self.rig.health().items()},
            "calibrated": self.calibration is not None,
            "last_run": self.reports[-1] if self.reports else None,
            "runs": [r.to_json() for r in self.index.runs()[-5:]] if self.index is not None else [],
        }

    async def cmd_detect(self, _req) -> dict:
        run = self._new_run()
        look = DetectRun(run)
        try:
            await run.run(look)
        finally:
            run.finished.set()
        if look.scenes is None:
            raise look.failure or RuntimeError("detect: nothing was seen")
        scene, sample = look.scenes
        return {"detections": scene.to_json(), "sample": sample.to_json(), "seconds": scene.extras["seconds"]}

    async def cmd_calibrate(self, _req) -> dict:
        self._check_space("calibrate")
        run = self._new_run()
        self._start(self._calibrate, run)
        return {"started": "calibration", "run_id": run.run_id}

    async def _calibrate(self, run: RunEngine) -> None:
        plan = CalibrateRun(run, save_to=self.options.calibration_file)
        try:
            await run.run(plan)
            if plan.calibration is not None:
                self.calibration = plan.calibration
        finally:
            run.finished.set()

    async def cmd_swap(self, req) -> dict:
        self._check_space("swap")
        settings = self.run_settings
        if req.speed_um_s is not None:
            settings = dataclasses.replace(settings, speed_um_s=float(req.speed_um_s))
        run = self._new_run(settings)
        self._start(self._execute, run, SwapRun(run), "swap")
        return {"started": "swap", "run_id": run.run_id}

    async def cmd_harvest(self, req) -> dict:
        self._check_space("harvest")
        settings = self.run_settings
        if req.speed_um_s is not None:
            settings = dataclasses.replace(settings, speed_um_s=float(req.speed_um_s))
        run = self._new_run(settings)
        harvest = HarvestRun(
            run,
            list(req.depots),
            None if req.targets is None else list(req.targets),
            near_um=None if req.near is None else list(req.near),
            capacity=self.config.harvest.capacity if req.capacity is None else req.capacity,
        )
        self._start(self._execute, run, harvest, "harvest")
        return {"started": "harvest", "run_id": run.run_id}

    async def _execute(self, run: RunEngine, plan: Plan, kind: str) -> None:
        """Run a task (swap or harvest) with its recording and its run-index entry. Whatever
        goes wrong outside the run itself (the recording cannot be opened: a full disk, a
        missing directory) holds the rig with the reason; it is never the work task's
        failure, which would count towards the supervisor giving up."""
        try:
            await self._execute_recorded(run, plan, kind)
        except Exception as exc:
            log.exception("task could not be carried out", kind=kind, run_id=run.run_id)
            self.machine.fault(f"{kind}: {type(exc).__name__}: {exc}", "run")
        finally:
            run.finished.set()

    async def _execute_recorded(self, run: RunEngine, plan: Plan, kind: str) -> None:
        from oetdm.daemon.run_index import config_digest

        path = self.options.record_dir / f"run_{run.run_id}.rrd"
        source = Path(self.config.source)
        assert self.index is not None  # serve() opened it before any task runs
        self.index.begin(
            run.run_id,
            {
                "kind": kind,
                "recording": str(path),
                "rig": self.config.rig.name,
                "seed": self.config.rig.seed,
                "config_digest": config_digest(source) if source.is_file() else self.config.source,
            },
        )
        try:
            # the recording's timeline is the state's clock (simulated time on the lockstep rig)
            recorder = Recorder(path, run_id=run.run_id, on_fault=self._recording_failed, clock=self.now)
        except Exception as exc:  # nothing has moved: the run is over before it began
            self._index_finish(run.run_id, Outcome.FAILED, error=f"the recording could not be opened: {exc}")
            raise
        run.recorder = recorder
        remove = machine_to_recording(self.machine, recorder)
        try:
            recorder.set_metadata(
                {
                    "rig": self.config.rig.name,
                    "sim": self.config.sim,
                    "speed_um_s": run.settings.speed_um_s,
                    "closed_loop": run.settings.closed_loop,
                }
            )
            report = await run.run(plan)
            if run.calibration is not None:
                self.calibration = run.calibration
            self.reports.append(
                {
                    "run_id": report.run_id,
                    "kind": kind,
                    "ok": report.ok,
                    "error": report.error,
                    "durations_s": report.durations_s,
                    "rounds": report.rounds,
                    "trips": report.trips,
                    "delivered": len(report.detected_final),
                    "skipped": report.skipped,
                    "undelivered": report.undelivered_detail,
                    "recollects": report.recollects,
                }
            )
            self._index_finish(
                run.run_id,
                report.outcome,
                error=report.error,
                durations_s=report.durations_s,
                delivered=len(report.detected_final),
                **recording_extra(recorder),
            )
        except BaseException:
            self._index_finish(run.run_id, Outcome.ERROR, **recording_extra(recorder))
            raise
        finally:
            remove()
            recorder.close()
            trim_heap()  # the run's freed camera frames back to the system (daemon/heap.py)

    # -------------------------------------------------------------- storage
    def free_mb(self) -> float | None:
        """Free space where the recordings go, MiB (None: the folder is not there)."""
        try:
            return shutil.disk_usage(self.options.record_dir).free / 2**20
        except OSError:
            return None

    def _check_space(self, verb: str) -> None:
        """Refuse to start a run that would fill the disk (nothing is changed)."""
        free, floor = self.free_mb(), self.options.min_free_mb
        if free is not None and free < floor:
            raise CommandRefused(
                f"{verb}: only {free:.0f} MiB free in {self.options.record_dir} "
                f"(a run needs {floor:g} MiB): free some space or record elsewhere"
            )

    def _recording_failed(self, reason: str) -> None:
        """The recorder's worker thread: the recording stopped (a full disk)."""
        self._loop.call_soon_threadsafe(self._storage_fault, reason)

    def _storage_fault(self, reason: str) -> None:
        """A write that failed, or free space below the floor: the rig holds with the reason
        (traps where they are) now if the robots move or nothing runs, else as soon as they
        do (the storage task looks again). ``resume`` lets the run go on unrecorded."""
        self._storage_pending = reason
        self._apply_storage_fault()

    def _apply_storage_fault(self) -> None:
        reason = self._storage_pending
        if reason is None:
            return
        state, run = self.machine.state, self.run
        in_run = run is not None and run.moving and not run.finished.is_set()
        if in_run and state in (State.RUNNING, State.PAUSED) and run is not None and run.scheduler is not None:
            run.scheduler.pause()
        elif state is not State.IDLE and not (state is State.HOLDING and not in_run):
            # detecting, planning, calibrating, aborting, or a run's own hold (a robot being
            # caught again goes on by itself): hold once the robots move again
            return
        self._storage_pending = None
        self.machine.fault(reason, "storage")

    def _index_finish(self, run_id: str, outcome: Outcome, **extra: Any) -> None:
        """The end of a run into the index; a write that fails is a storage fault, never
        the run's or the service's failure."""
        assert self.index is not None
        try:
            self.index.finish(run_id, outcome, **extra)
        except (sqlite3.Error, OSError) as exc:
            reason = f"run index: the end of run {run_id} ({outcome.value}) was not recorded: {exc}"
            log.error("run index write failed", run_id=run_id, outcome=outcome.value, error=str(exc))
            self._storage_fault(reason)
            return
        if self.index.reserve_used and not self._reserve_said:
            self._reserve_said = True
            log.warning("run index: the disk is full; its reserve was used", path=str(self.index.path))
            self.machine_event("storage", detail="the disk is full: the run index used its reserve")

    async def _storage_task(self, handle: TaskHandle) -> None:
        """During a run, watch the free space where the recordings go (floor
        ``min_free_mb``); apply a storage fault that waited for the run to hold."""
        while True:
            handle.beat()
            self._apply_storage_fault()
            active = self.machine.state not in (State.IDLE, State.HOLDING)
            free, floor = self.free_mb(), self.options.min_free_mb
            if free is not None and free >= floor:
                self._space_low = False
            elif free is not None and active and not self._space_low:
                self._space_low = True
                log.error("free space below the floor", free_mb=round(free, 1), floor_mb=floor)
                self._storage_fault(
                    f"storage: {free:.0f} MiB free in {self.options.record_dir}, below "
                    f"the floor of {floor:g} MiB; the recording would fill the disk"
                )
            await anyio.sleep(self.options.storage_period_s)

    async def cmd_pause(self, _req) -> dict:
        sched = self._scheduler()
        sched.pause()
        self.machine.transition(State.PAUSED, "pause command")
        return {}

    async def cmd_resume(self, _req) -> dict:
        sched = self._scheduler()
        if self.machine.state is State.HOLDING:
            assert self.rig is not None
            bad = [n for n, h in self.rig.health().items() if not h.connected]
            if bad:
                raise CommandRefused(f"resume: still faulty: {', '.join(bad)}")
            moved = await self._stage_moved()
            if moved is not None:
                raise CommandRefused(f"resume: {moved}; move it back or abort")
        assert self.run is not None and sched is self.run.scheduler
        self.run.resume_by_operator()
        return {}

    async def cmd_abort(self, req) -> dict:
        if self.run is not None:
            self.run.abort()
        self.machine.transition(State.ABORTING, req.reason or "abort command")
        self._start(self._finish_abort)
        return {}

    async def _finish_abort(self) -> None:
        """Hold the traps briefly, switch the light off, and wait for the run's task to end
        (detection and planning stop only when they return) before the rig is idle: until
        then the state stays ``aborting`` and no new task can start beside the old one."""
        run = self.run
        if run is not None and run.scheduler is not None:
            try:
                await run.scheduler.hold(0.5)
                await run.scheduler.blank()  # through the run: the dark frame is recorded too
            except DeviceError as exc:  # a projector that is gone shows no light either
                log.warning("abort: the projector did not take the dark frame", error=str(exc))
        else:  # calibrating or looking: take the dots off the sample
            await self._dark()
        if run is not None:
            with anyio.move_on_after(self.options.abort_wait_s) as waited:
                await run.finished.wait()
            if waited.cancelled_caught:
                log.error("aborted run still busy", run_id=run.run_id, waited_s=self.options.abort_wait_s)
                self.machine.transition(
                    State.IDLE, f"aborted; the run's last step had not returned after {self.options.abort_wait_s:g} s"
                )
                return
            if run.scheduler is not None:  # the run's last tick may have shown
                await self._dark()
        if self.machine.state is State.ABORTING:
            self.machine.transition(State.IDLE, "aborted")

    async def _dark(self) -> None:
        """Switch every trap off; a projector that is gone shows no light either."""
        if self.rig is None:
            return
        try:
            await self.rig.projector.show(np.zeros(self.rig.projector.shape, np.uint8))
        except DeviceError as exc:
            log.warning("abort: the projector did not take the dark frame", error=str(exc))

    async def cmd_config(self, req) -> dict:
        changes = dict(req.set)
        settable = {"speed_um_s", "closed_loop", "preview_hz"}
        refused = sorted(set(changes) - settable)
        if refused:  # validated by the bus, but not served here: change nothing
            raise ValueError(f"config: {', '.join(refused)} cannot be set on this daemon yet")
        if changes.get("speed_um_s", 0.0) > self.run_settings.max_speed_um_s:
            raise ValueError(f"config: speed_um_s above the maximum {self.run_settings.max_speed_um_s:g} µm/s")
        if "preview_hz" in changes:
            hz = changes.pop("preview_hz")
            self.options.preview_period_s = 1.0 / hz if hz > 0 else 3600.0
        if changes:
            self.run_settings = dataclasses.replace(self.run_settings, **changes)
        return {
            "config": {
                "speed_um_s": self.run_settings.speed_um_s,
                "max_speed_um_s": self.run_settings.max_speed_um_s,
                "closed_loop": self.run_settings.closed_loop,
                "preview_hz": 1.0 / self.options.preview_period_s,
            }
        }

    def _new_run(self, settings: RunSettings | None = None) -> RunEngine:
        assert self.rig is not None
        settings = settings or self.run_settings
        if self._clock is not None:
            settings = settings.for_lockstep()
        self.run = RunEngine(self.rig, self.machine, settings, calibration=self.calibration, clock=self._clock)
        return self.run

    def _scheduler(self):
        if self.run is None or self.run.scheduler is None or not self.run.moving:
            raise CommandRefused(f"{self.machine.state.value}: no run is moving robots")
        return self.run.scheduler


def recording_extra(recorder: Recorder) -> dict[str, Any]:
    """What the run index says of a run's recording: whole, or where it stopped."""
    if recorder.failed is None:
        return {"recording_complete": True}
    return {"recording_complete": False, "recording_error": recorder.failed, "records_lost": recorder.stats.lost}


def health_json(h) -> dict:
    """A device's health as plain JSON."""
    return {
        "kind": h.kind,
        "connected": h.connected,
        "ok": h.ok,
        "simulated": h.simulated,
        "last_error": h.last_error,
        "last_error_t": h.last_error_t,
        "last_ok_t": h.last_ok_t,
        "counters": dict(h.counters),
        "notice": h.notice,
    }


def preview_u8(frame: np.ndarray, binning: int = 4) -> np.ndarray:
    """A binned, contrast-stretched 8-bit preview of a camera frame."""
    h, w = frame.shape[:2]
    small = cv2.resize(frame.astype(np.float32), (w // binning, h // binning), interpolation=cv2.INTER_AREA)
    lo, hi = np.percentile(small, (0.5, 99.5))
    return np.clip((small - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)


def serve_lockstep(service: RigService, ready: Any = None) -> None:
    """Serve ``service`` (``ServiceOptions.lockstep``) on a lockstep loop until it stops."""
    run_lockstep(service.serve, ready)
