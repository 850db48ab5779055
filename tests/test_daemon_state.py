"""The rig state machine: transition table, stages, sequence numbers, listeners, commands."""

from __future__ import annotations

import json

import pytest
from oetdm.daemon.state import (
    COMMAND_STATES,
    TRANSITIONS,
    CommandRefused,
    Stage,
    State,
    StateMachine,
    TransitionError,
    command_allowed,
)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 0.5
        return self.t


def to_running(sm: StateMachine, run_id: str = "run-1") -> None:
    sm.transition("detecting", "start", run_id=run_id)
    sm.transition("planning", "detected")
    sm.transition("running", "planned", stage="collect")


def test_full_run_increments_seq_and_notifies_every_change():
    sm = StateMachine(clock=FakeClock())
    seen = []
    sm.add_listener(lambda ev, snap: seen.append((ev, snap)))
    assert sm.seq == 0 and sm.state is State.IDLE
    sm.transition("calibrating", "calibrate", run_id="r7")
    sm.transition("detecting", "calibrated")
    sm.transition("planning", "detected")
    sm.transition("running", "planned", stage="collect")
    sm.update_progress(done=1, total=4)
    sm.set_stage("transport", "all collected")
    sm.set_stage("release")
    sm.transition("idle", "done")
    assert sm.seq == 8
    assert [ev.seq for ev, _ in seen] == list(range(1, 9))
    assert [snap.seq for _, snap in seen] == list(range(1, 9))
    kinds = [ev.kind for ev, _ in seen]
    assert kinds == ["transition"] * 4 + ["progress", "stage", "stage", "transition"]
    first, _ = seen[0]
    assert (first.from_state, first.to_state, first.reason) == (State.IDLE, State.CALIBRATING, "calibrate")
    assert seen[4][1].progress == {"done": 1, "total": 4} and seen[4][1].run_id == "r7"
    # back in idle: the run is over
    final = sm.snapshot
    assert final.run_id is None and final.stage is None and final.progress == {}
    assert seen[-1][0].run_id == "r7"  # the event still names the run it ended
    times = [snap.time_s for _, snap in seen]
    assert times == sorted(times) and len(set(times)) == len(times)


@pytest.mark.parametrize("src", list(State))
def test_every_transition_not_in_the_table_raises_and_changes_nothing(src):
    for dst in State:
        if dst in TRANSITIONS[src]:
            continue
        sm = StateMachine()
        sm._snap = sm.snapshot.__class__(
            state=src, stage=Stage.COLLECT if src in (State.RUNNING, State.PAUSED, State.HOLDING) else None
        )
        before = sm.snapshot
        calls = []
        sm.add_listener(lambda *a, calls=calls: calls.append(a))
        with pytest.raises(TransitionError, match=f"cannot go from {src.value} to {dst.value}"):
            sm.transition(dst)
        assert sm.snapshot is before and calls == []


def test_stage_rules():
    sm = StateMachine()
    with pytest.raises(TransitionError, match="only change while running"):
        sm.set_stage("collect")
    sm.transition("detecting", run_id="r")
    sm.transition("planning")
    with pytest.raises(TransitionError, match="needs a stage"):
        sm.transition("running")
    with pytest.raises(ValueError):
        sm.transition("running", stage="fly")
    sm.transition("running", stage="collect")
    with pytest.raises(TransitionError, match="from stage collect to release"):
        sm.set_stage("release")
    seq = sm.seq
    sm.transition("paused", "operator")
    sm.transition("running", "resume")
    assert sm.stage is Stage.COLLECT and sm.seq == seq + 2
    with pytest.raises(TransitionError, match="keeps the current stage"):
        sm.transition("paused", stage="release")
    for stage in ("transport", "release", "collect"):
        sm.set_stage(stage)
    assert sm.stage is Stage.COLLECT


def test_fault_holds_and_keeps_stage_then_abort_to_idle():
    sm = StateMachine()
    to_running(sm)
    sm.set_stage("transport")
    ev = sm.fault("camera timeout", source="camera")
    snap = sm.snapshot
    assert snap.state is State.HOLDING and snap.stage is Stage.TRANSPORT
    assert snap.last_fault.reason == "camera timeout" and snap.last_fault.source == "camera"
    assert ev.from_state is State.RUNNING and ev.reason == "fault: camera timeout"
    sm.fault("second fault")  # a fault while holding stays holding
    assert sm.state is State.HOLDING and sm.snapshot.last_fault.reason == "second fault"
    sm.transition("aborting", "abort")
    sm.transition("idle", "aborted")
    assert sm.snapshot.last_fault.reason == "second fault"  # kept for the operator


def test_run_id_only_when_leaving_idle():
    sm = StateMachine()
    to_running(sm, "a")
    with pytest.raises(TransitionError, match="run id"):
        sm.transition("paused", run_id="b")
    assert sm.snapshot.run_id == "a" and sm.state is State.RUNNING


def test_snapshot_to_json_round_trips_through_json():
    sm = StateMachine()
    to_running(sm, "r9")
    sm.update_progress(spheres_done=2)
    sm.fault("stage stalled", "stage")
    data = json.loads(json.dumps(sm.snapshot.to_json()))
    assert data["state"] == "holding" and data["stage"] == "collect" and data["run_id"] == "r9"
    assert data["seq"] == sm.seq and data["progress"] == {"spheres_done": 2}
    assert data["last_fault"]["reason"] == "stage stalled"
    assert set(data) == {"state", "stage", "run_id", "seq", "time_s", "wall_time", "last_fault", "progress"}
    ev = json.loads(json.dumps(sm.transition("aborting").to_json()))
    assert ev["from"] == "holding" and ev["to"] == "aborting" and ev["kind"] == "transition"


def test_a_broken_listener_does_not_break_the_machine():
    sm = StateMachine()
    seen = []

    def broken(ev, snap):
        raise RuntimeError("boom")

    sm.add_listener(broken)
    remove = sm.add_listener(lambda ev, snap: seen.append(ev.seq))
    sm.transition("detecting")
    remove()
    sm.transition("idle")
    assert seen == [1] and sm.seq == 2


def test_commands_allowed_per_state():
    sm = StateMachine()
    sm.check_command("swap")
    sm.check_command("status")
    sm.check_command("config", mutating=False)
    with pytest.raises(CommandRefused, match=r"pause is not allowed while idle \(allowed in: running\)"):
        sm.check_command("pause")
    with pytest.raises(CommandRefused, match="unknown command"):
        sm.check_command("fly")
    to_running(sm)
    sm.check_command("pause")
    sm.check_command("abort")
    with pytest.raises(CommandRefused, match="swap is not allowed while running"):
        sm.check_command("swap")
    with pytest.raises(CommandRefused, match="config:set is not allowed while running"):
        sm.check_command("config")
    sm.check_command("config", mutating=False)
    assert sm.seq == 3  # checks change nothing
    assert not command_allowed("resume", State.RUNNING)
    assert command_allowed("resume", State.HOLDING)
    assert set(COMMAND_STATES["status"]) == set(State)
