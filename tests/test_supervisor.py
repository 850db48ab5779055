"""The supervisor: restarts with backoff, giving up, health, SIGTERM shutdown with cleanup."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import anyio
import pytest
import structlog
from oetdm.daemon.logs import configure_logging
from oetdm.daemon.supervisor import RestartPolicy, Supervisor, SupervisorGaveUp

ROOT = Path(__file__).resolve().parents[1]
FAST = RestartPolicy(
    initial_backoff_s=0.05, max_backoff_s=0.4, factor=2.0, stable_after_s=0.3, max_failures=10, window_s=10.0
)


@pytest.fixture(autouse=True)
def quiet_json_logs():
    """JSON logs into a buffer: cheap to render, so timings measure the supervisor."""
    buf = io.StringIO()
    configure_logging(json=True, stream=buf)
    yield buf
    structlog.reset_defaults()


def test_failing_task_is_restarted_with_exponential_backoff_until_it_succeeds():
    starts: list[float] = []
    failures_seen: list[str] = []

    async def flaky(handle):
        starts.append(time.monotonic())
        if len(starts) <= 3:
            raise RuntimeError(f"fail {len(starts)}")

    sup = Supervisor(FAST, handle_signals=False, on_failure=lambda name, exc: failures_seen.append(f"{name}: {exc}"))
    sup.add("flaky", flaky)
    anyio.run(sup.run)
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert len(starts) == 4
    for gap, backoff in zip(gaps, [0.05, 0.1, 0.2]):
        assert backoff - 0.01 <= gap <= backoff + 1.0  # a busy machine only lengthens gaps
    st = sup.tasks()["flaky"]
    assert st.done and st.failures == 3 and st.last_error == "RuntimeError: fail 3"
    assert failures_seen == ["flaky: fail 1", "flaky: fail 2", "flaky: fail 3"]
    assert sup.stop_reason == "all tasks finished"


def test_backoff_resets_after_a_stable_run():
    starts: list[float] = []

    async def task(handle):
        starts.append(time.monotonic())
        n = len(starts)
        if n == 3:
            await anyio.sleep(0.35)  # stable (>= 0.3 s), then fails
        if n <= 4:
            raise RuntimeError("x")

    sup = Supervisor(FAST, handle_signals=False)
    sup.add("t", task)
    anyio.run(sup.run)
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    # Lower bounds hold on any machine; the upper bound on the last gap tells a reset
    # backoff (0.1 s) from an unreset one (0.4 s) with room for a busy machine.
    assert gaps[0] >= 0.04 and gaps[1] >= 0.09
    assert gaps[2] >= 0.35 + 0.04  # the stable run, then the initial backoff again
    assert 0.09 <= gaps[3] < 0.35


def test_too_many_failures_end_the_supervisor_with_an_error_and_still_clean_up(quiet_json_logs):
    cleaned: list[str] = []
    other_cancelled = []

    async def broken(handle):
        raise OSError("device gone")

    async def steady(handle):
        try:
            await anyio.sleep_forever()
        finally:
            other_cancelled.append(True)

    sup = Supervisor(RestartPolicy(initial_backoff_s=0.01, max_failures=4, window_s=5.0), handle_signals=False)
    sup.add("broken", broken)
    sup.add("steady", steady)
    sup.add_cleanup(lambda: cleaned.append("sync"))

    async def async_cleanup():
        await anyio.sleep(0.01)
        cleaned.append("async")

    sup.add_cleanup(async_cleanup)
    t0 = time.monotonic()
    with pytest.raises(SupervisorGaveUp, match=r"4 task failures within 5 s \(last: broken: OSError: device gone\)"):
        anyio.run(sup.run)
    assert time.monotonic() - t0 < 30.0  # gave up at once, not after a long wait
    assert cleaned == ["async", "sync"] and other_cancelled == [True]
    assert sup.tasks()["broken"].failures == 4
    assert '"event": "task raised"' in quiet_json_logs.getvalue()


def test_health_follows_heartbeats_of_critical_tasks():
    seen: list[tuple[str, bool]] = []

    async def camera(handle):
        for _ in range(10):
            handle.beat()
            await anyio.sleep(0.02)
        await anyio.sleep_forever()  # stalls: no more beats

    async def observer(handle):
        await anyio.sleep(0.05)
        seen.append(("beating", sup.healthy()))
        await anyio.sleep(0.45)
        seen.append(("stalled", sup.healthy()))
        seen.append(("who", tuple(sup.unhealthy())))
        sup.stop("test over")

    sup = Supervisor(FAST, handle_signals=False)
    sup.add("camera", camera, critical=True, heartbeat_timeout_s=0.15)
    sup.add("observer", observer)
    assert not sup.healthy()  # not started yet
    anyio.run(sup.run)
    assert seen == [("beating", True), ("stalled", False), ("who", ("camera",))]
    assert sup.is_ready and sup.stop_reason == "test over"


SERVICE = textwrap.dedent("""
    import sys, time, anyio
    from oetdm.daemon.logs import configure_logging
    from oetdm.daemon.notify import Notifier
    from oetdm.daemon.supervisor import Supervisor
    configure_logging()  # to stderr

    async def worker(handle):
        while True:
            handle.beat()
            await anyio.sleep(0.05)

    async def slow_cleanup():
        await anyio.sleep(0.2)
        print("cleanup: projector dark", flush=True)

    async def hung_cleanup():
        print("cleanup: hanging", flush=True)
        await anyio.sleep(60)
        print("cleanup: never", flush=True)

    sup = Supervisor(cleanup_deadline_s=float(sys.argv[1]), notifier=Notifier())
    sup.add("worker", worker, critical=True)
    sup.add_cleanup(slow_cleanup)
    sup.add_cleanup(hung_cleanup)  # runs first (LIFO), hits the deadline
    sup.add_cleanup(lambda: print("cleanup: first", flush=True))
    anyio.run(sup.run)
    print("exit:", sup.stop_reason, flush=True)
""")


def test_sigterm_stops_cancels_and_cleans_up_within_the_deadline(tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(sock_path)
    rx.settimeout(10)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NOTIFY_SOCKET": sock_path}
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVICE, "1.0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        ready = rx.recv(4096).decode()
        assert ready.startswith("READY=1")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        elapsed = time.monotonic() - t0
        stopping = rx.recv(4096).decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        rx.close()
    assert proc.returncode == 0, err[-2000:]
    assert out.splitlines() == ["cleanup: first", "cleanup: hanging", "exit: signal SIGTERM"]
    assert stopping.splitlines() == ["STOPPING=1", "STATUS=signal SIGTERM"]
    assert 1.0 <= elapsed < 30.0  # the cleanup deadline (1 s), not the 60 s hang
    assert "cleanup deadline passed" in err and "slow_cleanup" in err
