"""The ``calibrate`` task as a plan for the run engine: the dot sequence, the fit, kept.

``await engine.run(CalibrateRun(engine, save_to=path))``: the engine's calibration step
(:meth:`oetdm.daemon.engine.RunEngine.calibrate`: project the dots, fit camera <-> DMD,
refuse a poor fit), then the fit saved for the rig to load and the rig idle. A
calibration that fails puts the rig on hold with ``calibration failed: ...`` (fault
source ``calibrate``) and keeps nothing; an operator's abort ends it at the next frame.
"""

from __future__ import annotations

from pathlib import Path

from oetdm.daemon.engine import RunEngine
from oetdm.daemon.outcomes import Aborted
from oetdm.daemon.run_log import Ended, Scored
from oetdm.daemon.state import State
from oetdm.pipeline.calibration import Calibration
from oetdm.pipeline.mission import SwapTask


class CalibrateRun:
    """Calibrate ``engine``'s rig; the fit in :attr:`calibration` once done (saved to
    ``save_to`` when given)."""

    def __init__(self, engine: RunEngine, save_to: Path | None = None):
        self.engine = engine
        self.save_to = save_to
        self.calibration: Calibration | None = None  # the fit, once it passed

    async def work(self) -> None:
        """Calibrate, keep the fit, go idle; a failure holds the rig with the reason."""
        engine = self.engine
        try:
            calibration = await engine.calibrate()
            if self.save_to is not None:
                calibration.save(self.save_to)
        except Aborted:
            raise  # the engine ends an aborted run
        except Exception as exc:
            error = f"calibration failed: {exc}"
            engine.log.add(Ended(error))
            engine.machine.fault(error, "calibrate")
            return
        self.calibration = engine.calibration = calibration
        engine.log.add(Scored(ok=True))
        engine.machine.transition(State.IDLE, "calibrated")

    @property
    def tasks(self) -> list[SwapTask]:
        """A calibration moves no target."""
        return []
