"""Building a rig's drivers from its configuration: the real devices, or their twins.

``open_rig(config, world=None)`` returns a :class:`Rig` whose devices are not yet opened
(in sim mode the simulated stage controller is already listening, so the driver has its
address); ``async with rig:`` opens every device and closes them in reverse order,
stopping the simulated controller last. In sim mode every device talks to the same :class:`sim.world.World`
(``world`` or a fresh empty one from ``[rig] seed``), guarded by one lock.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import TYPE_CHECKING, Any

from oetdm.devices.camera import MMCamera, twin_camera
from oetdm.devices.config import RigConfig
from oetdm.devices.field import U2761A, U2761ATwin
from oetdm.devices.health import DeviceHealth
from oetdm.devices.projector import DirectProjector, ProjectorTwin, WindowProjector, choose_headless
from oetdm.devices.protocols import Camera, FieldGenerator, Projector, Stage
from oetdm.devices.realtime import request_fifo_priority
from oetdm.devices.stage import ProScanStage, ProScanTwin, ProScanTwinSettings

if TYPE_CHECKING:
    from collections.abc import Callable

    from oetdm.sim.clock import LockstepWorld, RealTimeWorld
    from oetdm.sim.world import World


@dataclass
class Rig:
    """The drivers of one rig, and in sim mode the twins behind them (``twins`` by kind)."""

    config: RigConfig
    camera: Camera
    projector: Projector
    stage: Stage
    field: FieldGenerator | None = None
    world: World | None = None
    world_lock: threading.RLock = dc_field(default_factory=threading.RLock)
    twins: dict[str, Any] = dc_field(default_factory=dict)

    @property
    def devices(self) -> list[Any]:
        return [d for d in (self.stage, self.camera, self.projector, self.field) if d is not None]

    def health(self) -> dict[str, DeviceHealth]:
        return {d.name: d.health() for d in self.devices}

    async def open(self) -> None:
        opened = []
        try:
            for d in self.devices:
                await d.open()
                opened.append(d)
        except BaseException:
            for d in reversed(opened):
                await d.close()
            self._stop_twins()
            raise

    async def close(self) -> None:
        for d in reversed(self.devices):
            await d.close()
        self._stop_twins()

    def _stop_twins(self) -> None:
        twin = self.twins.get("stage")
        if twin is not None:
            twin.close()

    async def __aenter__(self) -> Rig:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


#: SCHED_FIFO priority of the simulated world's physics thread: above every ordinary thread
#: of the machine, below the pattern ticks (10). A sample's physics does not wait for a CPU;
#: a physics thread that did fell seconds behind on a busy machine and the world lost that
#: time, which the robots felt as trap jumps (cargo slipped out, robots left their traps).
PHYSICS_PRIORITY = 5


def start_world(world: World, lock: threading.RLock) -> RealTimeWorld:
    """The simulated rig's world stepped in real time on a thread of its own at
    :data:`PHYSICS_PRIORITY` (best effort: without the right to it, an ordinary thread;
    ``thread_set_up_as`` says which). Stop it with ``.stop()``."""
    from oetdm.sim.clock import RealTimeWorld

    return RealTimeWorld(world, lock=lock, thread_setup=lambda: request_fifo_priority(PHYSICS_PRIORITY)).start()


def start_lockstep_world(world: World, lock: threading.RLock, now: Callable[[], float]) -> LockstepWorld:
    """The simulated rig's world in lockstep with the clock ``now`` (s; the daemon's
    simulated time): no thread, stepped to ``now`` whenever a twin touches it. Stop it with
    ``.stop()``."""
    from oetdm.sim.clock import LockstepWorld

    return LockstepWorld(world, now, lock=lock).start()


def open_rig(config: RigConfig, world: World | None = None) -> Rig:
    """The rig's drivers: real ones, or with ``config.sim`` the twins on ``world``."""
    if config.sim:
        return _sim_rig(config, world)
    return Rig(
        config=config,
        camera=MMCamera(config.camera, name="camera"),
        projector=WindowProjector(config.projector, name="projector"),
        stage=ProScanStage(config.stage, name="stage"),
        field=U2761A(config.field, name="field") if config.field is not None else None,
    )


def _sim_rig(config: RigConfig, world: World | None) -> Rig:
    from oetdm.sim.render import Renderer
    from oetdm.sim.world import Layout, World

    world = world if world is not None else World(Layout(), seed=config.rig.seed)
    # The camera's view of the projected light is a per-pixel map that takes a second or
    # more to build; built here, the first lit frame does not outlast the snap timeout.
    _ = world.optics.camera_remap
    lock = threading.RLock()
    s = config.stage
    stage_twin = ProScanTwin(
        world,
        ProScanTwinSettings(
            full_speed_um_s=s.full_speed_um_s,
            full_accel_um_s2=s.full_accel_um_s2,
            speed_percent=s.speed_percent,
            accel_percent=s.accel_percent,
            steps_per_um=s.steps_per_um,
            travel_um=s.travel_um,
        ),
        transport=config.rig.stage_transport,
        world_lock=lock,
    )
    stage_url = stage_twin.start()
    camera, camera_twin = twin_camera(
        world,
        Renderer(world, seed=config.rig.seed),
        dataclasses.replace(config.camera, config_file=None),
        world_lock=lock,
    )
    projector = _sim_projector(config, world, lock)
    field_gen = U2761ATwin(config.field) if config.field is not None else None
    twins: dict[str, Any] = {"stage": stage_twin, "camera": camera_twin, "projector": projector}
    if field_gen is not None:
        twins["field"] = field_gen
    return Rig(
        config=config,
        camera=camera,
        projector=projector,
        stage=ProScanStage(dataclasses.replace(s, url=stage_url), name="stage", simulated=True),
        field=field_gen,
        world=world,
        world_lock=lock,
        twins=twins,
    )


def _sim_projector(config: RigConfig, world: World, lock: threading.RLock) -> Any:
    choices: dict[str, bool | None] = {"egl": True, "display": False, "none": None}
    choice = choices[config.rig.gl] if config.rig.gl in choices else choose_headless()  # else "auto"
    if choice is False and not os.environ.get("DISPLAY"):
        choice = None
    if choice is None:
        return DirectProjector(world, reason=f"gl = {config.rig.gl!r} found no GL", world_lock=lock)
    return ProjectorTwin(world, config.projector, world_lock=lock, headless=choice)
