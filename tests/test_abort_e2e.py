"""Abort while the rig calibrates: the dot patterns stop at the next frame, the projector
goes dark, the rig is idle again within seconds, and the run is recorded as aborted. Abort
while it plans: the rig stays ``aborting`` until the planner returns."""

from __future__ import annotations

import threading
import time

from oetdm.daemon.run import SwapRun
from oetdm.daemon.run_index import RunIndex
from oetdm.devices.projector.twin import ProjectorTwin
from service_fixtures import ServiceThread


def test_abort_during_calibration_stops_it_at_once(tmp_path):
    with ServiceThread(tmp_path, calibrated=False) as svc:  # not from an earlier test's file
        # A longer exposure (at the camera itself) makes the dot sequence take seconds.
        svc.service.rig.twins["camera"].set_exposure(300.0)
        camera = svc.service.rig.camera
        snaps: list[float] = []  # when each calibration frame was asked for
        snap = camera.snap

        async def counted_snap(*args, **kwargs):
            snaps.append(time.monotonic())
            return await snap(*args, **kwargs)

        camera.snap = counted_snap
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "calibrating" and len(snaps) >= 2, 60, "calibrating")
        rc, reply = svc.client("abort", '{"reason": "wrong sample"}')
        t_abort = time.monotonic()  # the abort is in once its reply is back
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 60, "idle after the abort")  # hang guard
        svc.wait_for(lambda s: svc.service.run.finished.is_set(), 60, "the run to end")
        report = svc.service.run.report
        assert report.error is not None and report.error.startswith("aborted"), report.error
        assert "calibration" in report.error
        # The run ends at the next calibration frame (counted, not timed: a busy machine
        # makes frames slow, not more of them); a calibration takes dozens of frames.
        assert sum(t > t_abort for t in snaps) <= 1, (len(snaps), snaps)
        assert svc.service.calibration is None  # nothing half-done was kept
        projector = svc.service.rig.projector
        assert isinstance(projector, ProjectorTwin), type(projector)  # the GL window, read back
        t_end = time.monotonic() + 60  # a hang guard: the dark frame is read back, however busy
        while (readback := projector.last_readback) is None or readback[1].max() != 0:  # no dots left
            assert time.monotonic() < t_end, f"dots still lit on the sample: read-back {readback and readback[0]}"
            time.sleep(0.05)
        runs = RunIndex(tmp_path / "runs.sqlite").runs()
        assert [r.outcome for r in runs] == ["aborted"], runs


def test_abort_during_planning_waits_for_the_planner_before_the_rig_is_idle(tmp_path, monkeypatch):
    """Planning cannot be interrupted: the rig stays ``aborting`` (a new task refused) until
    the planner returns, then goes idle with nothing moved and the run recorded as aborted.
    On the lockstep rig: the planner's worker thread holds the simulated clock still."""
    planner_returned: list[float] = []
    plan = SwapRun.plan
    release = threading.Event()  # the planner returns only once the test has seen the wait

    def slow_plan(self, *args, **kwargs):
        assert release.wait(120), "the test never let the planner return"
        try:
            return plan(self, *args, **kwargs)
        finally:
            planner_returned.append(time.monotonic())

    monkeypatch.setattr(SwapRun, "plan", slow_plan)
    with ServiceThread(tmp_path, lockstep=True) as svc:
        try:
            rc, reply = svc.client("swap", "{}")
            assert reply["ok"], reply
            svc.wait_for(lambda s: s["state"] == "planning", 120, "planning")
            rc, reply = svc.client("abort", '{"reason": "wrong sample"}')
            assert reply["ok"], reply
            time.sleep(1.0)
            assert svc.state()["state"] == "aborting"
            rc, reply = svc.client("swap", "{}")  # refused while the old task still runs
            assert rc != 0 and not reply["ok"], reply
            assert svc.state()["state"] == "aborting" and not planner_returned
            release.set()  # the planner returns (as a large instance would, near its time limit)
            idle = svc.wait_for(lambda s: s["state"] == "idle", 60, "idle after the planner returned")
            t_idle = time.monotonic()
            assert planner_returned and planner_returned[0] <= t_idle
            svc.wait_for(lambda s: svc.service.run.finished.is_set(), 60, "the run to end")
            assert svc.service.run.report.error.startswith("aborted during planning")
            assert not svc.service.run.moving and idle["stage"] is None
            runs = RunIndex(tmp_path / "runs.sqlite").runs()
            assert [r.outcome for r in runs] == ["aborted"], runs
        finally:
            release.set()  # never leave the planner (and the service) waiting
