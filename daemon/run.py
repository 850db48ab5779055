"""One autonomous run on a rig: calibrate, detect, plan, then collect / transport / release.

The run talks only to the rig's devices (camera, projector, stage) through their
protocols, so it is the same code on the simulated rig and on hardware. Every step moves
the one state machine; a device fault or a lost robot puts the rig on hold with every
trap where it is.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import anyio
import numpy as np
import structlog
from oetdm.daemon.outcomes import Aborted, Outcome
from oetdm.daemon.scheduler import CargoLost, Governor, PatternScheduler, RobotLost
from oetdm.daemon.state import Fault, Stage, State, StateMachine, TransitionError
from oetdm.devices.errors import DeviceError
from oetdm.devices.rig import Rig
from oetdm.pipeline.calibration import Calibration, CalibrationParams, run_calibration
from oetdm.pipeline.cargo import CargoParams, CargoSeen, CargoWatch, chamber_spheres
from oetdm.pipeline.detect import DetectionParams, detect
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.mission import (
    MissionError,
    MissionSettings,
    StagePlan,
    SwapTask,
    blocked_with_targets,
    choose_swap,
    clear_step,
    plan_move_aside,
    plan_swap,
    reachable_targets,
    working_area_from_calibration,
)
from oetdm.pipeline.occupancy import occupancy_from_mask
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.planning import warm_up
from oetdm.pipeline.scene import OccupancyGrid, Scene
from oetdm.pipeline.shapes import CogwheelShape
from oetdm.pipeline.tracking import TrackingParams, track_robots
from oetdm.pipeline.trajectory import PoseTrack

log = structlog.get_logger(__name__)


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
    #: the run clock waits for the projector to show each moving image (a projector that
    #: falls behind slows the traps rather than making them jump)
    pace_by_projector: bool = True
    #: times one target is collected again; lost once more, it is given up (caged where it
    #: lies, its robot left out) and the others go on
    max_recollects: int = 3
    max_refinds: int = 3  # times one robot is caught again after it was lost before the run gives up
    tick_thread: bool = True  # ticks on a dedicated thread (tests/bench/bench_scheduler.py)
    tick_priority: int | None = 10  # SCHED_FIFO for that thread, best effort (Linux)
    #: an unattended run (the demo, a benchmark) goes on by itself once the camera answers
    #: again after a camera fault; with an operator (the service) the hold waits for ``resume``
    resume_when_camera_back: bool = False


@dataclass
class RunReport:
    """What a run did: tasks, timings (s) and, per target, where it ended (sample µm)."""

    run_id: str
    ok: bool
    error: str | None = None
    calibration_rms_px: float | None = None
    detect_s: float | None = None
    plan_s: float | None = None
    durations_s: dict[str, float] = field(default_factory=dict)
    tasks: list[SwapTask] = field(default_factory=list)
    #: target id -> where it lay when the run chose it (µm); a task's pick moves when the
    #: target is collected again, this does not
    first_picks: dict[int, tuple[float, float]] = field(default_factory=dict)
    detected_final: dict[int, tuple[float, float]] = field(default_factory=dict)
    scheduler: dict = field(default_factory=dict)
    max_lag_um: dict[int, float] = field(default_factory=dict)
    replans: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)  # targets left where they are, and why
    given_up: list[SwapTask] = field(default_factory=list)  # tasks taken out mid-run (in ``skipped`` too)
    undelivered: list[int] = field(default_factory=list)  # targets lost on the way, given up
    rounds: int = 0
    recollects: list[dict] = field(default_factory=list)  # a carried target lost and collected again
    #: each target not delivered: {"target", "robot", "goal", "seen_at" (µm or None), "error_um", "why"}
    undelivered_detail: list[dict] = field(default_factory=list)
    aborted: bool = False  # an operator's abort ended it

    @property
    def outcome(self) -> Outcome:
        """How the run ended (an abort, every target delivered, or not)."""
        return Outcome.ABORTED if self.aborted else Outcome.OK if self.ok else Outcome.FAILED


class SwapRun:
    """The seed paper's demonstration task on a rig, with closed-loop pacing by default."""

    #: Hold the targets that are not being moved in annuli through every stage.
    hold_others: bool = False

    def __init__(
        self,
        rig: Rig,
        machine: StateMachine,
        settings: RunSettings = RunSettings(),
        recorder=None,
        calibration: Calibration | None = None,
    ):
        self.rig = rig
        self.machine = machine
        self.settings = settings
        self.recorder = recorder
        self.calibration = calibration
        self.run_id = uuid.uuid4().hex[:12]
        self.report = RunReport(self.run_id, ok=False)
        self.scheduler: PatternScheduler | None = None
        self.camera_model: CameraModel | None = None
        self.occupancy: OccupancyGrid | None = None  # the first detection's map (debris stays put)
        self.aborted = False
        self.moving = False  # True once robots follow traps (pause, resume and holds apply)
        # True while a lost robot or target is caught again: the recovery, not an
        # operator's resume, lets the traps move again
        self.recovering = False
        self._stage: StagePlan | None = None  # the stage being run
        self._cargo = CargoWatch()
        self._lost_from: dict[int, str] = {}  # target -> why it left its robot (for the report)
        self._caged_where_left: list[tuple[float, float]] = []  # their targets left in the open
        self._traps_at_frame: dict[int, tuple[float, float]] = {}  # traps the last tracked frame saw
        # bumped whenever tracking restarts from a fresh detection; a frame tracked from
        # before (in flight across a recovery) is dropped rather than undo the restart
        self._track_epoch = 0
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

    def _resume_if_unattended(self) -> None:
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

    def _check_abort(self, during: str) -> None:
        if self.aborted:
            raise Aborted(during)

    # ---------------------------------------------------------------- devices
    async def _show_presented(self, image: np.ndarray) -> None:
        seq = await self.rig.projector.show(image)
        await self.rig.projector.wait_presented(seq, timeout_s=2.0)

    async def _snap(self) -> np.ndarray:
        return (await self.rig.camera.snap()).image

    async def _camera(self, frame: np.ndarray) -> CameraModel:
        x, y = await self.rig.stage.position_um()
        return CameraModel(self.settings.pixel_size_um, (x, y), tuple(frame.shape[:2]))

    # ------------------------------------------------------------------ steps
    async def calibrate(self) -> Calibration:
        """Project the dot sequence, fit camera <-> DMD, refuse a poor fit."""
        self.machine.transition(State.CALIBRATING, "calibration", run_id=self.run_id)
        shape = self.rig.projector.shape

        def show(img: np.ndarray) -> None:
            self._check_abort("calibration")
            anyio.from_thread.run(self._show_presented, img)

        def grab() -> np.ndarray:
            self._check_abort("calibration")
            return anyio.from_thread.run(self._snap)

        cal = await anyio.to_thread.run_sync(run_calibration, show, grab, shape, CalibrationParams())
        if cal.rms_px > self.settings.max_calibration_rms_px:
            raise MissionError(
                f"calibration residual {cal.rms_px:.2f} DMD px RMS is above {self.settings.max_calibration_rms_px} px"
            )
        self.report.calibration_rms_px = float(cal.rms_px)
        log.info("calibrated", rms_px=cal.rms_px, max_px=cal.max_px)
        return cal

    async def detect(self) -> tuple[Scene, Scene, OccupancyGrid]:
        """One frame: robots, targets, debris (camera px), the same in the sample frame,
        and the occupancy grid for the planner."""
        if self.machine.state is not State.DETECTING:
            self.machine.transition(State.DETECTING, "detection")
        # unlit: the last run's hold may still be on (detection is tuned on unlit frames)
        await self._show_presented(np.zeros(self.rig.projector.shape, np.uint8))
        frame = await self._snap()
        scene = await anyio.to_thread.run_sync(lambda: detect(frame, DetectionParams(), keep_masks=True))
        self.report.detect_s = float(scene.extras["seconds"])
        scene = scene.with_(
            robots=tuple(replace(r, id=i) for i, r in enumerate(scene.robots)),
            targets=tuple(replace(t, id=i) for i, t in enumerate(scene.targets)),
        )
        cam = await self._camera(frame)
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

    def plan(self, sample: Scene, occ: OccupancyGrid, painter: PatternPainter) -> list[StagePlan]:
        """Choose the swap and plan its three checked stages."""
        s = self.settings
        robots = {r.id: (r.x, r.y, r.theta) for r in sample.robots if not r.cut_by_border}
        if not robots:
            raise MissionError("no whole robot in view")
        targets = [(t.x, t.y) for t in sample.targets]
        assert self.calibration is not None  # run() calibrates (or was given one) before it plans
        self.area = working_area_from_calibration(
            self.calibration.dmd_to_camera, painter.dmd_shape, self.camera_model, s.working_margin_um
        )
        radius = s.robot_shape.outer_radius
        candidates = self._reachable(targets, occ)
        swapping = dict(robots)
        strikes: dict[int, int] = {}  # plans that failed for each robot
        while True:
            tasks = choose_swap(swapping, targets, candidates, 2 * radius + 30.0)
            moved = {t.target for t in tasks}
            self.others = [(x, y, s.target_radius_um) for i, (x, y) in enumerate(targets) if i not in moved]
            self.report.tasks = tasks
            self.report.first_picks = {t.target: t.pick for t in tasks}
            try:  # a robot left out stands still, an obstacle to the others
                return self._plan_from(robots, occ, "collect")
            except MissionError as exc:
                stuck = [k for k in exc.robots if k in swapping]
                if not stuck:
                    raise
                # first another target for it (one with a neighbour pressed against it
                # has no clear run-in), then, a robot boxed in where it stands (a pile of
                # targets round it, the edge of the working area) would end the whole run:
                # the others swap without it
                for k in stuck:
                    strikes[k] = strikes.get(k, 0) + 1
                    chosen = next((t.target for t in tasks if t.robot == k), None)
                    if chosen in candidates and len(candidates) > len(swapping):
                        candidates = [c for c in candidates if c != chosen]
                out = [k for k in stuck if strikes[k] > 2]
                if not out:
                    log.info("re-allocating: no plan for these robots' targets", robots=stuck, error=str(exc))
                    continue
                if len(swapping) - len(out) < 2:
                    raise
                for k in out:
                    del swapping[k]
                    self.report.skipped.append({"robot": k, "why": f"left out of the swap: {exc}"})
                log.warning("robots left out of the swap: no path for them", robots=out, error=str(exc))

    @property
    def _mission(self) -> MissionSettings:
        """The mission planner's settings for this run (speed, carry light; run-in as default)."""
        return MissionSettings(speed_um_s=self.settings.speed_um_s, carry_sprite_value=self.settings.carry_light)

    def _reachable(self, targets: list[tuple[float, float]], occ: OccupancyGrid) -> list[int]:
        """Indices of the targets a robot can sit on and reach by a straight run-in."""
        radius = self.settings.robot_shape.outer_radius
        return reachable_targets(targets, occ, radius, self.area, run_in_um=self._mission.run_in_factor * radius)

    def _plan_from(
        self,
        robots: dict[int, tuple[float, float, float]],
        occ: OccupancyGrid,
        stage: str,
        carrying: frozenset[int] = frozenset(),
    ) -> list[StagePlan]:
        """The remaining stages from ``stage`` on, for robots at the given poses;
        ``carrying``: robots that hold their target already and wait through a collect."""
        s = self.settings
        busy = {t.robot for t in self.report.tasks}
        idle = {k: p for k, p in robots.items() if k not in busy}
        if idle:  # robots without a task stand still, as obstacles to the others
            occ = OccupancyGrid(
                blocked_with_targets(occ, [(x, y, s.robot_shape.outer_radius) for x, y, _ in idle.values()]),
                occ.resolution_um,
                occ.origin_um,
            )
        stages = plan_swap(
            {k: p for k, p in robots.items() if k in busy},
            self.report.tasks,
            self.others,
            occ,
            self.area,
            s.robot_shape.outer_radius,
            s.target_radius_um,
            self._mission,
            from_stage=stage,
            carrying=carrying,
        )
        for st in stages:
            for k, (x, y, th) in idle.items():
                st.tracks[k] = PoseTrack(np.array([[0.0, x, y, th]]))
            self._with_holds(st)
        if self.recorder is not None:
            for st in stages:
                self.recorder.log_plan({f"{st.name}/{k}": tr.path.tolist() for k, tr in st.tracks.items()})
        return stages

    def _with_holds(self, st: StagePlan) -> None:
        """Add the annuli every stage keeps: round the targets not moved (``hold_others``),
        or at least round each target left where it lies."""
        if self.hold_others:
            st.hold_always = list(st.hold_always) + [(x, y) for x, y, _ in self.others]
        elif self._caged_where_left:
            st.hold_always = list(st.hold_always) + list(self._caged_where_left)

    async def execute(
        self, stages: list[StagePlan], first_poses: list[tuple[float, float, float]], robots_px, look_first: bool = True
    ) -> None:
        """Hold the robots in their first traps, then run the stages as barriers. In closed
        loop, targets that drifted before collection are re-planned for, and a lost robot
        is re-detected, caught again where it is, and its stage re-planned."""
        s = self.settings
        governor = Governor() if s.closed_loop else None
        assert self.scheduler is not None
        self.moving = True
        self.scheduler.governor = governor
        self.scheduler.last_poses = first_poses
        self._restart_tracking(robots_px)
        await self.scheduler.hold(s.settle_s)
        if s.closed_loop and look_first:
            stages = await self._replan_if_drifted(stages)
        try:
            await self._run_stages(stages, governor)
        except BaseExceptionGroup as group:  # the task group wraps what its body raised
            if len(group.exceptions) == 1:
                raise group.exceptions[0] from None
            raise

    async def _run_stages(self, stages: list[StagePlan], governor: Governor | None) -> None:
        assert self.scheduler is not None
        entered: set[str] = set()
        async with anyio.create_task_group() as tg:
            if governor is not None:
                tg.start_soon(self._track, governor)
            while stages:
                st = stages[0]
                if not entered:
                    self.machine.transition(State.RUNNING, "plan checked", stage=Stage(st.name))
                elif st.name not in entered:
                    self.machine.set_stage(Stage(st.name), "previous stage done")
                entered.add(st.name)
                self._stage = st
                self._cargo.reset()
                self.scheduler.interrupt = None  # a verdict on the stage before is stale
                t0 = time.monotonic()
                try:
                    await self.scheduler.run_stage(st)
                    await self._check_cargo_at_drops(st)
                except (RobotLost, CargoLost) as lost:
                    stages = await self._recover(lost, st)
                    continue
                finally:
                    self._stage = None
                self.report.durations_s[st.name] = round(
                    self.report.durations_s.get(st.name, 0.0) + time.monotonic() - t0, 3
                )
                stages = stages[1:]
            tg.cancel_scope.cancel()

    async def _replan_if_drifted(self, stages: list[StagePlan], tolerance_um: float = 5.0) -> list[StagePlan]:
        """Look again before collecting: a target that moved since detection is re-planned for."""
        _, sample, _ = await self.detect_again()
        moved = []
        tasks = []
        for t in self.report.tasks:
            near = min(((math.dist(t.pick, (g.x, g.y)), (g.x, g.y)) for g in sample.targets), default=None)
            if near is not None and tolerance_um < near[0] <= 60.0:
                moved.append((t.target, round(near[0], 1)))
                t = replace(t, pick=near[1])
            tasks.append(t)
        if not moved:
            return stages
        log.info("targets drifted, re-planning", moved=moved)
        robots = {k: stages[0].tracks[k].pose_at(0.0) for k in stages[0].tracks}
        planned, self.report.tasks = self.report.tasks, tasks
        assert self.occupancy is not None  # run() keeps the first detection's map before it executes
        try:  # debris does not drift: the first detection's map stands
            stages = await anyio.to_thread.run_sync(self._plan_from, robots, self.occupancy, "collect")
        except MissionError as exc:
            self.report.tasks = planned  # the first plan still holds every target in its annulus
            self.report.replans.append(
                {"why": f"target drift; re-plan failed, first plan kept ({exc})", "targets": moved}
            )
            return stages
        self.report.replans.append({"why": "target drift", "targets": moved})
        return stages

    async def _recover(self, lost: RobotLost | CargoLost, stage: StagePlan) -> list[StagePlan]:
        """A robot fell behind its trap, or a carried target left its chamber: hold,
        look, catch every robot where it is, cage a lost target where it lies, re-plan the
        stage from there (collecting again what was lost), and go on."""
        assert self.scheduler is not None
        self.scheduler.pause()
        # a verdict booked between the tick that raised ``lost`` and this pause is about
        # the same loss; left pending, the next step of this recovery raised it (a busy
        # machine: "a recovery's step failed", the lost target never collected again)
        self.scheduler.interrupt = None
        self.recovering = True
        try:
            return await self._recover_held(lost, stage)
        finally:
            self.recovering = False

    async def _recover_held(self, lost: RobotLost | CargoLost, stage: StagePlan) -> list[StagePlan]:
        assert self.scheduler is not None
        cargo = isinstance(lost, CargoLost)
        self.machine.fault(str(lost), "cargo" if cargo else "tracking")
        own_fault = self.machine.snapshot.last_fault
        if isinstance(lost, CargoLost):
            self._lost_from[lost.target] = "slipped out of its robot in transport"
            event = {
                "kind": "cargo_lost",
                "robot": lost.robot,
                "target": lost.target,
                "state": lost.state,
                "stage": stage.name,
            }
            log.warning("a carried target left its chamber, holding", **event)
            if self.recorder is not None:
                self.recorder.log_event(event)
        elif stage.name == "release" or self._refinds(lost.robot) >= self.settings.max_refinds:
            raise MissionError(f"{lost}; not re-planned in the {stage.name} stage") from lost
        scene, sample, occ = await self.detect_again()
        found = _match_robots(sample, self.scheduler.last_poses, sorted(stage.tracks))
        if found is None:
            seen = [(round(r.x), round(r.y)) for r in sample.robots]
            traps = [(round(x), round(y)) for x, y, _ in self.scheduler.last_poses]
            raise MissionError(
                f"{lost}; not found again after looking (robots seen at {seen}, traps at {traps})"
            ) from lost
        poses = [found[k] for k in sorted(found)]
        self.scheduler.last_poses = poses
        await self.scheduler.hold(self.settings.settle_s)
        from_stage = stage.name
        dropped: list[int] = []
        if stage.name == "transport":
            force = {lost.robot} if isinstance(lost, CargoLost) and lost.state == "mouth" else set()
            try:
                dropped = self._collect_again(sample, found, force)
            except TargetNotSeen as unseen:  # under its robot's body, most likely: step on, look
                moved = await self._uncover(unseen.task.robot, scene, found, stage)
                if moved is None:
                    raise self._never_seen(unseen) from lost
                scene, sample, occ, found = moved
                try:
                    dropped = self._collect_again(sample, found, force)
                except TargetNotSeen as still:
                    raise self._never_seen(still) from lost
            if dropped:
                from_stage = "collect"
                log.warning("a robot lost its sphere, collecting it again", robots=dropped)
                picks = [t.pick for t in self.report.tasks if t.robot in dropped]
                # cage every lost target where it lies at once, so it stops drifting while
                # the collection is planned
                self.scheduler.last_annuli = list(self.scheduler.last_annuli) + picks
                await self._show(self.scheduler.painter.paint(self.scheduler.last_poses, self.scheduler.last_annuli))
                roomy = await self._make_room(dropped, scene, found, stage)
                if roomy is not None:  # the lost ones were looked for again: fresh picks
                    scene, sample, occ, found = roomy
                    try:
                        dropped = self._collect_again(sample, found, force)
                    except TargetNotSeen as still:
                        raise self._never_seen(still) from lost
        # debris does not move: the first detection's map stands (a detection mid-run can
        # take a robot's halo or a cluster of targets for debris, and close a drop's run-in)
        plan_occ = occ if self.occupancy is None else self.occupancy
        worn = self._give_up_worn(dropped)
        dropped = [k for k in dropped if k not in worn]
        if not self.report.tasks:
            raise MissionError(f"{lost}; every target left given up") from lost
        stages, dropped = await anyio.to_thread.run_sync(
            self._plan_after_loss, found, plan_occ, stage.name, dropped, worn
        )
        from_stage = "collect" if dropped else stage.name  # a robot left out collects nothing
        self._track_from(scene, found)
        why = f"{lost}; collecting it again" if cargo and dropped else str(lost)
        self.report.replans.append({"why": why, "stage": stage.name, "from_stage": from_stage, "robot": lost.robot})
        if isinstance(lost, CargoLost):
            self.report.recollects.append(
                {"robot": lost.robot, "target": lost.target, "state": lost.state, "collected_again": bool(dropped)}
            )
        await self._end_recovery(own_fault)
        return stages

    def _refinds(self, robot: int) -> int:
        """How often ``robot`` was caught again after it was lost (cargo losses aside)."""
        lost = f"robot {robot} lost:"
        return sum(r.get("robot") == robot and str(r["why"]).startswith(lost) for r in self.report.replans)

    def _give_up_worn(self, dropped: list[int]) -> list[int]:
        """Give up the targets of the ``dropped`` robots that were already collected again
        ``max_recollects`` times (a sphere that keeps slipping out: rough, sticky, or a
        chamber that does not hold it): each stays caged where it now lies, reported
        undelivered, and its robot is left out so the others still deliver. Returns those
        robots."""
        worn = []
        for k in dropped:
            task = next(t for t in self.report.tasks if t.robot == k)
            times = sum(r["target"] == task.target for r in self.report.recollects)
            if times >= self.settings.max_recollects:
                self._give_up(k, f"given up after {times} re-collect{'s' * (times != 1)}, caged where it lies")
                worn.append(k)
        if worn:
            log.warning("targets given up after slipping out again and again", robots=worn)
        return worn

    async def _end_recovery(self, own_fault: Fault | None) -> None:
        """Let the traps go after a recovery's re-plan. A fault that came while the rig
        re-planned (the camera, say) holds on until an operator resumes, as it would
        outside a recovery; an operator who resumed meanwhile already made it running."""
        assert self.scheduler is not None
        last = self.machine.snapshot.last_fault
        if self.machine.state is State.HOLDING and last is not own_fault:
            await self._operator_resumed(last.reason if last else "a fault")
        if self.machine.state is State.HOLDING:
            self.machine.transition(State.RUNNING, "robot caught again, stage re-planned")
        self.scheduler.resume()

    def _plan_after_loss(
        self,
        found: dict[int, tuple[float, float, float]],
        occ: OccupancyGrid,
        stage: str,
        dropped: list[int],
        left_out: list[int] | tuple[int, ...] = (),
    ) -> tuple[list[StagePlan], list[int]]:
        """The stages left after a recovery, from where the robots were caught again; the
        ``dropped`` ones collect their targets again first while the others wait with theirs.
        A robot that cannot get back to its target (no clear run-in to where it fell: hard
        by debris or other targets) is left out with it, the target caged where it lies and
        reported undelivered: the others go on and deliver. A robot left out first moves out
        of the others' way (:meth:`_aside_stage`; standing where it was caught, next to
        where another robot drops, it closed that run-in too, and one robot after another
        was left out), else it stands there as an obstacle. Returns the stages and the
        robots still collecting again. The ``left_out`` robots (already given up) move
        aside first."""
        dropped = list(dropped)
        found = dict(found)  # where each robot will be when the re-planned stages start
        aside: list[StagePlan] = []

        def move_aside(k: int) -> None:
            step = self._aside_stage(k, found, occ, "collect" if dropped else stage, dropped)
            if step is not None:
                aside.append(step)
                found[k] = step.tracks[k].pose_at(step.duration_s)

        for k in left_out:
            move_aside(k)
        while True:
            # the robots that still carry theirs wait where they are while the others collect
            carrying = frozenset(t.robot for t in self.report.tasks if t.robot not in dropped)
            try:
                if dropped:
                    return aside + self._plan_from(found, occ, "collect", carrying), dropped
                return aside + self._plan_from(found, occ, stage), dropped
            except MissionError as exc:
                tasked = {t.robot for t in self.report.tasks}
                stuck = [k for k in exc.robots if k in tasked]
                if not stuck or len(stuck) == len(tasked):
                    raise
                for k in stuck:
                    if k in dropped or stage == "collect":  # its target lies in the open
                        self._give_up(k, f"left out with its target, caged where it lies: {exc}")
                        if k in dropped:
                            dropped.remove(k)
                    else:  # it still carries it: it stands, the target kept in its chamber
                        self._give_up(k, f"left standing with its target in its chamber: {exc}", caged_at_pick=False)
                log.warning("robots left out of the rest of the run: no way on for them", robots=stuck, error=str(exc))
                for k in stuck:
                    move_aside(k)

    def _aside_stage(
        self,
        robot: int,
        found: dict[int, tuple[float, float, float]],
        occ: OccupancyGrid,
        stage: str,
        dropped: list[int],
    ) -> StagePlan | None:
        """A stage that moves ``robot`` (left out) to the nearest spot clear of what the
        others still need: every remaining drop and lost target with its run-in and a
        robot's width round it, the other robots, the targets. None when it cannot get
        clear, or already clear: it then stands where it is."""
        s = self.settings
        r = s.robot_shape.outer_radius
        reach = (self._mission.run_in_factor + 3.0) * r  # run-in start, its robot, a way past it
        ends = [t.drop for t in self.report.tasks] + [t.pick for t in self.report.tasks if t.robot in dropped]
        targets = [(x, y, s.target_radius_um) for x, y, _ in self.others]
        keep = (
            [(x, y, reach) for x, y in ends] + targets + [(x, y, 2 * r) for k, (x, y, _) in found.items() if k != robot]
        )
        try:
            step = plan_move_aside(
                stage,
                robot,
                found[robot],
                {k: p for k, p in found.items() if k != robot},
                keep,
                targets,
                occ,
                self.area,
                r,
                self._mission,
                sprite_value=s.carry_light if stage == "transport" else 255,
            )
        except MissionError as exc:
            log.warning("a robot left out stands where it is", robot=robot, error=str(exc))
            return None
        if step is None:
            return None
        log.info(
            "a robot left out moves out of the others' way",
            robot=robot,
            to=[round(v) for v in step.tracks[robot].pose_at(step.duration_s)[:2]],
        )
        self._with_holds(step)
        return step

    def _give_up(self, robot: int, why: str, caged_at_pick: bool = True) -> None:
        """Take ``robot``'s task out of the run: the robot stands still (an obstacle) and
        the report says so and why. With ``caged_at_pick`` its target lies at the task's
        pick: the others keep clear of it and it stays caged there."""
        task = next(t for t in self.report.tasks if t.robot == robot)
        self.report.tasks = [t for t in self.report.tasks if t.robot != robot]
        self.report.given_up.append(task)
        if caged_at_pick:
            self._caged_where_left.append(task.pick)
            self.others = list(self.others) + [(*task.pick, self.settings.target_radius_um)]
        self.report.undelivered.append(task.target)
        lost = self._lost_from.get(task.target)
        self._lost_from[task.target] = f"{lost}; {why}" if lost else why
        self.report.skipped.append({"robot": robot, "target": task.target, "why": why})

    def _track_from(self, scene: Scene, found: dict[int, tuple[float, float, float]]) -> None:
        """Track the robots on from where they were caught again, with no lag remembered."""
        assert self.scheduler is not None
        assert self.camera_model is not None  # a detection came first
        if self.scheduler.governor is not None:
            self.scheduler.governor.clear()
        self._restart_tracking(_match_robots_px(scene, self.camera_model, found))

    def _restart_tracking(self, robots_px) -> None:
        """Track on from these camera-frame robots; a frame still being tracked is dropped."""
        self._robots_px = tuple(robots_px)
        self._traps_at_frame = {}
        self._track_epoch += 1

    def _never_seen(self, unseen: TargetNotSeen) -> MissionError:
        """Book a lost target that was looked for and not found; the error that ends the run."""
        t = unseen.task
        self.report.undelivered_detail.append(
            {
                "target": t.target,
                "robot": t.robot,
                "goal": [round(v, 1) for v in t.drop],
                "seen_at": None,
                "error_um": None,
                "why": "lost from view: it left its robot in transport and was not seen again",
            }
        )
        return MissionError(str(unseen))

    async def _uncover(self, robot: int, scene: Scene, found: dict[int, tuple[float, float, float]], stage: StagePlan):
        """A target that left its robot and is nowhere in view lies under the robot's body
        (it slipped out behind, the robot went on over it). Step that robot one radius on,
        the way its trap was going (or to a side, where that is not clear), the others
        held where they stand, and look again: ``(scene, sample, occupancy, found)``, or
        None when no step is clear."""
        assert self.scheduler is not None and self.occupancy is not None
        r = self.settings.robot_shape.outer_radius
        x, y, th = found[robot]
        tau = self.scheduler.run_time_s
        track = stage.tracks[robot]
        ahead = np.subtract(track.pose_at(tau + 1.0)[:2], track.pose_at(tau)[:2])
        way = math.atan2(ahead[1], ahead[0]) if np.hypot(*ahead) > 1.0 else th
        others = [p[:2] for k, p in found.items() if k != robot]
        for turn in (0.0, math.pi / 4, -math.pi / 4, math.pi / 2, -math.pi / 2):
            end = (x + r * math.cos(way + turn), y + r * math.sin(way + turn))
            if clear_step((x, y), end, others, r, self.occupancy, self.area):
                break
        else:
            log.warning("no clear step to uncover a lost target", robot=robot)
            return None
        log.info("stepping a robot on to uncover its lost target", robot=robot, to=[round(v) for v in end])
        return await self._step_and_look({robot: end}, scene, found, stage, "uncovering", "uncovering a lost target")

    async def _make_room(
        self, dropped: list[int], scene: Scene, found: dict[int, tuple[float, float, float]], stage: StagePlan
    ):
        """A lost target that lies beside a robot still carrying its own (which waits where
        it stands while the target is collected) leaves no room for the collecting robot
        at the pick. Step each such robot straight away from the pick until a robot fits
        beside it, the others held, and look again: ``(scene, sample, occupancy, found)``,
        or None when no robot is in the way (or no step is clear)."""
        assert self.scheduler is not None and self.occupancy is not None
        r = self.settings.robot_shape.outer_radius
        res = self.occupancy.resolution_um
        need = 2 * r + 4 * res  # centre to centre: a robot at the pick, clear of the one beside it
        picks = [t.pick for t in self.report.tasks if t.robot in dropped]
        moves: dict[int, tuple[float, float]] = {}
        for k, (x, y, _th) in found.items():
            if k in dropped:
                continue
            near = [p for p in picks if math.dist(p, (x, y)) < need]
            if not near:
                continue
            px, py = min(near, key=lambda p: math.dist(p, (x, y)))
            away = math.atan2(y - py, x - px)
            others = [q[:2] for j, q in found.items() if j != k]
            for turn in (0.0, math.pi / 6, -math.pi / 6, math.pi / 3, -math.pi / 3):
                end = (px + need * math.cos(away + turn), py + need * math.sin(away + turn))
                if clear_step((x, y), end, others, r, self.occupancy, self.area, gap_um=5.0):
                    moves[k] = end
                    break
            else:
                log.warning("no clear step to make room at a lost target", robot=k)
                return None
        if not moves:
            return None
        log.info(
            "stepping carrying robots aside to make room at a lost target",
            robots={k: [round(v) for v in e] for k, e in moves.items()},
        )
        return await self._step_and_look(moves, scene, found, stage, "making_room", "making room at a lost target")

    async def _step_and_look(
        self,
        moves: dict[int, tuple[float, float]],
        scene: Scene,
        found: dict[int, tuple[float, float, float]],
        stage: StagePlan,
        progress_key: str,
        progress: str,
    ):
        """Move each robot in ``moves`` straight to its point (µm) at the run's speed,
        heading kept, the others held where they stand and every annulus lit, then look
        again and catch every robot: ``(scene, sample, occupancy, found)``, or None when
        the step failed or a robot was not found again. The rig stays ``holding``; the
        step is published as progress (``progress_key``: which robot goes where)."""
        assert self.scheduler is not None
        self.machine.update_progress(
            progress, **{progress_key: {str(k): [round(v, 1) for v in e] for k, e in moves.items()}}
        )
        tracks = {k: PoseTrack(np.array([[0.0, *p]])) for k, p in found.items()}
        for k, end in moves.items():
            x, y, th = found[k]
            step_s = math.dist((x, y), end) / self.settings.speed_um_s
            tracks[k] = PoseTrack(np.array([[0.0, x, y, th], [step_s, *end, th]]))
        step = StagePlan(
            progress_key, tracks, hold_always=list(self.scheduler.last_annuli), sprite_value=stage.sprite_value
        )
        self._stage = step  # no cargo is watched on a step
        self._track_from(scene, found)
        self.scheduler.interrupt = None
        self.scheduler.resume()
        try:
            await self.scheduler.run_stage(step)
        except (RobotLost, CargoLost) as exc:
            log.warning("a recovery's step failed", step=progress_key, error=str(exc))
            return None
        finally:
            self.scheduler.pause()
            self._stage = stage
            self.machine.update_progress(f"{progress} done", **{progress_key: None})
        scene, sample, occ = await self.detect_again()
        again = _match_robots(sample, self.scheduler.last_poses, sorted(stage.tracks))
        if again is None:
            return None
        self.scheduler.last_poses = [again[k] for k in sorted(again)]
        await self.scheduler.hold(self.settings.settle_s)
        return scene, sample, occ, again

    def _collect_again(
        self,
        sample: Scene,
        found: dict[int, tuple[float, float, float]],
        force: set[int] | frozenset[int] = frozenset(),
    ) -> list[int]:
        """After a robot was caught again in transport: does every robot still carry its
        target? Each robot that does gets its pick moved to where it stands; each that lost
        it gets its pick moved to where the target now lies (the nearest free target not
        held as another's, within reach). The robots in ``force`` collect theirs again
        even when it is still near (at the chamber's mouth). Returns the robots that lost
        theirs; with any, the run collects again. Raises :class:`TargetNotSeen` when a
        lost target is not seen."""
        chamber = self.settings.robot_shape.chamber_radius
        seen = [(t.x, t.y) for t in sample.targets]
        busy = [t.robot for t in self.report.tasks]
        nearest = {k: min(seen, key=lambda p: math.dist(p, found[k][:2]), default=None) for k in busy}
        carried = {
            k: p
            for k, p in nearest.items()
            if p is not None and math.dist(p, found[k][:2]) < chamber and k not in force
        }
        dropped = sorted(k for k in busy if k not in carried)
        if not dropped:
            return []
        # every target that stays (or rides on) claims the nearest seen within a drift: a
        # robot passing by pulls an unmoved target some tens of µm, and it is not the lost one
        held = [(x, y) for x, y, _ in self.others] + list(carried.values())
        free = _unclaimed(seen, held, within_um=60.0)
        tasks = []
        for t in self.report.tasks:
            if t.robot in carried:
                tasks.append(replace(t, pick=carried[t.robot]))
                continue
            near = min(free, key=lambda p: math.dist(p, found[t.robot][:2]), default=None)
            if near is None or math.dist(near, found[t.robot][:2]) > 6 * self.settings.robot_shape.outer_radius:
                raise TargetNotSeen(t, found[t.robot], seen=seen, free=free)
            free.remove(near)
            tasks.append(replace(t, pick=near))
        self.report.tasks = tasks
        return dropped

    async def detect_again(self, dark: bool = True) -> tuple[Scene, Scene, OccupancyGrid]:
        """Detection during a run: the camera model and state stay as they are. With
        ``dark`` the projector goes dark for the one frame (robot detection is tuned on
        unlit frames; an untrapped robot stays where it is), then the traps come back."""
        while True:
            if dark and self.scheduler is not None:
                await self._show_presented(np.zeros(self.rig.projector.shape, np.uint8))
            try:
                frame = await self._snap()
                break
            except DeviceError as exc:
                if self.scheduler is None:
                    raise
                fault = exc
            finally:
                if dark and self.scheduler is not None:
                    await self._show(
                        self.scheduler.painter.paint(self.scheduler.last_poses, self.scheduler.last_annuli)
                    )
            # a camera fault while the rig looks (a recovery): the traps are back on, the
            # rig holds until the camera answers and an operator resumes, then looks again
            await self._hold_for_camera(fault)
            await self._operator_resumed("a camera fault")
            self.scheduler.pause()  # the look and the re-plan still to come hold the traps
        scene = await anyio.to_thread.run_sync(lambda: detect(frame, DetectionParams(), keep_masks=True))
        scene = scene.with_(robots=tuple(replace(r, id=i) for i, r in enumerate(scene.robots)))
        assert self.camera_model is not None  # a run looks again only after detect()
        occ = occupancy_from_mask(scene.extras["debris_mask"], self.camera_model, self.settings.occupancy_resolution_um)
        if self.recorder is not None:
            self.recorder.log_detections(scene)
        return scene, self.camera_model.scene_to_sample(scene), occ

    async def _track(self, governor: Governor) -> None:
        """Refresh robot positions from the camera for the closed loop."""
        cam = self.camera_model
        assert cam is not None  # tracking starts once a detection placed the camera
        period = 1.0 / self.settings.tracking_hz
        while True:
            # the traps the frame is taken under: a lag is measured against these, not the
            # traps of when the tracker is done (they moved on meanwhile)
            traps = dict(self.scheduler.last_traps) if self.scheduler is not None else {}
            stage = self._stage
            t = self.scheduler.clock.now() if self.scheduler is not None else time.monotonic()  # the governor's time
            try:
                frame = await self._snap()
            except DeviceError as exc:  # camera fault: hold every trap, wait for the camera
                await self._hold_for_camera(exc)
                continue
            if self.scheduler is not None and self.scheduler.paused:
                # held (a recovery looks and re-plans, or an operator paused): the robots
                # are caught again from a fresh detection before anything moves
                await anyio.sleep(period)
                continue
            epoch = self._track_epoch
            carrying = self._carrying(stage)
            robots_px = self._predicted(self._robots_px, traps)
            result, cargo = await anyio.to_thread.run_sync(self._track_frame, frame, robots_px, carrying)
            if epoch != self._track_epoch:  # tracking restarted while this frame was tracked
                continue
            self._robots_px = result.robots
            for r in result.robots:
                if r.id in result.lost:
                    governor.mark_missing(r.id)
                    continue
                x, y = cam.camera_to_sample(np.array([r.x, r.y]))
                governor.update(r.id, float(x), float(y), t, trap=traps.get(r.id))
            if stage is self._stage:  # the frame's verdicts belong to the stage still running
                self._watch(cargo, carrying)
            await anyio.sleep(period)

    def _predicted(self, robots_px, traps: dict[int, tuple[float, float]]):
        """Where to look for each robot in the next frame: where it was last seen, moved
        on as far as its trap moved since. On a busy machine frames come late, and a robot
        that follows its trap could otherwise have left the tracker's search window."""
        before, self._traps_at_frame = self._traps_at_frame, dict(traps)
        cam = self.camera_model
        out = []
        for r in robots_px:
            a, b = before.get(r.id), traps.get(r.id)
            if a is None or b is None or cam is None:
                out.append(r)
                continue
            (x0, y0), (x1, y1) = cam.sample_to_camera(np.array([a, b]))
            out.append(replace(r, x=r.x + float(x1 - x0), y=r.y + float(y1 - y0)))
        return tuple(out)

    def _carrying(self, stage: StagePlan | None) -> dict[int, int]:
        """Robot id -> the target it carries in ``stage`` (transport only; the chamber is
        meant to empty in release and to fill in collect)."""
        if stage is None or stage.name != "transport" or not self.settings.watch_cargo:
            return {}
        return {t.robot: t.target for t in self.report.tasks if t.robot in stage.tracks}

    async def _check_cargo_at_drops(self, stage: StagePlan, frames: int = 3) -> None:
        """At the end of transport, with every robot standing at its drop, look into each
        carrying robot's chamber on ``frames`` fresh frames: a target held in fewer than
        half of them is lost (:class:`CargoLost`, and the usual recovery collects it
        again) instead of an empty chamber being released. A net under the per-frame
        watch: a sphere that slipped under its robot 100 µm before the run-in went
        unnoticed there (5 robots, seed 405) and the robot released nothing."""
        carrying = self._carrying(stage)
        if not carrying or not self.settings.closed_loop or not self._robots_px:
            return
        held: dict[int, int] = {}
        last: dict[int, CargoSeen] = {}
        for _ in range(frames):
            frame = await self._snap()
            _, cargo = await anyio.to_thread.run_sync(self._track_frame, frame, self._robots_px, carrying)
            for seen in cargo:
                last[seen.robot] = seen
                held[seen.robot] = held.get(seen.robot, 0) + (seen.state == "held")
        lost = [k for k in sorted(carrying) if 2 * held.get(k, 0) < frames]
        if not lost:
            return
        seen = last.get(lost[0], CargoSeen(lost[0], "gone"))
        log.warning("a target is not in its robot's chamber at the drop", robots=lost)
        raise CargoLost(lost[0], carrying[lost[0]], seen.state, self._seen_at(seen))

    def _seen_at(self, seen: CargoSeen) -> tuple[float, float] | None:
        """Where (sample µm) the first sphere of a chamber verdict was seen, if any."""
        if not seen.spheres or self.camera_model is None:
            return None
        x, y = self.camera_model.camera_to_sample(np.array(seen.spheres[0]))
        return float(x), float(y)

    def _track_frame(self, frame: np.ndarray, robots_px, carrying: dict[int, int]):
        """Track the robots, then check the chamber of each carrying robot (off the loop)."""
        result = track_robots(frame, robots_px, TrackingParams())
        params = CargoParams(shape=self.settings.robot_shape, pixel_size_um=self.settings.pixel_size_um)
        cargo = [
            chamber_spheres(frame, r, params) for r in result.robots if r.id in carrying and r.id not in result.lost
        ]
        return result, cargo

    def _watch(self, cargo, carrying: dict[int, int]) -> None:
        """Book the cargo verdicts; a target not held for a few frames in a row stops the
        stage at its next tick (:class:`CargoLost`), so the run can collect it again."""
        if self.scheduler is None or self.scheduler.paused or self.scheduler.interrupt is not None:
            return
        for seen in cargo:
            if self._cargo.see(seen):
                self.scheduler.interrupt = CargoLost(seen.robot, carrying[seen.robot], seen.state, self._seen_at(seen))
                self._cargo.reset()
                return

    async def _hold_for_camera(self, exc: Exception) -> None:
        """Freeze the traps and report; once the camera answers again, stay held until an
        operator resumes (the scheduler's clock resumes with the state machine), or, in an
        unattended run, go on at once (:meth:`_resume_if_unattended`)."""
        assert self.scheduler is not None
        self.scheduler.pause()
        self.machine.fault(f"camera: {exc}", "camera")  # while holding already: the last fault says so
        log.error("camera fault, holding", error=str(exc))
        while True:
            await anyio.sleep(0.5)
            try:
                await self._snap()
                break
            except DeviceError:
                continue
        self._resume_if_unattended()

    async def _operator_resumed(self, after: str) -> None:
        """Wait while the rig holds (an operator's ``resume`` ends it); an abort ends the run."""
        while self.machine.state is State.HOLDING:
            self._check_abort(f"the hold after {after}")
            await anyio.sleep(0.1)
        self._check_abort(f"the hold after {after}")

    # -------------------------------------------------------------------- run
    async def run(self) -> RunReport:
        """Calibrate (unless given), detect, plan and execute; the report says how it went."""
        s = self.settings
        try:
            # The planning kernels compile (tens of seconds in a fresh checkout) before the
            # scene is seen: compiled inside the first plan, the targets drifted away from
            # where they were detected while it ran.
            compiled_s = await anyio.to_thread.run_sync(warm_up)
            if compiled_s > 1.0:
                log.info("planning kernels ready", seconds=round(compiled_s, 1))
            if self.calibration is None:
                self.calibration = await self.calibrate()
                self._check_abort("calibration")
                self.machine.transition(State.DETECTING, "calibrated")
            else:
                self.machine.transition(State.DETECTING, "detection", run_id=self.run_id)
            scene, sample, occ = await self.detect()
            self._check_abort("detection")
            self.machine.transition(State.PLANNING, "detected")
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
                self._show,
                s.rate_hz,
                s.max_speed_um_s,
                on_tick=self._on_tick,
                submit=self._submit if s.tick_thread else None,
                realtime_priority=s.tick_priority if s.tick_thread else None,
                presented=self._presented_seq if s.pace_by_projector else None,
            )
            if self.aborted:
                self.scheduler.abort()
            await self.work(scene, sample, occ, painter)
            # The closing look is taken unlit, then the last traps come back on and stay
            # after the run: an annulus round every target where it was put, each robot in
            # its trap. Dark, the robots (backed out one run-in from their targets) drew
            # the targets back towards them, 12-19 µm within a minute on the simulated rig.
            self.machine.transition(State.DETECTING, "released")
            final, final_sample, _ = await self.detect_again(dark=True)
            if self.recorder is not None:  # what stays on the sample after the run
                self.recorder.log_pattern(
                    self.scheduler.painter.paint(self.scheduler.last_poses, self.scheduler.last_annuli), force=True
                )
            self.report.detected_final = _nearest_targets(final_sample, self.report.tasks)
            self.machine.transition(State.IDLE, "run complete")
            missed = [
                t.target
                for t in self.report.tasks
                if math.dist(self.report.detected_final.get(t.target, (math.inf, math.inf)), t.drop)
                > s.delivered_within_um
            ]
            self.report.ok = not missed and not self.report.undelivered
            if missed or self.report.undelivered:
                self._explain_undelivered(final_sample, missed)
                self.report.error = "; ".join(_describe(d) for d in self.report.undelivered_detail)
                log.error("run ended without every delivery", undelivered=self.report.undelivered_detail)
                if self.recorder is not None:
                    self.recorder.log_event({"kind": "undelivered", "targets": self.report.undelivered_detail})
        except Aborted as exc:
            await self._hold(str(exc), aborted=True)
        except (MissionError, RobotLost) as exc:
            await self._hold(str(exc))
        except Exception as exc:  # a device fault: hold, report, keep the daemon alive
            if not self.aborted:  # after an abort, a step refused by the machine is expected
                log.exception("run failed")
            await self._hold(f"{type(exc).__name__}: {exc}")
        finally:
            if self.scheduler is not None:
                self.report.scheduler = self.scheduler.stats.summary()
                self.report.max_lag_um = dict(self.scheduler.max_lag_um)
        return self.report

    def _explain_undelivered(self, final: Scene, missed: list[int]) -> None:
        """For each target not delivered: which, where it was last seen, and why."""
        by_target = {t.target: t for t in [*self.report.tasks, *self.report.given_up]}
        seen = [(t.x, t.y) for t in final.targets]
        listed = {d["target"] for d in self.report.undelivered_detail}
        for target in list(missed) + [i for i in self.report.undelivered if i not in missed]:
            if target in listed:
                continue
            task = by_target.get(target)
            goal = task.drop if task is not None else None
            where = None
            if task is not None and seen:
                # the nearest seen target to the robot's route, not already delivered
                done = [self.report.detected_final[k] for k in self.report.detected_final if k not in missed]
                free = [p for p in seen if all(math.dist(p, d) > 1.0 for d in done)]
                if free:
                    where = min(free, key=lambda p: _to_segment(p, task.pick, task.drop))
                    if _to_segment(where, task.pick, task.drop) > 3 * self.settings.robot_shape.outer_radius:
                        where = None
            why = self._lost_from.get(target)
            if why is None:
                why = (
                    "left behind on the way (slipped out of its robot unnoticed)"
                    if where is not None
                    else "lost from view: not seen near its route after release"
                )
            self.report.undelivered_detail.append(
                {
                    "target": target,
                    "robot": task.robot if task is not None else None,
                    "goal": [round(v, 1) for v in goal] if goal is not None else None,
                    "seen_at": [round(v, 1) for v in where] if where is not None else None,
                    "error_um": round(math.dist(where, goal), 1) if where is not None and goal is not None else None,
                    "why": why,
                }
            )

    async def work(self, scene: Scene, sample: Scene, occ: OccupancyGrid, painter: PatternPainter) -> None:
        """The task itself, once the rig is calibrated and the scene seen: plan the swap
        and execute it."""
        t0 = time.perf_counter()
        stages = await anyio.to_thread.run_sync(self.plan, sample, occ, painter)
        self.report.plan_s = round(time.perf_counter() - t0, 3)
        self._check_abort("planning")
        first = [(r.x, r.y, r.theta) for r in sorted(sample.robots, key=lambda r: r.id) if not r.cut_by_border]
        await self.execute(stages, first, [r for r in scene.robots if not r.cut_by_border])

    def _on_tick(self, stage: str, tau: float, poses) -> None:
        """Tick timing into the recording, ten times a second."""
        stats = self.scheduler.stats if self.scheduler is not None else None
        if self.recorder is None or stats is None or stats.ticks % 6:
            return
        self.recorder.log_timing("tick_render_ms", stats.render_s[-1] * 1e3)
        self.recorder.log_timing("tick_lateness_ms", stats.lateness_s[-1] * 1e3)
        self.recorder.log_timing("run_time_s", tau)

    async def _show(self, image: np.ndarray) -> int | None:
        """Hand a tick's image to the projector; its pattern number. A projector fault (the
        window lost, the display unplugged) freezes every trap and holds the rig; the ticks
        keep offering the frozen image, which shows as soon as the window is back, and the
        run goes on after an operator's ``resume``."""
        try:
            seq = await self.rig.projector.show(image)
        except DeviceError as exc:
            self._projector_fault(exc)
            return None
        if self.recorder is not None:
            self.recorder.log_pattern(image)
        return seq

    def _submit(self, image: np.ndarray) -> int | None:
        """:meth:`_show` for the ticker thread (``RunSettings.tick_thread``): a projector
        fault freezes the traps and holds the rig the same way."""
        try:
            seq = self.rig.projector.submit(image)
        except DeviceError as exc:
            self._projector_fault(exc)
            return None
        if self.recorder is not None:
            self.recorder.log_pattern(image)
        return seq

    def _presented_seq(self) -> int:
        """The newest pattern the projector has on screen (its number)."""
        return self.rig.projector.timing().presented_seq

    def _projector_fault(self, exc: DeviceError) -> None:
        """Freeze every trap and hold the rig, once; after an abort only freeze (the abort
        ends the run, with the light off or the window gone)."""
        if self.scheduler is not None:
            self.scheduler.pause()
        if self.aborted or self.machine.state in (State.HOLDING, State.ABORTING, State.IDLE):
            return
        log.error("projector fault, holding", error=str(exc))
        self.machine.fault(f"projector: {exc}", "projector")

    async def _hold(self, reason: str, aborted: bool = False) -> None:
        """End the run on ``reason``: after an operator's abort (``aborted``: the abort
        itself stopped it; else a step that failed as the abort came) the rig goes idle,
        otherwise it holds with the reason as its fault."""
        self.report.error = reason
        if aborted or self.aborted or self.machine.state in (State.ABORTING, State.IDLE):
            self.report.aborted = True
            self.report.error = reason if aborted else f"aborted ({reason})"
            log.info("run ended by abort", reason=reason)
            if self.machine.state not in (State.ABORTING, State.IDLE):
                try:  # the abort finished while this step still ran: end where it left the rig
                    self.machine.transition(State.IDLE, "aborted")
                except TransitionError:
                    pass
            return
        log.error("run holding", reason=reason)
        self.machine.fault(reason, "run")  # while holding already: the last fault says so


def _match_robots(
    sample: Scene, last_poses, ids: list[int], within_um: float = 300.0, all_seen_within_um: float = 600.0
) -> dict[int, tuple[float, float, float]] | None:
    """Each planned robot's detected pose: detections and last traps paired one to one
    with the least total distance (a robot knocked towards a neighbour's trap is not
    taken for the neighbour), or None when one is farther than ``within_um`` (µm). When
    exactly as many robots are seen as there are traps, no other robot can be the one
    that strayed: then a pair may be up to ``all_seen_within_um`` apart (two robots that
    pushed each other 200-400 µm from their traps were given up before)."""
    from scipy.optimize import linear_sum_assignment

    traps = [(x, y) for x, y, _th in last_poses]
    if not traps:
        return {}
    if len(sample.robots) < len(traps):
        return None
    cost = np.array([[math.dist(t, (r.x, r.y)) for r in sample.robots] for t in traps]).reshape(len(traps), -1)
    rows, cols = linear_sum_assignment(cost)
    bound = all_seen_within_um if len(sample.robots) == len(traps) else within_um
    if np.any(cost[rows, cols] > bound):
        return None
    found: dict[int, tuple[float, float, float]] = {}
    for i, j in zip(rows, cols):
        r = sample.robots[j]
        found[ids[i]] = (r.x, r.y, r.theta)
    return found


def _match_robots_px(scene: Scene, camera: CameraModel, found: dict[int, tuple[float, float, float]]):
    """The camera-frame robots for the tracker, with the plan's ids."""
    out = []
    for k, (x, y, _th) in found.items():
        px, py = camera.sample_to_camera(np.array([x, y]))
        r = min(scene.robots, key=lambda r: math.hypot(r.x - px, r.y - py))
        out.append(replace(r, id=k))
    return out


class TargetNotSeen(MissionError):
    """A target that left its robot is nowhere in view."""

    def __init__(
        self,
        task: SwapTask,
        robot_at: tuple[float, float, float],
        seen: Sequence[tuple[float, float]] = (),
        free: Sequence[tuple[float, float]] = (),
    ):
        at = robot_at[:2]
        nearest = sorted(seen, key=lambda p: math.dist(p, at))[:3]
        told = ", ".join(
            f"({p[0]:.0f}, {p[1]:.0f}) {math.dist(p, at):.0f} µm{'' if p in free else ' held as another'}"
            for p in nearest
        )
        super().__init__(
            f"robot {task.robot} lost its target {task.target} in transport and it was "
            f"not seen again (robot at ({at[0]:.0f}, {at[1]:.0f}) µm; nearest targets seen: "
            f"{told or 'none'})"
        )
        self.task = task


def _unclaimed(
    seen: list[tuple[float, float]], known: list[tuple[float, float]], within_um: float
) -> list[tuple[float, float]]:
    """The ``seen`` points left once each ``known`` point has claimed the nearest seen one
    within ``within_um`` (µm), closest pairs first, each seen point claimed at most once."""
    pairs = sorted(
        (math.dist(p, q), i, j) for i, p in enumerate(seen) for j, q in enumerate(known) if math.dist(p, q) <= within_um
    )
    taken: set[int] = set()
    claimed: set[int] = set()
    for _, i, j in pairs:
        if i not in taken and j not in claimed:
            taken.add(i)
            claimed.add(j)
    return [p for i, p in enumerate(seen) if i not in taken]


def _to_segment(p, a, b) -> float:
    """Distance (µm) from point ``p`` to the segment ``a``-``b``."""
    pa, ba = np.subtract(p, a), np.subtract(b, a)
    f = float(np.clip(np.dot(pa, ba) / max(float(np.dot(ba, ba)), 1e-12), 0.0, 1.0))
    return float(np.hypot(*(pa - f * ba)))


def _describe(d: dict) -> str:
    """One undelivered target in words."""
    where = (
        f"seen at ({d['seen_at'][0]:.0f}, {d['seen_at'][1]:.0f}) µm, {d['error_um']:.0f} µm from its goal"
        if d.get("seen_at")
        else "not seen"
    )
    return f"target {d['target']} (robot {d['robot']}) not delivered: {where}; {d['why']}"


def _nearest_targets(scene: Scene, tasks: list[SwapTask], within_um: float = 60.0) -> dict[int, tuple[float, float]]:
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
