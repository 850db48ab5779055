"""The run log: steps book records, the report is built from them once and not changed after."""

from __future__ import annotations

import dataclasses

import anyio
import pytest
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.outcomes import Outcome
from oetdm.daemon.run_log import (
    Calibrated,
    ClosingLook,
    Ended,
    GivenUp,
    Looked,
    NotDelivered,
    Planned,
    Recollected,
    Replanned,
    RoundsDone,
    RunLog,
    Scored,
    Skipped,
    StageRan,
    build_report,
)
from oetdm.daemon.state import State, StateMachine
from oetdm.pipeline.mission import SwapTask


def test_the_report_is_folded_from_the_records_in_the_order_they_came():
    task = SwapTask(2, 7, (100.0, 100.0), (400.0, 100.0))
    log = RunLog()
    log.extend(
        [
            Calibrated(0.31),
            Looked(4.0),
            Planned(1.5, {3: (10.0, 20.0)}),
            StageRan("collect", 2.0),
            Replanned({"why": "target drift", "targets": [(3, 8.0)]}),
            Looked(2.5),  # the last look's time is the report's
            StageRan("collect", 1.25),  # a stage run again adds up
            Planned(0.5),  # a re-plan's time adds up; the first picks stay
            Planned(0.0, {3: (50.0, 60.0), 4: (70.0, 80.0)}),  # a later round: 3 keeps its first pick
            Recollected({"robot": 1, "target": 3, "state": "behind", "collected_again": True}),
            GivenUp(task, "no clear run-in"),
            Skipped({"target": 9, "why": "already at a depot"}),
            NotDelivered({"target": 7, "why": "given up"}),
            NotDelivered({"target": 11, "why": "lost on the way"}, counted=True),
            RoundsDone(2),
            ClosingLook({3: (399.0, 101.0)}),
            Scored(ok=False, error="target 7 not delivered"),
        ]
    )
    report = build_report("run1", log, [SwapTask(1, 3, (10.0, 20.0), (400.0, 100.0))], {"ticks": 5}, {1: 3.5})
    assert report.calibration_rms_px == 0.31 and report.detect_s == 2.5 and report.plan_s == 2.0
    assert report.durations_s == {"collect": 3.25} and report.first_picks == {3: (10.0, 20.0), 4: (70.0, 80.0)}
    assert [r["why"] for r in report.replans] == ["target drift"] and report.recollects[0]["target"] == 3
    # a task given up is not delivered, and its robot's skip says why
    assert report.given_up == [task] and report.undelivered == [7, 11]
    assert report.skipped == [
        {"robot": 2, "target": 7, "why": "no clear run-in"},
        {"target": 9, "why": "already at a depot"},
    ]
    assert [d["target"] for d in report.undelivered_detail] == [7, 11]
    assert report.rounds == 2 and report.detected_final == {3: (399.0, 101.0)}
    assert report.scheduler == {"ticks": 5} and report.max_lag_um == {1: 3.5}
    assert report.outcome is Outcome.FAILED and report.error == "target 7 not delivered"
    with pytest.raises(dataclasses.FrozenInstanceError):
        report.ok = True  # type: ignore[misc]


def test_an_early_end_overrides_a_verdict_and_an_abort_is_said_so():
    log = RunLog([Scored(ok=True), Ended("projector: lost")])
    held = build_report("r", log)
    assert held.outcome is Outcome.FAILED and held.error == "projector: lost"
    log.add(Ended("aborted (wrong sample)", aborted=True))
    assert build_report("r", log).outcome is Outcome.ABORTED
    assert build_report("r", RunLog()).outcome is Outcome.FAILED  # a run that booked nothing did not succeed


class _Books:
    """A plan that books a verdict and then fails: the engine still builds one report."""

    tasks: list[SwapTask] = []

    def __init__(self, engine: RunEngine, fail: bool):
        self.engine, self.fail = engine, fail

    async def work(self) -> None:
        self.engine.machine.transition(State.DETECTING, "a look")  # a run under way (not idle)
        self.engine.log.add(Planned(0.25))
        assert self.engine.report is None  # nothing is reported while the run goes on
        self.engine.log.add(Scored(ok=True))
        if self.fail:
            raise RuntimeError("stage controller: no reply")
        self.engine.machine.transition(State.IDLE, "done")


def test_the_engine_builds_the_report_once_when_the_plan_returns_or_fails():
    engine = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]  # no device is touched
    report = anyio.run(engine.run, _Books(engine, fail=False))
    assert report is engine.report and report.ok and report.plan_s == 0.25 and report.run_id == engine.run_id
    failing = RunEngine(rig=None, machine=StateMachine())  # type: ignore[arg-type]
    report = anyio.run(failing.run, _Books(failing, fail=True))
    assert not report.ok and report.error == "RuntimeError: stage controller: no reply"
    assert report.outcome is Outcome.FAILED and failing.machine.state is State.HOLDING
