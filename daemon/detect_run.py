"""The ``detect`` task as a plan for the run engine: one look at the sample.

``await engine.run(DetectRun(engine))``: the rig detecting, the engine's detection step
(:meth:`oetdm.daemon.engine.RunEngine.detect`: one unlit frame; robots, targets, debris in
camera px and in the sample frame), the rig idle again whatever happened. What it saw is
in :attr:`DetectRun.scenes`; a look that failed leaves it None and keeps what stopped it
in :attr:`DetectRun.failure`, for the caller to raise (the rig is not held: nothing moved).
"""

from __future__ import annotations

from oetdm.daemon.engine import RunEngine
from oetdm.daemon.run_log import Scored
from oetdm.daemon.state import State
from oetdm.pipeline.mission import SwapTask
from oetdm.pipeline.scene import Scene


class DetectRun:
    """One detection on ``engine``'s rig, outside any run of robots."""

    def __init__(self, engine: RunEngine, reason: str = "detect command"):
        self.engine = engine
        self.reason = reason
        self.scenes: tuple[Scene, Scene] | None = None  # (camera px, sample µm), once seen
        self.failure: Exception | None = None  # what stopped the look, if anything did

    async def work(self) -> None:
        """Look once; the rig idle afterwards."""
        engine = self.engine
        engine.machine.transition(State.DETECTING, self.reason)
        try:
            scene, sample, _ = await engine.detect()
        except Exception as exc:  # the caller's to report; nothing moved, nothing to hold
            self.failure = exc
            return
        finally:
            engine.machine.transition(State.IDLE, "detected")
        self.scenes = (scene, sample)
        engine.log.add(Scored(ok=True))

    @property
    def tasks(self) -> list[SwapTask]:
        """A look moves no target."""
        return []
