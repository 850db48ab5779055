"""How a run ended travels as values: the report's outcome, an abort as its own exception
(not a planning error), the run index storing outcomes from the enum, and a missing
run-in as its own planning error (the harvest retries on it, and only on it)."""

from __future__ import annotations

from pathlib import Path

import anyio
import numpy as np
import pytest
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.outcomes import Aborted, Outcome
from oetdm.daemon.run_index import OUTCOMES, RunIndex, RunIndexError
from oetdm.daemon.run_log import RunReport
from oetdm.daemon.state import StateMachine
from oetdm.pipeline.mission import MissionError, NoRunIn, _approach_points
from oetdm.pipeline.scene import OccupancyGrid


def test_a_report_says_how_the_run_ended():
    assert RunReport("r", ok=True).outcome is Outcome.OK
    assert RunReport("r", ok=False, error="target 3: slipped").outcome is Outcome.FAILED
    # an abort is an abort whatever its message says, and a failure is not one because
    # its message begins with the word
    assert RunReport("r", ok=False, error="wrong sample", aborted=True).outcome is Outcome.ABORTED
    assert RunReport("r", ok=False, error="aborted? no: planning failed").outcome is Outcome.FAILED


def test_an_abort_at_a_checkpoint_is_not_a_planning_error_and_ends_the_run_as_aborted():
    run = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]  # no device is touched
    run.check_abort("calibration")  # no abort yet: nothing happens
    run.abort()
    with pytest.raises(Aborted) as caught:
        run.check_abort("calibration")
    assert not isinstance(caught.value, MissionError) and caught.value.during == "calibration"
    anyio.run(run.end_held, str(caught.value), True)
    report = run.log.so_far()
    assert report.outcome is Outcome.ABORTED and report.error == "aborted during calibration"


def test_the_run_index_keeps_outcomes_from_the_enum(tmp_path: Path):
    assert set(OUTCOMES) == {o.value for o in Outcome} - {"running"}
    with RunIndex(tmp_path / "runs.sqlite") as index:
        index.begin("a")
        index.finish("a", Outcome.ABORTED)
        index.begin("b")
        with pytest.raises(RunIndexError, match="outcome"):
            index.finish("b", Outcome.RUNNING)
        index.finish("b", "ok")
        assert [(r.run_id, r.outcome) for r in index.runs()] == [("a", "aborted"), ("b", "ok")]
        assert [r.run_id for r in index.runs(Outcome.ABORTED)] == ["a"]


def test_a_drop_walled_in_by_debris_is_a_missing_run_in():
    blocked = np.zeros((200, 200), bool)
    yy, xx = np.mgrid[0:200, 0:200] * 5.0
    ring = np.hypot(xx - 500.0, yy - 500.0)
    blocked[(ring > 40.0) & (ring < 55.0)] = True
    occ = OccupancyGrid(blocked, 5.0)
    with pytest.raises(NoRunIn, match="no clear straight run-in to the drop at \\(500, 500\\)") as caught:
        _approach_points({0: (500.0, 500.0)}, 130.0, blocked, occ, 100.0, (0.0, 0.0, 1000.0, 1000.0))
    assert caught.value.robots == (0,)
