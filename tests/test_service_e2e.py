"""The rig service end to end: a real Zenoh client in another process commands a swap on
the simulated rig, pauses and resumes it mid-transport, sends malformed and hostile
payloads while it runs, and a camera fault injected through its twin holds the rig until
the camera is back and an operator resumes."""

from __future__ import annotations

import json
import time

import pytest
from service_fixtures import ServiceThread, wait_for_run_clock_to_pass


@pytest.mark.timeout(600)
def test_swap_pause_resume_hostile_payloads_and_a_camera_fault(tmp_path):
    """On the lockstep rig (``oetdm run --sim --lockstep``): the run's physics, ticks and
    holds on simulated time, so the run does the same however busy the machine is; the
    client's commands come in whenever they come, as an operator's would."""
    with ServiceThread(tmp_path, lockstep=True) as svc:
        rc, reply = svc.client("status")
        assert rc == 0 and reply["ok"] and reply["state"]["state"] == "idle"

        # Malformed requests are refused and change nothing.
        seq = svc.state()["seq"]
        for args, message in [
            (("swap", '{"robots": "three"}'), "robots"),
            (("swap", "[1, 2]"), "JSON object"),
            (("swap", "{not json"), "invalid JSON"),
            (("swap", json.dumps({"speed_um_s": 1e9})), "speed_um_s"),
            (("launch", "{}"), "unknown command"),
            (("pause", "{}"), "pause"),
            (("swap", json.dumps({"x": "y" * 100_000})), "payload"),
        ]:
            rc, reply = svc.client(*args)
            assert rc != 0 and not reply["ok"], (args, reply)
            assert message in reply["error"], (args, reply)
        assert svc.state()["seq"] == seq and svc.state()["state"] == "idle"

        rc, reply = svc.client("swap", "{}")
        assert rc == 0 and reply["ok"], reply
        svc.wait_for(lambda s: s["stage"] == "transport", 120, "transport")
        svc.wait_service_time(2.0)  # two (simulated) seconds into transport
        rc, reply = svc.client("swap", "{}")  # busy: refused, the run goes on
        assert not reply["ok"] and "swap" in reply["error"]

        for _ in range(20):  # a cargo recovery holds the rig for a few seconds: pause once it runs
            svc.wait_for(lambda s: s["state"] == "running", 120, "the run to go on")
            rc, reply = svc.client("pause")
            if reply["ok"] or "while holding" not in reply["error"]:
                break
        assert reply["ok"], reply
        sched = svc.service.run.scheduler
        frozen = sched.run_time_s
        svc.wait_service_time(3.0)  # paused for three seconds of the rig's time
        assert svc.state()["state"] == "paused"
        assert sched.run_time_s == frozen  # every trap stayed where it was
        rc, reply = svc.client("resume")
        assert reply["ok"], reply
        wait_for_run_clock_to_pass(sched, frozen)

        # A camera fault: the rig holds, says so, and resumes once the camera is back and
        # an operator resumes. (A cargo recovery may be holding the rig already: its look
        # then meets the unplugged camera and holds for it the same way.)
        camera = svc.service.rig.twins["camera"]
        camera.faults.inject("unplug")
        svc.wait_for(
            lambda s: s["state"] == "holding" and "camera" in json.dumps(s["last_fault"]), 60, "a hold for the camera"
        )
        frozen = sched.run_time_s
        svc.wait_service_time(2.0)  # held for two seconds of the rig's time
        assert sched.run_time_s == frozen
        assert svc.state()["state"] == "holding"
        camera.faults.clear()
        for _ in range(60):  # refused ("still faulty") until the camera has answered again
            rc, reply = svc.client("resume")
            if reply["ok"]:
                break
            assert "camera" in reply["error"], reply
            time.sleep(0.5)
        assert reply["ok"], reply

        svc.wait_for(lambda s: svc.service.run.finished.is_set(), 400, "the run to end")
        rc, reply = svc.client("status")
        assert reply["last_run"]["ok"], reply["last_run"]
        world = svc.service.rig.world
        assert not any(e.kind.startswith("contact") for e in world.events)
        assert (world.sph_carrier < 0).all()
    assert svc.error is None
