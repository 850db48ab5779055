"""Calibrate and detect as plans the run engine carries out (``daemon/calibrate_run.py``,
``daemon/detect_run.py``), on the simulated rig: what each leaves behind, and how each
ends when its step fails."""

from __future__ import annotations

import anyio
import numpy as np
from oetdm.daemon.calibrate_run import CalibrateRun
from oetdm.daemon.detect_run import DetectRun
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run import RunSettings
from oetdm.daemon.state import State, StateMachine
from oetdm.devices.config import parse_rig_config
from oetdm.devices.errors import DeviceError
from oetdm.devices.rig import open_rig, start_world
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World


def _on_rig(make_plan, settings: RunSettings = RunSettings(), broken_camera: bool = False):
    """Run the plan ``make_plan(engine)`` builds on a simulated rig; (plan, report, machine, states)."""
    world = World(random_layout(3, n_robots=2, n_spheres=4, debris="low"), seed=3)
    config = parse_rig_config({"rig": {"name": "look", "sim": True, "seed": 3, "gl": "none"}}, source="<test>")
    rig = open_rig(config, world)
    machine = StateMachine()
    states: list[str] = []
    machine.add_listener(lambda ev, snap: states.append(snap.state.value))

    async def main():
        async with rig:
            physics = start_world(world, rig.world_lock)
            try:
                if broken_camera:

                    async def snap(*args, **kwargs):
                        raise DeviceError("camera: no frame within 2 s")

                    rig.camera.snap = snap  # type: ignore[method-assign]
                engine = RunEngine(rig, machine, settings)
                plan = make_plan(engine)
                return plan, await engine.run(plan)
            finally:
                physics.stop()

    plan, report = anyio.run(main)
    return plan, report, machine, states


def test_the_detect_plan_looks_once_and_leaves_the_rig_idle():
    plan, report, machine, states = _on_rig(DetectRun)
    assert plan.scenes is not None and plan.failure is None
    scene, sample = plan.scenes
    assert len(scene.robots) == 2 and len(sample.robots) == 2
    assert report.ok and report.detect_s is not None and report.tasks == []
    assert states == ["detecting", "idle"] and machine.state is State.IDLE


def test_a_detect_plan_whose_camera_fails_keeps_the_failure_and_does_not_hold_the_rig():
    plan, report, machine, states = _on_rig(DetectRun, broken_camera=True)
    assert plan.scenes is None and isinstance(plan.failure, DeviceError)
    assert not report.ok and machine.state is State.IDLE and "holding" not in states


def test_a_refused_calibration_holds_the_rig_with_the_reason_and_keeps_nothing(tmp_path):
    saved = tmp_path / "calibration.json"
    plan, report, machine, _ = _on_rig(
        lambda engine: CalibrateRun(engine, save_to=saved), RunSettings(max_calibration_rms_px=1e-6)
    )
    assert plan.calibration is None and not saved.exists() and not report.ok
    fault = machine.snapshot.last_fault
    assert machine.state is State.HOLDING and fault is not None and fault.source == "calibrate"
    assert fault.reason.startswith("calibration failed: calibration residual"), fault.reason


class _LookThenWait:
    """A plan that takes the first look and then waits ``wait_s`` of world time, as a long
    plan would, before its closing look; what the world did meanwhile is kept."""

    tasks: list = []

    def __init__(self, engine: RunEngine, wait_s: float = 12.0):
        self.engine, self.wait_s = engine, wait_s
        self.targets: list[tuple[float, float]] = []
        self.caged = None
        self.moved_um = None

    async def work(self) -> None:
        look = await self.engine.look_to_move()
        world, lock = self.engine.rig.world, self.engine.rig.world_lock
        with lock:
            start, t0 = world.sph_xy.copy(), world.t_s
        while True:  # simulated time: the world's own clock, however busy the machine is
            with lock:
                if world.t_s - t0 >= self.wait_s:
                    break
            await anyio.sleep(0.05)
        self.targets = [(t.x, t.y) for t in look.sample.targets]
        with lock:
            seen = [int(np.argmin(np.hypot(*(start - p).T))) for p in self.targets]
            self.caged = world._caged(world.sph_xy[seen])
            self.moved_um = np.hypot(*(world.sph_xy[seen] - start[seen]).T)
        await self.engine.closing_look([])


def test_the_targets_are_caged_where_they_were_seen_while_the_plan_is_made():
    """Between the first look and the first move (a plan takes seconds, tens of seconds on
    a busy machine) every target sits in an annulus where the look saw it: none drifts
    off, none is drawn into a robot's chamber."""
    plan, report, machine, _ = _on_rig(_LookThenWait)
    assert len(plan.targets) == 4 and machine.state is State.IDLE, report.error
    assert plan.caged.all(), plan.caged
    # each settles into its annulus: as far as it drifted, unlit, while the look was taken
    # and detected (3.03 µm once beside a busy test run); free, they drift off for good
    assert plan.moved_um.max() < 5.0, plan.moved_um
