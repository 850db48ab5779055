"""The run engine: what every task on the rig shares, whatever it does.

:class:`RunEngine` owns one run: its id, the state machine's transitions, the checkpoints
an operator's abort reaches (one flag, one :class:`~oetdm.daemon.outcomes.Aborted`), pause /
resume through the pattern scheduler, the device I/O (projector, camera, stage), the
recorder and the run log (:mod:`oetdm.daemon.run_log`), from which :meth:`RunEngine.run`
builds the report once, when the run ends. What the run *does* is a plan (:class:`Plan`): the swap
(:mod:`oetdm.daemon.run`), the harvest (:mod:`oetdm.daemon.harvest_run`), or any new one;
``RunEngine.run(plan)`` calibrates, looks, starts the scheduler, hands the scene to the
plan, takes the closing look and ends the run, held or idle, in one place.

The engine talks only to the rig's devices through their protocols, so it is the same code
on the simulated rig and on hardware. A device fault or a lost robot puts the rig on hold
with every trap where it is.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol, TypeVar

import anyio
import numpy as np
import structlog
from oetdm.daemon.clock import Clock, WallClock
from oetdm.daemon.outcomes import Aborted, DoubtfulScene
from oetdm.daemon.run_log import Calibrated, ClosingLook, Ended, Looked, RunLog, RunReport, build_report
from oetdm.daemon.scheduler import PatternScheduler, RobotLost
from oetdm.daemon.state import State, StateMachine, TransitionError
from oetdm.devices.errors import DeviceError
from oetdm.devices.rig import Rig
from oetdm.pipeline.calibration import Calibration, CalibrationParams, run_calibration
from oetdm.pipeline.detect import DetectionParams, detect
from oetdm.pipeline.detect_checks import scene_problems
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.mission import MissionError, SwapTask
from oetdm.pipeline.occupancy import occupancy_from_mask
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.planning import warm_up
from oetdm.pipeline.scene import OccupancyGrid, Scene
from oetdm.pipeline.shapes import CogwheelShape

log = structlog.get_logger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class RunSettings:
    """What a run needs to know beyond its devices (µm, µm/s, s)."""

    speed_um_s: float = 65.0
    carry_light: int = 255  # the robots' light in transport, 1-255 (MissionSettings.carry_sprite_value)
    max_speed_um_s: float = 1100.0
    closed_loop: bool = True
    rate_hz: float = 60.0
    pixel_size_um: float = 1.61
    occupancy_resolution_um: float = 5.0
    robot_shape: CogwheelShape = field(default_factory=CogwheelShape)
    target_radius_um: float = 5.0
    settle_s: float = 1.0  # robots settle into their first traps
    tracking_hz: float = 8.0
    max_calibration_rms_px: float = 1.0
    working_margin_um: float = 10.0
    delivered_within_um: float = 20.0  # a target seen this near its goal at the end is delivered
    watch_cargo: bool = True  # closed loop: every tracking frame checks the carried targets
    #: a swap keeps every target it does not move in an annulus through all its stages, as
    #: a harvest does: a bystander that drifted towards a passing robot was drawn into its
    #: chamber and carried off (unseen seed 462, 675 µm)
    cage_bystanders: bool = True
    #: the run clock waits for the projector to show each moving image (a projector that
    #: falls behind slows the traps rather than making them jump)
    pace_by_projector: bool = True
    #: times one target is collected again; lost once more, it is given up (caged where it
    #: lies, its robot left out) and the others go on
    max_recollects: int = 3
    max_refinds: int = 3  # times one robot is caught again after it was lost before the run gives up
    #: a robot detected with a lower score (in [0, 1]) is a guess: the run holds before planning
    min_robot_score: float = 0.4
    tick_thread: bool = True  # ticks on a dedicated thread (tests/bench/bench_scheduler.py)
    tick_priority: int | None = 10  # SCHED_FIFO for that thread, best effort (Linux)
    #: an unattended run (the demo, a benchmark) goes on by itself once the camera answers
    #: again after a camera fault; with an operator (the service) the hold waits for ``resume``
    resume_when_camera_back: bool = False
    #: simulated time (s) a detection, a tracking frame and a plan take on a simulated
    #: clock (:class:`~oetdm.daemon.clock.LoopClock` on a lockstep loop), where computing
    #: takes none by itself: the run waits that long, the traps held, before it uses the
    #: result, so the sample moves on meanwhile as it would while the CPU works. Unused on
    #: the wall clock (the real time passes by itself).
    charge_detect_s: float = 0.3
    charge_track_s: float = 0.05
    charge_plan_s: float = 1.0
    #: the planner's wall-clock guard (s; None: the mission planner's default); a lockstep
    #: run raises it so that only the planner's work budgets bound a plan (deterministic)
    plan_time_limit_s: float | None = None

    def for_lockstep(self) -> RunSettings:
        """These settings on the lockstep rig: ticks on the event loop (whose time is the
        simulated one), and no wall-clock guard on planning (its work budgets bound it,
        the same on any machine)."""
        return replace(self, tick_thread=False, tick_priority=None, plan_time_limit_s=1e6)


@dataclass(frozen=True)
class Look:
    """What the engine's first look of a run gives a plan that moves robots: ``scene`` in
    camera px, ``sample`` the same in µm, ``occupancy`` its grid, ``painter`` the
    calibrated pattern painter."""

    scene: Scene
    sample: Scene
    occupancy: OccupancyGrid
    painter: PatternPainter


class Plan(Protocol):
    """What a kind of task is to the engine: a sequence of steps (``work``) over the
    engine's own (:meth:`RunEngine.calibrate`, :meth:`RunEngine.look_to_move`,
    :meth:`RunEngine.closing_look`, ...) and pure ``pipeline`` calls, and the tasks it
    carries out. A plan holds its own state, built at construction; the engine owns
    transitions, checkpoints, devices and how the run ends."""

    @property
    def tasks(self) -> list[SwapTask]:
        """The tasks (robot, target, pick, drop) the plan carries out, as they stand now;
        the report's ``tasks`` when the run ends."""
        ...

    async def work(self) -> None:
        """The plan's steps, in order."""


class RunEngine:
    """One run on a rig: transitions, checkpoints, pause / resume / abort, devices, the
    recorder and the report; :meth:`run` carries out a :class:`Plan`."""

    def __init__(
        self,
        rig: Rig,
        machine: StateMachine,
        settings: RunSettings = RunSettings(),
        recorder=None,
        calibration: Calibration | None = None,
        clock: Clock | None = None,
    ):
        self.rig = rig
        #: what the run's ticks and waits are timed by: the wall clock, or the simulated
        #: time of a lockstep run (:class:`~oetdm.daemon.clock.LoopClock`)
        self.clock: Clock = clock if clock is not None else WallClock()
        self.machine = machine
        self.settings = settings
        self.recorder = recorder
        self.calibration = calibration
        self.run_id = uuid.uuid4().hex[:12]
        #: what the run's steps did, booked as they return; :meth:`run` builds the report from it
        self.log = RunLog()
        self.report: RunReport | None = None  # set once, when :meth:`run` ends
        self.scheduler: PatternScheduler | None = None
        self.camera_model: CameraModel | None = None
        self.occupancy: OccupancyGrid | None = None  # the first detection's map (debris stays put)
        self.aborted = False
        self.moving = False  # True once robots follow traps (pause, resume and holds apply)
        # True while a lost robot or target is caught again: the recovery, not an
        # operator's resume, lets the traps move again
        self.recovering = False
        self.finished = anyio.Event()  # set by whoever runs this task, once it has returned

    def abort(self) -> None:
        """Stop as soon as the current step allows: calibration between two frames,
        detection and planning when they return, the moves at the next tick."""
        self.aborted = True
        if self.scheduler is not None:
            self.scheduler.abort()

    def resume_by_operator(self, reason: str = "resume command") -> None:
        """An operator's ``resume``: the rig is running again; the traps move on at once
        unless a recovery is still looking and re-planning (it lets them go when its plan
        is ready)."""
        self.machine.transition(State.RUNNING, reason)
        if self.scheduler is not None and not self.recovering:
            self.scheduler.resume()

    def resume_if_unattended(self) -> None:
        """After a camera hold, with ``resume_when_camera_back``: go on as an operator would."""
        fault = self.machine.snapshot.last_fault
        if (
            self.settings.resume_when_camera_back
            and self.machine.state is State.HOLDING
            and fault is not None
            and fault.source == "camera"
        ):
            log.info("camera answers again: the unattended run goes on")
            self.resume_by_operator("camera back (unattended run)")

    def check_abort(self, during: str) -> None:
        """A checkpoint: raise :class:`Aborted` (``during`` says where) once an operator aborted."""
        if self.aborted:
            raise Aborted(during)

    # ---------------------------------------------------------------- devices
    async def show_presented(self, image: np.ndarray) -> None:
        """Show ``image`` on the projector and wait until it is on screen (at most 2 s)."""
        seq = await self.rig.projector.show(image)
        await self.rig.projector.wait_presented(seq, timeout_s=2.0)

    async def snap(self) -> np.ndarray:
        """One camera frame."""
        return (await self.rig.camera.snap()).image

    async def camera(self, frame: np.ndarray) -> CameraModel:
        """The camera model for ``frame`` where the stage stands now."""
        x, y = await self.rig.stage.position_um()
        return CameraModel(self.settings.pixel_size_um, (x, y), tuple(frame.shape[:2]))

    async def compute(self, fn: Callable[[], T], charge_s: float) -> T:
        """``fn()`` on a worker thread. On a simulated clock, ``charge_s`` (s) of simulated
        time then pass before the result is used, as the real computation's time would
        (whatever the traps showed meanwhile stays lit)."""
        out = await anyio.to_thread.run_sync(fn)
        if charge_s > 0 and getattr(self.clock, "simulated", False):
            await self.clock.sleep(charge_s)
        return out

    # ------------------------------------------------------------------ steps

    async def calibrate(self) -> Calibration:
        """Project the dot sequence, fit camera <-> DMD, refuse a poor fit."""
        self.machine.transition(State.CALIBRATING, "calibration", run_id=self.run_id)
        shape = self.rig.projector.shape

        def show(img: np.ndarray) -> None:
            self.check_abort("calibration")
            anyio.from_thread.run(self.show_presented, img)

        def grab() -> np.ndarray:
            self.check_abort("calibration")
            return anyio.from_thread.run(self.snap)

        cal = await anyio.to_thread.run_sync(run_calibration, show, grab, shape, CalibrationParams())
        if cal.rms_px > self.settings.max_calibration_rms_px:
            raise MissionError(
                f"calibration residual {cal.rms_px:.2f} DMD px RMS is above {self.settings.max_calibration_rms_px} px"
            )
        self.log.add(Calibrated(float(cal.rms_px)))
        log.info("calibrated", rms_px=cal.rms_px, max_px=cal.max_px)
        return cal

    @property
    def detection_params(self) -> DetectionParams:
        """The detector's parameters: the rig config's ``[detection]`` section, else defaults."""
        return self.rig.config.detection.params

    def check_scene(self, scene: Scene) -> None:
        """Refuse to plan on a guess (:class:`DoubtfulScene`): fewer robots than the rig
        config's ``detection.expected_robots``, or a robot below ``min_robot_score``."""
        problems = scene_problems(scene, self.rig.config.detection.expected_robots, self.settings.min_robot_score)
        if problems:
            raise DoubtfulScene(problems)

    async def detect(self) -> tuple[Scene, Scene, OccupancyGrid]:
        """One frame: robots, targets, debris (camera px), the same in the sample frame,
        and the occupancy grid for the planner."""
        if self.machine.state is not State.DETECTING:
            self.machine.transition(State.DETECTING, "detection")
        # unlit: the last run's hold may still be on (detection is tuned on unlit frames)
        await self.show_presented(np.zeros(self.rig.projector.shape, np.uint8))
        frame = await self.snap()
        params = self.detection_params
        scene = await self.compute(lambda: detect(frame, params, keep_masks=True), self.settings.charge_detect_s)
        self.log.add(Looked(float(scene.extras["seconds"])))
        scene = scene.with_(
            robots=tuple(replace(r, id=i) for i, r in enumerate(scene.robots)),
            targets=tuple(replace(t, id=i) for i, t in enumerate(scene.targets)),
        )
        cam = await self.camera(frame)
        self.camera_model = cam
        occ = occupancy_from_mask(scene.extras["debris_mask"], cam, self.settings.occupancy_resolution_um)
        sample = cam.scene_to_sample(scene)
        if self.recorder is not None:
            self.recorder.log_frame(frame, full=True)
            self.recorder.log_detections(scene)
        log.info(
            "detected",
            robots=len(scene.robots),
            targets=len(scene.targets),
            debris=len(scene.debris),
            seconds=scene.extras["seconds"],
        )
        return scene, sample, occ

    async def detect_again(self, dark: bool = True) -> tuple[Scene, Scene, OccupancyGrid]:
        """Detection during a run: the camera model and state stay as they are. With
        ``dark`` the projector goes dark for the one frame (robot detection is tuned on
        unlit frames; an untrapped robot stays where it is), then the traps come back."""
        while True:
            if dark and self.scheduler is not None:
                await self.show_presented(np.zeros(self.rig.projector.shape, np.uint8))
            try:
                frame = await self.snap()
                break
            except DeviceError as exc:
                if self.scheduler is None:
                    raise
                fault = exc
            finally:
                if dark and self.scheduler is not None:
                    await self.show(self.scheduler.painter.paint(self.scheduler.last_poses, self.scheduler.last_annuli))
            # a camera fault while the rig looks (a recovery): the traps are back on, the
            # rig holds until the camera answers and an operator resumes, then looks again
            await self.hold_for_camera(fault)
            await self.operator_resumed("a camera fault")
            self.scheduler.pause()  # the look and the re-plan still to come hold the traps
        params = self.detection_params
        scene = await self.compute(lambda: detect(frame, params, keep_masks=True), self.settings.charge_detect_s)
        scene = scene.with_(robots=tuple(replace(r, id=i) for i, r in enumerate(scene.robots)))
        assert self.camera_model is not None  # a run looks again only after detect()
        occ = occupancy_from_mask(scene.extras["debris_mask"], self.camera_model, self.settings.occupancy_resolution_um)
        if self.recorder is not None:
            self.recorder.log_detections(scene)
        return scene, self.camera_model.scene_to_sample(scene), occ

    async def hold_for_camera(self, exc: Exception) -> None:
        """Freeze the traps and report; once the camera answers again, stay held until an
        operator resumes (the scheduler's clock resumes with the state machine), or, in an
        unattended run, go on at once (:meth:`_resume_if_unattended`)."""
        assert self.scheduler is not None
        self.scheduler.pause()
        self.machine.fault(f"camera: {exc}", "camera")  # while holding already: the last fault says so
        log.error("camera fault, holding", error=str(exc))
        while True:
            await self.clock.sleep(0.5)
            try:
                await self.snap()
                break
            except DeviceError:
                continue
        self.resume_if_unattended()

    async def operator_resumed(self, after: str) -> None:
        """Wait while the rig holds (an operator's ``resume`` ends it); an abort ends the run."""
        while self.machine.state is State.HOLDING:
            self.check_abort(f"the hold after {after}")
            await self.clock.sleep(0.1)
        self.check_abort(f"the hold after {after}")

    # -------------------------------------------------------------------- run

    def on_tick(self, stage: str, tau: float, poses) -> None:
        """Tick timing into the recording, ten times a second."""
        stats = self.scheduler.stats if self.scheduler is not None else None
        if self.recorder is None or stats is None or stats.ticks % 6:
            return
        self.recorder.log_timing("tick_render_ms", stats.render_s[-1] * 1e3)
        self.recorder.log_timing("tick_lateness_ms", stats.lateness_s[-1] * 1e3)
        self.recorder.log_timing("run_time_s", tau)

    async def show(self, image: np.ndarray) -> int | None:
        """Hand a tick's image to the projector; its pattern number. A projector fault (the
        window lost, the display unplugged) freezes every trap and holds the rig; the ticks
        keep offering the frozen image, which shows as soon as the window is back, and the
        run goes on after an operator's ``resume``."""
        try:
            seq = await self.rig.projector.show(image)
        except DeviceError as exc:
            self.projector_fault(exc)
            return None
        if self.recorder is not None:
            self.recorder.log_pattern(image)
        return seq

    def submit(self, image: np.ndarray) -> int | None:
        """:meth:`_show` for the ticker thread (``RunSettings.tick_thread``): a projector
        fault freezes the traps and holds the rig the same way."""
        try:
            seq = self.rig.projector.submit(image)
        except DeviceError as exc:
            self.projector_fault(exc)
            return None
        if self.recorder is not None:
            self.recorder.log_pattern(image)
        return seq

    def presented_seq(self) -> int:
        """The newest pattern the projector has on screen (its number)."""
        return self.rig.projector.timing().presented_seq

    def projector_fault(self, exc: DeviceError) -> None:
        """Freeze every trap and hold the rig, once; after an abort only freeze (the abort
        ends the run, with the light off or the window gone)."""
        if self.scheduler is not None:
            self.scheduler.pause()
        if self.aborted or self.machine.state in (State.HOLDING, State.ABORTING, State.IDLE):
            return
        log.error("projector fault, holding", error=str(exc))
        self.machine.fault(f"projector: {exc}", "projector")

    async def end_held(self, reason: str, aborted: bool = False) -> None:
        """End the run on ``reason``: after an operator's abort (``aborted``: the abort
        itself stopped it; else a step that failed as the abort came) the rig goes idle,
        otherwise it holds with the reason as its fault."""
        if aborted or self.aborted or self.machine.state in (State.ABORTING, State.IDLE):
            self.log.add(Ended(reason if aborted else f"aborted ({reason})", aborted=True))
            log.info("run ended by abort", reason=reason)
            if self.machine.state not in (State.ABORTING, State.IDLE):
                try:  # the abort finished while this step still ran: end where it left the rig
                    self.machine.transition(State.IDLE, "aborted")
                except TransitionError:
                    pass
            return
        self.log.add(Ended(reason))
        log.error("run holding", reason=reason)
        self.machine.fault(reason, "run")  # while holding already: the last fault says so

    # ------------------------------------------------------------ plan steps
    async def look_to_move(self) -> Look:
        """The first steps of a plan that moves robots: the planning kernels compiled,
        calibration (unless given), the first look, the traps' scheduler started."""
        s = self.settings
        # The planning kernels compile (tens of seconds in a fresh checkout) before the
        # scene is seen: compiled inside the first plan, the targets drifted away from
        # where they were detected while it ran.
        compiled_s = await anyio.to_thread.run_sync(warm_up)
        if compiled_s > 1.0:
            log.info("planning kernels ready", seconds=round(compiled_s, 1))
        if self.calibration is None:
            self.calibration = await self.calibrate()
            self.check_abort("calibration")
            self.machine.transition(State.DETECTING, "calibrated")
        else:
            self.machine.transition(State.DETECTING, "detection", run_id=self.run_id)
        scene, sample, occ = await self.detect()
        self.check_abort("detection")
        self.check_scene(scene)
        self.machine.transition(State.PLANNING, "detected")
        assert self.camera_model is not None  # detect() placed the camera
        painter = PatternPainter(
            self.rig.projector.shape,
            self.calibration.camera_to_dmd,
            self.camera_model,
            s.robot_shape,
            s.target_radius_um,
        )
        self.occupancy = occ
        self.scheduler = PatternScheduler(
            painter,
            self.show,
            s.rate_hz,
            s.max_speed_um_s,
            on_tick=self.on_tick,
            submit=self.submit if s.tick_thread else None,
            realtime_priority=s.tick_priority if s.tick_thread else None,
            presented=self.presented_seq if s.pace_by_projector else None,
            clock=self.clock,
        )
        if self.aborted:
            self.scheduler.abort()
        await self.cage_while_planning(sample)
        return Look(scene, sample, occ, painter)

    async def cage_while_planning(self, sample: Scene) -> None:
        """Hold what the first look saw where it saw it while the plan is made: every whole
        robot in its trap, every target in an annulus. Left dark, a robot draws the
        spheres near it in (one took a bystander into its chamber while a plan was made,
        and a target drifted 23 µm, 5 robots, seed 462 at load 17), and the first hold's
        annuli, lit where the targets had been, pushed them further off."""
        assert self.scheduler is not None
        poses = [(r.x, r.y, r.theta) for r in sample.robots if not r.cut_by_border]
        annuli = [(t.x, t.y) for t in sample.targets]
        self.scheduler.last_poses, self.scheduler.last_annuli = poses, annuli
        await self.show(self.scheduler.painter.paint(poses, annuli))

    async def closing_look(self, tasks: list[SwapTask]) -> Scene:
        """The last step of a plan that moved robots: look once more (sample µm), book
        where each task's target lies, and go idle; the plan scores what it shows."""
        assert self.scheduler is not None  # look_to_move() started it
        # The closing look is taken unlit, then the last traps come back on and stay
        # after the run: an annulus round every target where it was put, each robot in
        # its trap. Dark, the robots (backed out one run-in from their targets) drew
        # the targets back towards them, 12-19 µm within a minute on the simulated rig.
        self.machine.transition(State.DETECTING, "released")
        _, final_sample, _ = await self.detect_again(dark=True)
        if self.recorder is not None:  # what stays on the sample after the run
            self.recorder.log_pattern(
                self.scheduler.painter.paint(self.scheduler.last_poses, self.scheduler.last_annuli), force=True
            )
        self.log.add(ClosingLook(nearest_targets(final_sample, tasks)))
        self.machine.transition(State.IDLE, "run complete")
        return final_sample

    # -------------------------------------------------------------------- run
    async def run(self, plan: Plan) -> RunReport:
        """Carry out ``plan``'s steps; the report says how it went. Whatever ends the run
        early (an abort, a refused plan, a lost robot, a device fault) ends it here."""
        try:
            await plan.work()
        except Aborted as exc:
            await self.end_held(str(exc), aborted=True)
        except (MissionError, RobotLost) as exc:
            await self.end_held(str(exc))
        except Exception as exc:  # a device fault: hold, report, keep the daemon alive
            if not self.aborted:  # after an abort, a step refused by the machine is expected
                log.exception("run failed")
            await self.end_held(f"{type(exc).__name__}: {exc}")
        finally:
            self.report = build_report(
                self.run_id,
                self.log,
                plan.tasks,
                self.scheduler.stats.summary() if self.scheduler is not None else None,
                self.scheduler.max_lag_um if self.scheduler is not None else None,
            )
        return self.report


def nearest_targets(scene: Scene, tasks: list[SwapTask], within_um: float = 60.0) -> dict[int, tuple[float, float]]:
    """For each task, the detected target nearest its drop point (if close enough)."""
    out = {}
    pts = [(t.x, t.y) for t in scene.targets]
    for task in tasks:
        if not pts:
            break
        d = [math.dist(p, task.drop) for p in pts]
        i = int(np.argmin(d))
        if d[i] <= within_um:
            out[task.target] = pts[i]
    return out
