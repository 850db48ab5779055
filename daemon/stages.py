"""Checked stages on the rig, the steps a swap and a harvest round share.

:class:`Stages` plans the stages of a set of tasks (collect, transport, release;
:func:`oetdm.pipeline.mission.plan_swap`), runs them on the engine's pattern scheduler as
barriers, and keeps them going in closed loop: tracking (8 Hz), the cargo watch in
transport, and the recovery of a lost robot or target (hold, look, catch every robot where
it stands, collect again what was lost, step aside, re-plan the rest). Its state is the
run's working area, the targets held still (``others``) and what the recovery remembers;
the engine (:class:`oetdm.daemon.engine.RunEngine`) gives the devices, the checkpoints and
the run log, where the stages book what they did (:mod:`oetdm.daemon.run_log`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from functools import partial

import anyio
import numpy as np
import structlog
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run_log import GivenUp, NotDelivered, Recollected, Replanned, Scored, StageRan
from oetdm.daemon.scheduler import CargoLost, Governor, RobotLost
from oetdm.daemon.state import Fault, Stage, State
from oetdm.devices.errors import DeviceError
from oetdm.pipeline.cargo import CargoParams, CargoSeen, CargoWatch, chamber_spheres
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.mission import (
    MissionError,
    MissionSettings,
    StagePlan,
    SwapTask,
    blocked_with_targets,
    clear_step,
    pick_offsets,
    plan_collect,
    plan_move_aside,
    plan_swap,
    reachable_targets,
    working_area_from_calibration,
)
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid, Scene
from oetdm.pipeline.tracking import TrackingParams, track_robots
from oetdm.pipeline.trajectory import PoseTrack

log = structlog.get_logger(__name__)


class Stages:
    """Plan and run checked stages for :attr:`tasks`, the tasks a plan gave (robot, target,
    pick, drop); recoveries change them (a pick moved, a task given up) as the run goes.
    ``hold_others``: hold the targets not being moved in annuli through every stage (a
    harvest's waiting and delivered targets); otherwise only targets left where they lie."""

    def __init__(self, engine: RunEngine, hold_others: bool = False):
        self.engine = engine
        self.settings = engine.settings
        self.log = engine.log  # the run's records (the engine builds the report from them)
        self.hold_others = hold_others
        #: the sample rectangle the robots may use (µm); set with :meth:`place` once calibrated
        self.area: tuple[float, float, float, float] | None = None
        self.others: list[tuple[float, float, float]] = []  # targets not moved: (x, y, radius µm)
        #: the tasks being carried out: the planner's input, set by the plan; the report's
        #: ``tasks`` is written from them once, when the run ends (``RunEngine.run``)
        self.tasks: list[SwapTask] = []
        self._stage: StagePlan | None = None  # the stage being run
        self._cargo = CargoWatch()
        self._lost_from: dict[int, str] = {}  # target -> why it left its robot (for the report)
        self._caged_where_left: list[tuple[float, float]] = []  # their targets left in the open
        self._traps_at_frame: dict[int, tuple[float, float]] = {}  # traps the last tracked frame saw
        self._robots_px: tuple = ()  # the camera-frame robots tracking goes on from
        # bumped whenever tracking restarts from a fresh detection; a frame tracked from
        # before (in flight across a recovery) is dropped rather than undo the restart
        self._track_epoch = 0
        # the retry limits' own counts (the report's lists only record what happened)
        self._refound: dict[int, int] = {}  # robot -> times caught again after it was lost
        self._recollected: dict[int, int] = {}  # target -> times collected again after it slipped out
        #: trips of several targets (a harvest with capacity > 1), None otherwise: robot id ->
        #: the targets already in its chamber as the stage starts (collected earlier in the
        #: trip); the cargo watch and the chamber checks cover them as well as the task's own
        self.cargo: dict[int, tuple[int, ...]] | None = None
        #: a trip's collect stages: a collect is planned on its own (no transport after it),
        #: the robots in ``holding`` standing still with their cargo
        self.collect_only = False
        self.holding: frozenset[int] = frozenset()

    @property
    def working_area(self) -> tuple[float, float, float, float]:
        """:attr:`area`, once a plan placed it."""
        if self.area is None:
            raise RuntimeError("the working area is not known yet: place() it from the calibration first")
        return self.area

    def place(self, painter: PatternPainter) -> tuple[float, float, float, float]:
        """Set the working area from the engine's calibration and camera model, the
        projector's reach less ``RunSettings.working_margin_um``; returns it (µm)."""
        engine = self.engine
        assert engine.calibration is not None and engine.camera_model is not None  # the engine ran both first
        self.area = working_area_from_calibration(
            engine.calibration.dmd_to_camera, painter.dmd_shape, engine.camera_model, self.settings.working_margin_um
        )
        return self.area

    @property
    def mission(self) -> MissionSettings:
        """The mission planner's settings for this run (speed, carry light; run-in as default)."""
        limit = (
            {} if self.settings.plan_time_limit_s is None else {"plan_time_limit_s": self.settings.plan_time_limit_s}
        )
        return MissionSettings(
            speed_um_s=self.settings.speed_um_s, carry_sprite_value=self.settings.carry_light, **limit
        )

    def reachable(self, targets: list[tuple[float, float]], occ: OccupancyGrid) -> list[int]:
        """Indices of the targets a robot can sit on and reach by a straight run-in."""
        radius = self.settings.robot_shape.outer_radius
        return reachable_targets(targets, occ, radius, self.working_area, run_in_um=self.mission.run_in_factor * radius)

    def pick_offsets(self, targets: list[tuple[float, float]], occ: OccupancyGrid) -> dict[int, tuple[float, float]]:
        """The targets a robot can collect, index -> sit offset (µm; (0, 0): centred on
        it), off-centre up to :attr:`max_sit_offset_um` (:func:`pick_offsets`)."""
        radius = self.settings.robot_shape.outer_radius
        return pick_offsets(
            targets, occ, radius, self.working_area, self.max_sit_offset_um, self.mission.run_in_factor * radius
        )

    @property
    def max_sit_offset_um(self) -> float:
        """How far (µm) a robot's centre may stop short of its target when it collects:
        the target (radius a) then still lies a radius past where the slot meets the
        chamber (at sqrt(R_c² − w²) from the centre), inside the chamber proper. For the
        default cogwheel: 38.8 − 10 = 28.8 µm. (The simulated chamber captures a sphere
        once it is within R_c − a = 37 µm of the centre.)"""
        sh = self.settings.robot_shape
        return max(math.sqrt(sh.chamber_radius**2 - sh.slot_half_width**2) - 2 * self.settings.target_radius_um, 0.0)

    def plan_from(
        self,
        robots: dict[int, tuple[float, float, float]],
        occ: OccupancyGrid,
        stage: str,
        carrying: frozenset[int] = frozenset(),
    ) -> list[StagePlan]:
        """The remaining stages from ``stage`` on, for robots at the given poses;
        ``carrying``: robots that hold their target already and wait through a collect."""
        s = self.settings
        busy = {t.robot for t in self.tasks}
        idle = {k: p for k, p in robots.items() if k not in busy}
        if idle:  # robots without a task stand still, as obstacles to the others
            occ = OccupancyGrid(
                blocked_with_targets(occ, [(x, y, s.robot_shape.outer_radius) for x, y, _ in idle.values()]),
                occ.resolution_um,
                occ.origin_um,
            )
        inputs = (  # the robots of the stage, their tasks and what is in the way
            {k: p for k, p in robots.items() if k in busy},
            self.tasks,
            self.others,
            occ,
            self.working_area,
            s.robot_shape.outer_radius,
            s.target_radius_um,
            self.mission,
        )
        if self.collect_only and stage == "collect":  # one collect stage of a trip
            stages = [plan_collect(*inputs, carrying=frozenset(carrying) | (self.holding & busy))]
        else:
            stages = plan_swap(*inputs, from_stage=stage, carrying=carrying)
        for st in stages:
            for k, (x, y, th) in idle.items():
                st.tracks[k] = PoseTrack(np.array([[0.0, x, y, th]]))
            self._with_holds(st)
        if self.engine.recorder is not None:
            for st in stages:
                self.engine.recorder.log_plan({f"{st.name}/{k}": tr.path.tolist() for k, tr in st.tracks.items()})
        return stages

    def _with_holds(self, st: StagePlan) -> None:
        """Add the annuli every stage keeps: round the targets not moved (``hold_others``),
        or at least round each target left where it lies."""
        if self.hold_others:
            st.hold_always = list(st.hold_always) + [(x, y) for x, y, _ in self.others]
        elif self._caged_where_left:
            st.hold_always = list(st.hold_always) + list(self._caged_where_left)

    async def execute(
        self,
        stages: list[StagePlan],
        first_poses: list[tuple[float, float, float]],
        robots_px,
        look_first: bool = True,
        ran_before: frozenset[str] = frozenset(),
    ) -> None:
        """Hold the robots in their first traps, then run the stages as barriers. In closed
        loop, targets that drifted before collection are re-planned for, and a lost robot
        is re-detected, caught again where it is, and its stage re-planned. ``ran_before``:
        stages of the same task already run by an earlier call (a trip's collects before
        its transport): a recovery that goes back to one keeps the rig's stage where it is,
        as a swap's collecting again in transport does."""
        s = self.settings
        governor = Governor() if s.closed_loop else None
        assert self.engine.scheduler is not None
        self.engine.moving = True
        self.engine.scheduler.governor = governor
        self.engine.scheduler.last_poses = first_poses
        self._restart_tracking(robots_px)
        await self.engine.scheduler.hold(s.settle_s)
        if s.closed_loop and look_first:
            stages = await self._replan_if_drifted(stages)
        try:
            await self._run_stages(stages, governor, ran_before)
        except BaseExceptionGroup as group:  # the task group wraps what its body raised
            if len(group.exceptions) == 1:
                raise group.exceptions[0] from None
            raise

    async def _run_stages(
        self, stages: list[StagePlan], governor: Governor | None, ran_before: frozenset[str] = frozenset()
    ) -> None:
        assert self.engine.scheduler is not None
        entered: set[str] = set()
        async with anyio.create_task_group() as tg:
            if governor is not None:
                tg.start_soon(self._track, governor)
            while stages:
                st = stages[0]
                if not entered:
                    self.engine.machine.transition(State.RUNNING, "plan checked", stage=Stage(st.name))
                elif st.name not in entered and st.name not in ran_before:
                    self.engine.machine.set_stage(Stage(st.name), "previous stage done")
                entered.add(st.name)
                self._stage = st
                self._cargo.reset()
                self.engine.scheduler.interrupt = None  # a verdict on the stage before is stale
                t0 = self.engine.clock.now()  # the run's time: simulated in lockstep
                try:
                    await self.engine.scheduler.run_stage(st)
                    await self._check_chambers(st)
                except (RobotLost, CargoLost) as lost:
                    stages = await self._recover(lost, st)
                    continue
                finally:
                    self._stage = None
                self.log.add(StageRan(st.name, self.engine.clock.now() - t0))
                stages = stages[1:]
            tg.cancel_scope.cancel()

    async def _replan_if_drifted(self, stages: list[StagePlan], tolerance_um: float = 5.0) -> list[StagePlan]:
        """Look again before collecting: a target that moved since detection is re-planned for."""
        _, sample, _ = await self.engine.detect_again()
        moved = []
        tasks = []
        for t in self.tasks:
            near = min(((math.dist(t.pick, (g.x, g.y)), (g.x, g.y)) for g in sample.targets), default=None)
            if near is not None and tolerance_um < near[0] <= 60.0:
                moved.append((t.target, round(near[0], 1)))
                t = replace(t, pick=near[1])
            tasks.append(t)
        if not moved:
            return stages
        log.info("targets drifted, re-planning", moved=moved)
        robots = {k: stages[0].tracks[k].pose_at(0.0) for k in stages[0].tracks}
        planned, self.tasks = self.tasks, tasks
        assert self.engine.occupancy is not None  # run() keeps the first detection's map before it executes
        try:  # debris does not drift: the first detection's map stands
            stages = await self.engine.compute(
                partial(self.plan_from, robots, self.engine.occupancy, "collect"), self.settings.charge_plan_s
            )
        except MissionError as exc:
            self.tasks = planned  # the first plan still holds every target in its annulus
            self.log.add(Replanned({"why": f"target drift; re-plan failed, first plan kept ({exc})", "targets": moved}))
            return stages
        self.log.add(Replanned({"why": "target drift", "targets": moved}))
        return stages

    async def _recover(self, lost: RobotLost | CargoLost, stage: StagePlan) -> list[StagePlan]:
        """A robot fell behind its trap, or a carried target left its chamber: hold,
        look, catch every robot where it is, cage a lost target where it lies, re-plan the
        stage from there (collecting again what was lost), and go on."""
        assert self.engine.scheduler is not None
        self.engine.scheduler.pause()
        # a verdict booked between the tick that raised ``lost`` and this pause is about
        # the same loss; left pending, the next step of this recovery raised it (a busy
        # machine: "a recovery's step failed", the lost target never collected again)
        self.engine.scheduler.interrupt = None
        self.engine.recovering = True
        try:
            return await self._recover_held(lost, stage)
        finally:
            self.engine.recovering = False

    async def _recover_held(self, lost: RobotLost | CargoLost, stage: StagePlan) -> list[StagePlan]:
        assert self.engine.scheduler is not None
        cargo = isinstance(lost, CargoLost)
        self.engine.machine.fault(str(lost), "cargo" if cargo else "tracking")
        own_fault = self.engine.machine.snapshot.last_fault
        if isinstance(lost, CargoLost) and self.cargo:
            # a trip's chamber seen empty: what it collected earlier is out too; from here
            # on it is watched for the target it collects again (the harvest's look after
            # the release finds the others on the way)
            self.cargo.pop(lost.robot, None)
        if isinstance(lost, CargoLost):
            self._lost_from[lost.target] = (
                "not captured in collect" if stage.name == "collect" else "slipped out of its robot in transport"
            )
            event = {
                "kind": "cargo_lost",
                "robot": lost.robot,
                "target": lost.target,
                "state": lost.state,
                "stage": stage.name,
            }
            log.warning("a carried target left its chamber, holding", **event)
            if self.engine.recorder is not None:
                self.engine.recorder.log_event(event)
        elif stage.name == "release" or self._refinds(lost.robot) >= self.settings.max_refinds:
            raise MissionError(f"{lost}; not re-planned in the {stage.name} stage") from lost
        scene, sample, occ = await self.engine.detect_again()
        found = _match_robots(sample, self.engine.scheduler.last_poses, sorted(stage.tracks))
        if found is None:
            seen = [(round(r.x), round(r.y)) for r in sample.robots]
            traps = [(round(x), round(y)) for x, y, _ in self.engine.scheduler.last_poses]
            raise MissionError(
                f"{lost}; not found again after looking (robots seen at {seen}, traps at {traps})"
            ) from lost
        poses = [found[k] for k in sorted(found)]
        self.engine.scheduler.last_poses = poses
        await self.engine.scheduler.hold(self.settings.settle_s)
        from_stage = stage.name
        dropped: list[int] = []
        # after a transport's loss, or a collect that ended with a chamber empty: who lost theirs?
        if stage.name == "transport" or (cargo and stage.name == "collect"):
            force = {lost.robot} if isinstance(lost, CargoLost) and lost.state == "mouth" else set()
            scene, sample, occ, found, dropped = await self._find_lost(lost, scene, sample, occ, found, force, stage)
            if dropped:
                from_stage = "collect"
                log.warning("a robot lost its sphere, collecting it again", robots=dropped)
                picks = [t.pick for t in self.tasks if t.robot in dropped]
                # cage every lost target where it lies at once, so it stops drifting while
                # the collection is planned
                self.engine.scheduler.last_annuli = list(self.engine.scheduler.last_annuli) + picks
                await self.engine.show(
                    self.engine.scheduler.painter.paint(
                        self.engine.scheduler.last_poses, self.engine.scheduler.last_annuli
                    )
                )
                roomy = await self._make_room(dropped, scene, found, stage)
                if roomy is not None:  # the lost ones were looked for again: fresh picks
                    scene, sample, occ, found = roomy
                    scene, sample, occ, found, dropped = await self._find_lost(
                        lost, scene, sample, occ, found, force, stage
                    )
        # debris does not move: the first detection's map stands (a detection mid-run can
        # take a robot's halo or a cluster of targets for debris, and close a drop's run-in)
        plan_occ = occ if self.engine.occupancy is None else self.engine.occupancy
        worn = self._give_up_worn(dropped)
        dropped = [k for k in dropped if k not in worn]
        if not self.tasks:
            raise MissionError(f"{lost}; every target left given up") from lost
        # a collect that ended with a chamber empty goes on as a transport would: the robots
        # that hold theirs set off once the others have collected theirs again
        go_on = "transport" if cargo and stage.name == "collect" else stage.name
        stages, dropped = await self.engine.compute(
            partial(self._plan_after_loss, found, plan_occ, go_on, dropped, worn), self.settings.charge_plan_s
        )
        from_stage = "collect" if dropped else go_on  # a robot left out collects nothing
        self._track_from(scene, found)
        why = f"{lost}; collecting it again" if cargo and dropped else str(lost)
        self.log.add(Replanned({"why": why, "stage": stage.name, "from_stage": from_stage, "robot": lost.robot}))
        if isinstance(lost, RobotLost):
            self._refound[lost.robot] = self._refound.get(lost.robot, 0) + 1
        else:
            self._recollected[lost.target] = self._recollected.get(lost.target, 0) + 1
        if isinstance(lost, CargoLost):
            self.log.add(
                Recollected(
                    {"robot": lost.robot, "target": lost.target, "state": lost.state, "collected_again": bool(dropped)}
                )
            )
        await self._end_recovery(own_fault)
        return stages

    async def _find_lost(
        self,
        lost: RobotLost | CargoLost,
        scene: Scene,
        sample: Scene,
        occ: OccupancyGrid,
        found: dict[int, tuple[float, float, float]],
        force: set[int],
        stage: StagePlan,
    ) -> tuple[Scene, Scene, OccupancyGrid, dict[int, tuple[float, float, float]], list[int]]:
        """Which robots lost their targets, and where those lie (:meth:`_collect_again`);
        a lost target nowhere in view is most likely under its robot's body (it slipped
        out behind, or a step aside left it there): step that robot on and look again,
        once. Returns ``(scene, sample, occupancy, found, dropped)``; raises the run's
        error when the target is still not seen."""
        try:
            return scene, sample, occ, found, self._collect_again(sample, found, force)
        except TargetNotSeen as unseen:
            moved = await self._uncover(unseen.task.robot, scene, found, stage)
            if moved is None:
                raise self._never_seen(unseen) from lost
            scene, sample, occ, found = moved
            try:
                return scene, sample, occ, found, self._collect_again(sample, found, force)
            except TargetNotSeen as still:
                raise self._never_seen(still) from lost

    def _refinds(self, robot: int) -> int:
        """How often ``robot`` was caught again after it was lost (cargo losses aside)."""
        return self._refound.get(robot, 0)

    def _give_up_worn(self, dropped: list[int]) -> list[int]:
        """Give up the targets of the ``dropped`` robots that were already collected again
        ``max_recollects`` times (a sphere that keeps slipping out: rough, sticky, or a
        chamber that does not hold it): each stays caged where it now lies, reported
        undelivered, and its robot is left out so the others still deliver. Returns those
        robots."""
        worn = []
        for k in dropped:
            task = next(t for t in self.tasks if t.robot == k)
            times = self._recollected.get(task.target, 0)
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
        assert self.engine.scheduler is not None
        last = self.engine.machine.snapshot.last_fault
        if self.engine.machine.state is State.HOLDING and last is not own_fault:
            await self.engine.operator_resumed(last.reason if last else "a fault")
        if self.engine.machine.state is State.HOLDING:
            self.engine.machine.transition(State.RUNNING, "robot caught again, stage re-planned")
        self.engine.scheduler.resume()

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
        tried_off_centre: set[int] = set()
        while True:
            # the robots that still carry theirs wait where they are while the others collect
            carrying = frozenset(t.robot for t in self.tasks if t.robot not in dropped)
            try:
                if dropped:
                    return aside + self.plan_from(found, occ, "collect", carrying), dropped
                if self.collect_only and stage != "collect":
                    # a trip's collect that ended with every chamber holding something: the
                    # trip goes on from the harvest's look, not to the drops from here
                    return aside, dropped
                return aside + self.plan_from(found, occ, stage), dropped
            except MissionError as exc:
                tasked = {t.robot for t in self.tasks}
                stuck = [k for k in exc.robots if k in tasked]
                if not stuck or len(stuck) == len(tasked):
                    raise
                # a target that lies where no robot can sit centred on it (pushed against
                # debris, another target or the edge by a capture that failed) is tried
                # once more from an off-centre sit before its robot is left out
                off_centre = [
                    k
                    for k in stuck
                    if (k in dropped or stage == "collect")
                    and k not in tried_off_centre
                    and self._sit_off_centre(k, occ)
                ]
                tried_off_centre.update(stuck)
                if off_centre:
                    log.info("collecting again from off-centre sits", robots=off_centre, error=str(exc))
                    continue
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

    def _sit_off_centre(self, robot: int, occ: OccupancyGrid) -> bool:
        """Give ``robot``'s task an off-centre sit (:meth:`pick_offsets`) when its target,
        where it now lies, has one and no centred sit; True when the task was changed."""
        task = next(t for t in self.tasks if t.robot == robot)
        if task.sit_offset_um != (0.0, 0.0):
            return False
        near = [(x, y) for x, y, _ in self.others] + [t.pick for t in self.tasks if t.robot != robot]
        offset = self.pick_offsets([task.pick, *near], occ).get(0)
        if offset is None or offset == (0.0, 0.0):
            return False
        self.tasks = [replace(t, sit_offset_um=offset) if t.robot == robot else t for t in self.tasks]
        return True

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
        reach = (self.mission.run_in_factor + 3.0) * r  # run-in start, its robot, a way past it
        ends = [t.drop for t in self.tasks] + [t.pick for t in self.tasks if t.robot in dropped]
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
                self.working_area,
                r,
                self.mission,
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
        task = next(t for t in self.tasks if t.robot == robot)
        self.tasks = [t for t in self.tasks if t.robot != robot]
        if self.cargo:  # a trip's robot left out is watched no more
            self.cargo.pop(robot, None)
        self.log.add(GivenUp(task, why))
        if caged_at_pick:
            self._caged_where_left.append(task.pick)
            self.others = list(self.others) + [(*task.pick, self.settings.target_radius_um)]
        lost = self._lost_from.get(task.target)
        self._lost_from[task.target] = f"{lost}; {why}" if lost else why

    def _track_from(self, scene: Scene, found: dict[int, tuple[float, float, float]]) -> None:
        """Track the robots on from where they were caught again, with no lag remembered."""
        assert self.engine.scheduler is not None
        assert self.engine.camera_model is not None  # a detection came first
        if self.engine.scheduler.governor is not None:
            self.engine.scheduler.governor.clear()
        self._restart_tracking(_match_robots_px(scene, self.engine.camera_model, found))

    def _restart_tracking(self, robots_px) -> None:
        """Track on from these camera-frame robots; a frame still being tracked is dropped."""
        self._robots_px = tuple(robots_px)
        self._traps_at_frame = {}
        self._track_epoch += 1

    def _never_seen(self, unseen: TargetNotSeen) -> MissionError:
        """Book a lost target that was looked for and not found; the error that ends the run."""
        t = unseen.task
        self.log.add(
            NotDelivered(
                {
                    "target": t.target,
                    "robot": t.robot,
                    "goal": [round(v, 1) for v in t.drop],
                    "seen_at": None,
                    "error_um": None,
                    "why": "lost from view: it left its robot in transport and was not seen again",
                }
            )
        )
        return MissionError(str(unseen))

    async def _uncover(self, robot: int, scene: Scene, found: dict[int, tuple[float, float, float]], stage: StagePlan):
        """A target that left its robot and is nowhere in view lies under the robot's body
        (it slipped out behind, the robot went on over it). Step that robot one radius on,
        the way its trap was going (or to a side, where that is not clear), the others
        held where they stand, and look again: ``(scene, sample, occupancy, found)``, or
        None when no step is clear."""
        assert self.engine.scheduler is not None and self.engine.occupancy is not None
        r = self.settings.robot_shape.outer_radius
        x, y, th = found[robot]
        tau = self.engine.scheduler.run_time_s
        track = stage.tracks[robot]
        ahead = np.subtract(track.pose_at(tau + 1.0)[:2], track.pose_at(tau)[:2])
        way = math.atan2(ahead[1], ahead[0]) if np.hypot(*ahead) > 1.0 else th
        others = [p[:2] for k, p in found.items() if k != robot]
        for turn in (0.0, math.pi / 4, -math.pi / 4, math.pi / 2, -math.pi / 2):
            end = (x + r * math.cos(way + turn), y + r * math.sin(way + turn))
            if clear_step((x, y), end, others, r, self.engine.occupancy, self.working_area):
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
        assert self.engine.scheduler is not None and self.engine.occupancy is not None
        r = self.settings.robot_shape.outer_radius
        res = self.engine.occupancy.resolution_um
        need = 2 * r + 4 * res  # centre to centre: a robot at the pick, clear of the one beside it
        picks = [t.pick for t in self.tasks if t.robot in dropped]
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
                if clear_step((x, y), end, others, r, self.engine.occupancy, self.working_area, gap_um=5.0):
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
        assert self.engine.scheduler is not None
        self.engine.machine.update_progress(
            progress, **{progress_key: {str(k): [round(v, 1) for v in e] for k, e in moves.items()}}
        )
        tracks = {k: PoseTrack(np.array([[0.0, *p]])) for k, p in found.items()}
        for k, end in moves.items():
            x, y, th = found[k]
            step_s = math.dist((x, y), end) / self.settings.speed_um_s
            tracks[k] = PoseTrack(np.array([[0.0, x, y, th], [step_s, *end, th]]))
        step = StagePlan(
            progress_key, tracks, hold_always=list(self.engine.scheduler.last_annuli), sprite_value=stage.sprite_value
        )
        self._stage = step  # no cargo is watched on a step
        self._track_from(scene, found)
        self.engine.scheduler.interrupt = None
        self.engine.scheduler.resume()
        try:
            await self.engine.scheduler.run_stage(step)
        except (RobotLost, CargoLost) as exc:
            log.warning("a recovery's step failed", step=progress_key, error=str(exc))
            return None
        finally:
            self.engine.scheduler.pause()
            self._stage = stage
            self.engine.machine.update_progress(f"{progress} done", **{progress_key: None})
        scene, sample, occ = await self.engine.detect_again()
        again = _match_robots(sample, self.engine.scheduler.last_poses, sorted(stage.tracks))
        if again is None:
            return None
        self.engine.scheduler.last_poses = [again[k] for k in sorted(again)]
        await self.engine.scheduler.hold(self.settings.settle_s)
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
        busy = [t.robot for t in self.tasks]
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
        for t in self.tasks:
            if t.robot in carried:
                tasks.append(replace(t, pick=carried[t.robot], sit_offset_um=(0.0, 0.0)))
                continue
            near = min(free, key=lambda p: math.dist(p, found[t.robot][:2]), default=None)
            if near is None or math.dist(near, found[t.robot][:2]) > 6 * self.settings.robot_shape.outer_radius:
                raise TargetNotSeen(t, found[t.robot], seen=seen, free=free)
            free.remove(near)
            tasks.append(replace(t, pick=near, sit_offset_um=(0.0, 0.0)))  # collected again, centred
        self.tasks = tasks
        return dropped

    async def _track(self, governor: Governor) -> None:
        """Refresh robot positions from the camera for the closed loop."""
        cam = self.engine.camera_model
        assert cam is not None  # tracking starts once a detection placed the camera
        period = 1.0 / self.settings.tracking_hz
        while True:
            # the traps the frame is taken under: a lag is measured against these, not the
            # traps of when the tracker is done (they moved on meanwhile)
            traps = dict(self.engine.scheduler.last_traps) if self.engine.scheduler is not None else {}
            stage = self._stage
            sched = self.engine.scheduler
            t = (sched.clock if sched is not None else self.engine.clock).now()  # the governor's time
            try:
                frame = await self.engine.snap()
            except DeviceError as exc:  # camera fault: hold every trap, wait for the camera
                await self.engine.hold_for_camera(exc)
                continue
            if self.engine.scheduler is not None and self.engine.scheduler.paused:
                # held (a recovery looks and re-plans, or an operator paused): the robots
                # are caught again from a fresh detection before anything moves
                await self.engine.clock.sleep(period)
                continue
            epoch = self._track_epoch
            carrying = self._carrying(stage)
            robots_px = self._predicted(self._robots_px, traps)
            result, cargo = await self.engine.compute(
                partial(self._track_frame, frame, robots_px, carrying), self.settings.charge_track_s
            )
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
            await self.engine.clock.sleep(period)

    def _predicted(self, robots_px, traps: dict[int, tuple[float, float]]):
        """Where to look for each robot in the next frame: where it was last seen, moved
        on as far as its trap moved since. On a busy machine frames come late, and a robot
        that follows its trap could otherwise have left the tracker's search window."""
        before, self._traps_at_frame = self._traps_at_frame, dict(traps)
        cam = self.engine.camera_model
        out = []
        for r in robots_px:
            a, b = before.get(r.id), traps.get(r.id)
            if a is None or b is None or cam is None:
                out.append(r)
                continue
            (x0, y0), (x1, y1) = cam.sample_to_camera(np.array([a, b]))
            out.append(replace(r, x=r.x + float(x1 - x0), y=r.y + float(y1 - y0)))
        return tuple(out)

    def _carrying(self, stage: StagePlan | None) -> dict[int, tuple[int, ...]]:
        """Robot id -> the targets it carries through ``stage``: in transport, all it
        holds; in a trip's collect, what it collected earlier in the trip (its chamber
        is meant to fill in collect and to empty in release)."""
        if stage is None or not self.settings.watch_cargo:
            return {}
        if stage.name == "transport":
            return self._to_hold(stage)
        if stage.name == "collect" and self.cargo:
            tasked = {t.robot for t in self.tasks}
            return {k: ts for k, ts in self.cargo.items() if ts and k in stage.tracks and k in tasked}
        return {}

    def _to_hold(self, stage: StagePlan) -> dict[int, tuple[int, ...]]:
        """Robot id -> the targets its chamber must hold once ``stage`` has ended: every
        tasked robot's of a collect or a transport, with what it carried in already on a
        trip of several (a release empties the chamber)."""
        if stage.name not in ("collect", "transport") or not self.settings.watch_cargo:
            return {}
        cargo = self.cargo or {}
        out = {t.robot: tuple(dict.fromkeys((*cargo.get(t.robot, ()), t.target))) for t in self.tasks}
        return {k: ts for k, ts in out.items() if k in stage.tracks}

    async def _check_chambers(self, stage: StagePlan, frames: int = 3) -> None:
        """At the end of a collect and of a transport, with every robot standing still,
        look into each tasked robot's chamber on ``frames`` fresh frames: a target held in
        fewer than half of them is lost (:class:`CargoLost`, and the usual recovery
        collects it again). After a collect this catches a capture that failed (the target
        pushed aside by the run-in, or left at the mouth) before the robot sets off with an
        empty chamber; at the drop, a sphere that slipped under its robot 100 µm before the
        run-in, unnoticed by the per-frame watch (5 robots, seed 405), instead of an empty
        chamber being released."""
        carrying = self._to_hold(stage)
        if not carrying or not self.settings.closed_loop or not self._robots_px or self.engine.aborted:
            return  # an aborted stage stopped short: its chambers say nothing
        held: dict[int, int] = {}
        last: dict[int, CargoSeen] = {}
        for _ in range(frames):
            frame = await self.engine.snap()
            _, cargo = await self.engine.compute(
                partial(self._track_frame, frame, self._robots_px, carrying), self.settings.charge_track_s
            )
            for seen in cargo:
                last[seen.robot] = seen
                held[seen.robot] = held.get(seen.robot, 0) + (seen.state == "held")
        lost = [k for k in sorted(carrying) if 2 * held.get(k, 0) < frames]
        if not lost or self.engine.aborted:
            return
        seen = last.get(lost[0], CargoSeen(lost[0], "gone"))
        log.warning(f"a target is not in its robot's chamber at the end of {stage.name}", robots=lost)
        raise CargoLost(lost[0], carrying[lost[0]][-1], seen.state, self._seen_at(seen))

    def _seen_at(self, seen: CargoSeen) -> tuple[float, float] | None:
        """Where (sample µm) the first sphere of a chamber verdict was seen, if any."""
        if not seen.spheres or self.engine.camera_model is None:
            return None
        x, y = self.engine.camera_model.camera_to_sample(np.array(seen.spheres[0]))
        return float(x), float(y)

    def _track_frame(self, frame: np.ndarray, robots_px, carrying: Mapping[int, tuple[int, ...]]):
        """Track the robots, then check the chamber of each carrying robot (off the loop)."""
        result = track_robots(frame, robots_px, TrackingParams())
        params = CargoParams(shape=self.settings.robot_shape, pixel_size_um=self.settings.pixel_size_um)
        cargo = [
            chamber_spheres(frame, r, params) for r in result.robots if r.id in carrying and r.id not in result.lost
        ]
        return result, cargo

    def _watch(self, cargo, carrying: Mapping[int, tuple[int, ...]]) -> None:
        """Book the cargo verdicts; a target not held for a few frames in a row stops the
        stage at its next tick (:class:`CargoLost`), so the run can collect it again."""
        if self.engine.scheduler is None or self.engine.scheduler.paused or self.engine.scheduler.interrupt is not None:
            return
        for seen in cargo:
            if self._cargo.see(seen):
                self.engine.scheduler.interrupt = CargoLost(
                    seen.robot, carrying[seen.robot][-1], seen.state, self._seen_at(seen)
                )
                self._cargo.reset()
                return

    def _explain_undelivered(self, final: Scene, missed: list[int]) -> None:
        """For each target not delivered: which, where it was last seen, and why."""
        booked = self.log.so_far()
        by_target = {t.target: t for t in [*self.tasks, *booked.given_up]}
        seen = [(t.x, t.y) for t in final.targets]
        listed = {d["target"] for d in booked.undelivered_detail}
        for target in list(missed) + [i for i in booked.undelivered if i not in missed]:
            if target in listed:
                continue
            task = by_target.get(target)
            goal = task.drop if task is not None else None
            where = None
            if task is not None and seen:
                # the nearest seen target to the robot's route, not already delivered
                done = [p for k, p in booked.detected_final.items() if k not in missed]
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
            self.log.add(
                NotDelivered(
                    {
                        "target": target,
                        "robot": task.robot if task is not None else None,
                        "goal": [round(v, 1) for v in goal] if goal is not None else None,
                        "seen_at": [round(v, 1) for v in where] if where is not None else None,
                        "error_um": (
                            round(math.dist(where, goal), 1) if where is not None and goal is not None else None
                        ),
                        "why": why,
                    }
                )
            )

    def score(self, final: Scene) -> Scored:
        """After the closing look (``final``, sample µm; its :class:`ClosingLook` booked):
        the run is ok when every task's target lies within ``delivered_within_um`` of its
        drop and none was given up; otherwise each one not delivered is explained. The
        verdict is booked and returned."""
        booked, s = self.log.so_far(), self.settings
        missed = [
            t.target
            for t in self.tasks
            if math.dist(booked.detected_final.get(t.target, (math.inf, math.inf)), t.drop) > s.delivered_within_um
        ]
        if not missed and not booked.undelivered:
            verdict = Scored(ok=True)
        else:
            self._explain_undelivered(final, missed)
            detail = self.log.so_far().undelivered_detail
            log.error("run ended without every delivery", undelivered=detail)
            if self.engine.recorder is not None:
                self.engine.recorder.log_event({"kind": "undelivered", "targets": detail})
            verdict = Scored(ok=False, error="; ".join(_describe(d) for d in detail))
        self.log.add(verdict)
        return verdict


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
