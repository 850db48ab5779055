"""The open rows of the fault matrix (issue 8), end to end on the simulated rig: the service
in-process (or ``oetdm run`` as a subprocess), real Zenoh clients in other processes, and
the twins' fault switches.

* a client killed (SIGKILL) while its commands are queued or being answered;
* the daemon killed (SIGKILL) mid-transport: the recording opens, the run index says
  ``interrupted`` at the next start;
* the planner failing inside a run (every sphere fenced in by debris): ``holding`` with the
  planner's reason;
* the stage unplugged during a run (the run does not move the stage).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from oetdm.daemon.recording_reader import read_recording
from oetdm.daemon.run import RunSettings
from oetdm.devices.config import load_rig_config
from oetdm.pipeline.detect_config import parse_detection
from oetdm.sim.layout import random_layout
from oetdm.sim.world import DebrisShape, Layout, World
from service_fixtures import ROOT, SIM_CONFIG, ServiceThread, free_port, run_client, wait_for_run_clock_to_pass


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)


def _queued(svc: ServiceThread) -> int:
    """Commands waiting in the bus's buffer (not yet answered)."""
    return svc.service.bus._recv.statistics().current_buffer_used


#: A Zenoh client that connects, says "ready", sends ``VERB PAYLOAD`` from its stdin as a
#: query and prints the replies (the test SIGKILLs it before they come).
CLIENT = """
import sys, zenoh
from oetdm.daemon.bus import client_config
session = zenoh.open(client_config(sys.argv[1], 5.0))
print("ready", flush=True)
verb, _, payload = sys.stdin.readline().strip().partition(" ")
replies = session.get(sys.argv[2] + "/cmd/" + verb, payload=payload.encode(), timeout=30)
print("sent", flush=True)
for r in replies:
    print("reply", flush=True)
"""


def _ready_client(svc: ServiceThread) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", CLIENT, f"tcp/127.0.0.1:{svc.port}", f"oetdm/{svc.rig_name}"],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "ready"
    return p


def _send(p: subprocess.Popen, line: str) -> None:
    p.stdin.write(line + "\n")
    p.stdin.flush()


def _wait_queries(svc: ServiceThread, n: int, timeout_s: float = 10.0) -> None:
    t_end = time.monotonic() + timeout_s
    while svc.service.bus.counters.queries < n and time.monotonic() < t_end:
        time.sleep(0.0005)
    assert svc.service.bus.counters.queries >= n, "the query never arrived"


def test_a_client_killed_mid_command_leaves_the_daemon_serving(tmp_path):
    """Client A asks for ``detect`` (the bus answers one command at a time, so it is busy
    while the frame is analysed); client B sends ``swap`` meanwhile. Both are SIGKILLed
    while their queries are in the daemon, before their replies: the daemon answers into
    the void, the swap starts, ``status`` answers, nothing stays queued."""
    with ServiceThread(tmp_path) as svc:
        bus = svc.service.bus
        a = _ready_client(svc)
        b = _ready_client(svc)
        try:
            q0 = bus.counters.queries
            _send(a, "detect {}")
            _wait_queries(svc, q0 + 1)
            t_detect = time.monotonic()
            _send(b, "swap {}")
            _wait_queries(svc, q0 + 2)
            b_queued = svc.state()["state"] == "detecting"  # B's swap waits behind detect
            replied = bus.counters.replied_ok + bus.counters.replied_error
            os.kill(b.pid, signal.SIGKILL)
            os.kill(a.pid, signal.SIGKILL)
            a_pending = svc.state()["state"] == "detecting"
            t_killed = time.monotonic() - t_detect
            a.wait(10), b.wait(10)
            assert a.returncode == -signal.SIGKILL and b.returncode == -signal.SIGKILL
            b_out = b.stdout.read()
            assert "reply" not in b_out, b_out  # B never saw its reply
        finally:
            _kill(a)
            _kill(b)
        print(
            f"\nclients killed {t_killed * 1e3:.0f} ms after detect arrived; swap still queued "
            f"then: {b_queued}; detect still running: {a_pending}"
        )
        assert b_queued

        # The daemon answers both into the void; the swap from the vanished client runs.
        svc.wait_for(lambda s: s["state"] not in ("idle", "detecting"), 30, "the swap to start")
        assert bus.counters.replied_ok + bus.counters.replied_error >= replied + 1
        rc, reply = svc.client("status")
        assert rc == 0 and reply["ok"], reply
        assert reply["state"]["run_id"] is not None
        assert _queued(svc) == 0

        # More clients vanish at random moments while the run goes on.
        rng = np.random.default_rng(8)
        for _ in range(4):
            p = subprocess.Popen(
                svc.client_argv("status"), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            try:
                time.sleep(float(rng.uniform(0.2, 1.5)))
            finally:
                _kill(p)
        st = svc.wait_for(lambda s: s["state"] == "running", 180, "the run to move robots")
        assert st["state"] == "running"
        rc, reply = svc.client("status")
        assert rc == 0 and reply["ok"] and reply["state"]["state"] == "running", reply
        assert _queued(svc) == 0
        assert svc.service.bus.counters.busy == 0
        print(f"bus {svc.service.bus.counters}")

        rc, reply = svc.client("abort")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after abort")
        # the run task winds down (recording closed, index written): it must not fault the rig
        svc.wait_for(lambda s: svc.service.run.finished.is_set(), 60, "the aborted run to end")
        rc, reply = svc.client("status")
        assert reply["state"]["state"] == "idle" and reply["state"]["last_fault"] is None, reply
        assert reply["runs"][-1]["outcome"] == "aborted", reply["runs"][-1]
    assert svc.error is None


# ------------------------------------------------------------- daemon SIGKILL
def _daemon(port: int, record_dir: Path, *extra: str) -> subprocess.Popen:
    """``oetdm run --sim [extra]`` on deploy/rig.sim.toml, with a longer camera call timeout
    (the twin renders on the CPU; on a loaded 2-core machine a snap can take over 2 s)."""
    config = record_dir / "rig.sim.toml"
    if not config.exists():
        text = SIM_CONFIG.read_text().replace("[camera]\n", "[camera]\ncall_timeout_s = 10.0\n", 1)
        config.write_text(text)
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "oetdm",
            "run",
            "--sim",
            "--config",
            str(config),
            "--port",
            str(port),
            "--record-dir",
            str(record_dir),
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _wait_serving(port: int, rig: str, proc: subprocess.Popen, timeout_s: float = 90) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        rc, reply = run_client(port, rig, "status", timeout=2)
        if rc == 0 and isinstance(reply, dict) and reply.get("ok"):
            return reply
        time.sleep(0.5)
    raise AssertionError("the daemon did not answer status")


def _wait_state(port: int, rig: str, predicate, timeout_s: float, what: str) -> dict:
    t_end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < t_end:
        rc, last = run_client(port, rig, "state", timeout=2)
        if rc == 0 and isinstance(last, dict) and predicate(last):
            return last
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}; last {last}")


def _wait_file_grows(path: Path, timeout_s: float) -> None:
    """Wait until ``path`` is larger than it is now (a writer in another process flushed)."""
    size = path.stat().st_size if path.exists() else 0
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists() and path.stat().st_size > size:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path.name} did not grow within {timeout_s:.0f} s")


def test_the_daemon_sigkilled_mid_run_leaves_a_readable_recording_and_an_interrupted_run(tmp_path):
    """The first daemon is ``oetdm run --sim --lockstep`` (the run on simulated time), the
    one started after it on the same files the real-time ``oetdm run --sim``."""
    rig = "sim0"  # deploy/rig.sim.toml
    port = free_port()
    proc = _daemon(port, tmp_path, "--lockstep")
    try:
        _wait_serving(port, rig, proc)
        rc, reply = run_client(port, rig, "swap", "{}")
        assert rc == 0 and reply["ok"], reply
        run_id = reply["run_id"]
        _wait_state(port, rig, lambda s: s.get("state") == "running", 240, "the moves")
        path = tmp_path / f"run_{run_id}.rrd"
        _wait_file_grows(path, 60)  # at least one flush of the recording while the traps move
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        _kill(proc)

    summary = read_recording(path)
    print(f"\nSIGKILLed recording: complete={summary.complete}, rows {summary.rows}")
    assert summary.properties  # the run's metadata made it
    assert summary.count("state") > 0 and summary.count("projector") > 0
    assert summary.count("plan") > 0 or summary.static_rows

    port2 = free_port()
    proc2 = _daemon(port2, tmp_path)
    try:
        status = _wait_serving(port2, rig, proc2)
        runs = {r["run_id"]: r for r in status["runs"]}
        assert runs[run_id]["outcome"] == "interrupted", status["runs"]
        assert runs[run_id]["recording"] == str(path)
        assert status["state"]["state"] == "idle"
        proc2.send_signal(signal.SIGTERM)
        proc2.wait(30)
        assert proc2.returncode == 0, proc2.stderr.read().decode()[-2000:]
    finally:
        _kill(proc2)


# ------------------------------------------------------------ planner failure
def _fence(
    cx: float, cy: float, half_um: float = 260.0, thick_um: float = 12.0, gap_um: float = 40.0
) -> list[DebrisShape]:
    """Bars of debris around (cx, cy), a square with a ``gap_um`` slit in one side (so the
    detector sees bars, not one filled blob): a robot fits inside, and a straight run-in to
    the sphere is clear, but no robot can get in."""
    h, t, g = half_um, thick_um, gap_um / 2
    bars = [
        (-h - t, -h - t, h + t, -h),
        (-h - t, h, h + t, h + t),
        (-h - t, -h, -h, h),
        (h, -h, h + t, -g),
        (h, g, h + t, h),
    ]
    return [
        DebrisShape(
            np.array([[cx + x0, cy + y0], [cx + x1, cy + y0], [cx + x1, cy + y1], [cx + x0, cy + y1]], float),
            kind="fibre",
            density=0.8,
        )
        for x0, y0, x1, y1 in bars
    ]


def fenced_world(seed: int = 1) -> World:
    """The default layout's robots; three spheres, each fenced in by debris."""
    base = random_layout(seed, n_robots=3, n_spheres=14, debris="low")
    xs = [r[0] for r in base.robots]
    cx = max(xs) + 800.0
    spheres = [(cx, 4400.0), (cx, 5000.0), (cx, 5600.0)]
    debris = [d for s in spheres for d in _fence(*s)]
    assert all(math.dist(r[:2], s) > 400 for r in base.robots for s in spheres)
    return World(
        Layout(robots=list(base.robots), spheres=spheres, debris=debris, stage_offset_um=base.stage_offset_um),
        seed=seed,
    )


def test_the_planner_failing_inside_a_run_holds_the_rig_with_its_reason(tmp_path):
    with ServiceThread(tmp_path, world=fenced_world(), lockstep=True) as svc:
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        held = svc.wait_for(lambda s: s["state"] in ("holding", "running"), 240, "the plan")
        assert held["state"] == "holding", held
        reason = held["last_fault"]["reason"]
        print(f"\nplanner failure: {held['last_fault']}")
        assert "planning failed" in reason and "not reachable" in reason, reason
        assert held["last_fault"]["source"] == "run"
        world = svc.service.rig.world
        assert not any(e.kind.startswith("contact") for e in world.events)

        rc, reply = svc.client("status")
        assert rc == 0 and reply["ok"] and reply["state"]["state"] == "holding", reply
        assert reply["state"]["last_fault"]["reason"] == reason
        assert reply["runs"][-1]["outcome"] == "failed" and reply["runs"][-1]["extra"]["error"] == reason
        rc, reply = svc.client("resume")  # nothing to resume: refused, still holding
        assert not reply["ok"] and "no run is moving robots" in reply["error"], reply
        rc, reply = svc.client("abort")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after abort")
        rc, reply = svc.client("status")
        assert rc == 0 and reply["state"]["state"] == "idle"
    assert svc.error is None


def test_a_run_that_sees_fewer_robots_than_the_rig_has_holds_before_anything_moves(tmp_path):
    """The rig config says 4 robots (``[detection] expected_robots``); the world has 3. The
    run does not plan on the partial scene: it holds with the reason, no trap is lit and no
    robot moves, and the run index says why. (Lockstep rig.)"""
    config = load_rig_config(SIM_CONFIG, sim=True)
    config = dataclasses.replace(config, detection=parse_detection({"expected_robots": 4}))
    with ServiceThread(tmp_path, config=config, lockstep=True) as svc:
        world = svc.service.rig.world
        before = world.rob_xy.copy()
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        held = svc.wait_for(lambda s: s["state"] in ("holding", "running", "idle"), 240, "the first look")
        assert held["state"] == "holding", held
        reason = held["last_fault"]["reason"]
        assert "found 3 robot(s) but the rig has 4" in reason and "not planning" in reason, reason
        rc, reply = svc.client("status")
        assert reply["runs"][-1]["outcome"] == "failed" and reply["runs"][-1]["extra"]["error"] == reason
        with svc.service.rig.world_lock:
            moved = np.hypot(*(world.rob_xy - before).T)
        assert moved.max() < 2.0, moved  # no trap ever pulled a robot
    assert svc.error is None


# ---------------------------------------------------------------- stage fault
@pytest.mark.slow
def test_a_stage_unplugged_during_a_run_is_reported_and_the_daemon_keeps_serving(tmp_path):
    """The health watch asks the stage where it is every couple of seconds during the
    moves: an unplug holds the rig within seconds, with the stage named; health says
    disconnected; resume is refused until it is back; the daemon keeps serving."""
    with ServiceThread(tmp_path) as svc:
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "running", 240, "the moves")
        stage = svc.service.rig.twins["stage"]
        stage.faults.inject("unplug")
        held = svc.wait_for(lambda s: s["state"] in ("holding", "idle"), 15, "a hold")
        during = svc.service.rig.health()["stage"]
        rc, reply = svc.client("status")
        assert rc == 0 and reply["ok"], reply
        print(
            f"\nstage unplugged: health during the moves {during}; end state {held}; "
            f"health after {reply['health']['stage']}"
        )
        assert held["state"] == "holding", held
        assert "ProScan" in held["last_fault"]["reason"], held
        assert reply["health"]["stage"]["connected"] is False
        rc, reply = svc.client("resume")  # refused while the stage is faulty
        assert not reply["ok"] and "stage" in reply["error"], reply

        stage.faults.clear()
        rc, reply = svc.client("abort")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after abort")
        rc, reply = svc.client("detect", timeout=30)  # uses the stage again: it reconnects
        assert rc == 0 and reply["ok"], reply
        rc, reply = svc.client("status")
        assert reply["health"]["stage"]["connected"] is True, reply["health"]["stage"]
    assert svc.error is None


def test_a_stage_moved_by_hand_during_a_run_holds_the_rig_until_it_is_back(tmp_path):
    """Someone nudges the joystick mid-run: the camera no longer sees where the plan
    thinks, so the rig holds within seconds, says why, refuses to resume until the stage
    is back where it was, and then goes on. On the lockstep rig: "within seconds" is
    simulated seconds, the same at any load."""
    with ServiceThread(tmp_path, lockstep=True) as svc:
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "running", 240, "the moves")
        stage = svc.service.rig.twins["stage"]
        nudged_s = svc.service.now()
        stage.nudge(40.0, 0.0)
        held = svc.wait_for(lambda s: s["state"] == "holding", 120, "a hold")  # a hang guard
        assert "stage: moved 40.0 µm" in held["last_fault"]["reason"], held
        opts = svc.service.options
        took_s = held["last_fault"]["time_s"] - nudged_s
        assert 0.0 <= took_s <= opts.stage_poll_s + opts.health_period_s + 0.5, took_s
        rc, reply = svc.client("resume")
        assert not reply["ok"] and "move it back" in reply["error"], reply
        assert svc.state()["state"] == "holding"
        stage.nudge(-40.0, 0.0)
        rc, reply = svc.client("resume")
        assert reply["ok"], reply
        assert svc.state()["state"] == "running"
        rc, reply = svc.client("abort")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after abort")
    assert svc.error is None


@pytest.mark.parametrize(
    "tick_thread",
    [  # one fault path serves both; the real-time one is slow
        pytest.param(None, id="lockstep"),
        pytest.param(True, id="ticks-on-thread", marks=pytest.mark.slow),
    ],
)
def test_the_projector_window_lost_mid_run_holds_and_the_run_goes_on_after_resume(tmp_path, tick_thread):
    """The display goes away mid-transport: every trap is frozen, the rig holds with the
    projector named, resume is refused while it is gone; once the window is back the
    frozen traps show again and, after resume, the run clock moves on. Lost a second time,
    the run can still be aborted (no dark frame to show: the rig goes idle all the same).
    On the lockstep rig (its ticks on the event loop), and in real time with the ticks
    on their own thread."""
    lockstep = tick_thread is None
    run = None if lockstep else RunSettings(tick_thread=tick_thread)
    with ServiceThread(tmp_path, run=run, lockstep=lockstep) as svc:
        rc, reply = svc.client("swap", "{}")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["stage"] == "transport", 240, "transport")
        projector = svc.service.rig.projector
        projector.faults.inject("window_lost")
        held = svc.wait_for(lambda s: s["state"] == "holding", 15, "a hold")
        assert "projector" in held["last_fault"]["reason"], held
        sched = svc.service.run.scheduler
        frozen = sched.run_time_s
        rc, reply = svc.client("resume")
        assert not reply["ok"] and "projector" in reply["error"], reply
        projector.faults.clear()
        t_end = time.monotonic() + 30
        while not svc.service.rig.health()["projector"].connected and time.monotonic() < t_end:
            time.sleep(0.2)
        assert svc.service.rig.health()["projector"].connected
        assert sched.run_time_s == frozen  # nothing moved while held
        rc, reply = svc.client("resume")
        assert reply["ok"], reply
        wait_for_run_clock_to_pass(sched, frozen)
        projector.faults.inject("window_lost")  # lost again, and this time the run is aborted
        svc.wait_for(lambda s: s["state"] == "holding", 15, "a second hold")
        try:
            rc, reply = svc.client("abort")
            assert reply["ok"], reply
            svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after an abort with no projector")
        finally:
            projector.faults.clear()
        assert svc.thread.is_alive()
    assert svc.error is None


def test_a_camera_unplugged_for_long_while_idle_leaves_the_daemon_serving(tmp_path):
    """While idle the service snaps a preview every ``preview_period_s``. An unplugged camera
    made each snap fail; five task failures in a minute made the supervisor give up, and
    the whole daemon exit, some 15 s into the outage. Now previews pause while the camera
    is away and resume when it is back."""
    with ServiceThread(tmp_path, preview_period_s=0.2) as svc:
        bus = svc.service.bus
        t_end = time.monotonic() + 10
        while bus.counters.frames < 2 and time.monotonic() < t_end:
            time.sleep(0.1)
        assert bus.counters.frames >= 2, "no previews while idle"
        camera = svc.service.rig.twins["camera"]

        def failed_snaps() -> int:
            counters = svc.service.rig.health()["camera"].counters
            return sum(counters.get(k, 0) for k in ("disconnects", "timeouts", "errors"))

        before = failed_snaps()
        camera.faults.inject("unplug")
        try:
            # thirty previews that found no camera (counted, not timed): before, five of
            # them failed the task
            t_end = time.monotonic() + 120  # a hang guard
            while failed_snaps() < before + 30 and time.monotonic() < t_end:
                time.sleep(0.1)
            assert failed_snaps() >= before + 30, "the previews stopped trying the camera"
            preview = svc.service.supervisor.tasks()["preview"]
            assert preview.failures == 0 and preview.starts == 1, preview
            assert svc.thread.is_alive() and svc.error is None
            rc, reply = svc.client("status")
            assert rc == 0 and reply["ok"], reply
            assert not reply["health"]["camera"]["connected"]
            assert reply["state"]["state"] == "idle"
        finally:
            camera.faults.clear()
        seen = bus.counters.frames
        t_end = time.monotonic() + 20
        while bus.counters.frames <= seen and time.monotonic() < t_end:
            time.sleep(0.2)
        assert bus.counters.frames > seen, "previews did not come back with the camera"
    assert svc.error is None


def test_a_recording_that_cannot_be_opened_holds_the_rig_and_the_daemon_serves_on(tmp_path):
    """The record directory gone (a full or unmounted disk behaves alike): ``swap`` starts,
    the recording cannot be opened, and the rig holds with the reason before anything
    moves. Before, the error escaped into the service's work task: a few such commands
    and the supervisor gave up on the daemon."""
    record_dir = tmp_path / "runs"
    with ServiceThread(record_dir) as svc:
        index = svc.service.index  # open on its file, which survives the directory's removal
        for child in record_dir.iterdir():
            child.unlink()
        record_dir.rmdir()
        record_dir.write_text("not a directory")
        for _ in range(2):
            rc, reply = svc.client("swap", "{}")
            assert reply["ok"], reply
            held = svc.wait_for(lambda s: s["state"] == "holding", 30, "holding")
            assert "recording" in held["last_fault"]["reason"] or "directory" in held["last_fault"]["reason"], held
            rc, reply = svc.client("abort")
            assert reply["ok"], reply
            svc.wait_for(lambda s: s["state"] == "idle", 30, "idle after abort")
        work = svc.service.supervisor.tasks()["work"]  # before, each such task failed it
        assert work.failures == 0 and work.starts == 1, work
        assert svc.thread.is_alive() and svc.error is None
        runs = index.runs()
        assert [r.outcome for r in runs] == ["failed"] * 2, runs
        assert "could not be opened" in runs[-1].extra["error"]
        assert not any(e.kind == "captured" for e in svc.service.rig.world.events)
    assert svc.error is None
