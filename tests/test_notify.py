"""sd_notify without systemd: a bound datagram socket stands in for it. Also the log setup."""

from __future__ import annotations

import io
import json
import os
import socket
import time

import anyio
import pytest
import structlog
from oetdm.daemon.logs import configure_logging, under_systemd
from oetdm.daemon.notify import Notifier, socket_address, watchdog_loop
from oetdm.daemon.supervisor import RestartPolicy, Supervisor


@pytest.fixture
def abstract_socket():
    name = f"@oetdm-test-{os.getpid()}-{time.monotonic_ns()}"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(socket_address(name))
    rx.setblocking(False)
    yield name, rx
    rx.close()


def received(rx: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(rx.recv(4096).decode())
        except BlockingIOError:
            return out


def test_messages_reach_an_abstract_socket(abstract_socket):
    name, rx = abstract_socket
    n = Notifier({"NOTIFY_SOCKET": name})
    assert n.enabled and n.watchdog_interval_s is None
    assert n.ready("detecting robots")
    assert n.status("run r1:\n collect")
    assert n.stopping()
    assert n.watchdog()
    n.close()
    assert received(rx) == ["READY=1\nSTATUS=detecting robots", "STATUS=run r1: collect", "STOPPING=1", "WATCHDOG=1"]


def test_messages_reach_a_path_socket(tmp_path):
    path = str(tmp_path / "notify")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rx.setblocking(False)
    try:
        assert Notifier({"NOTIFY_SOCKET": path}).ready()
        assert received(rx) == ["READY=1"]
    finally:
        rx.close()


def test_without_notify_socket_everything_is_a_no_op(tmp_path):
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog() and n.sent == 0
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    assert not gone.ready() and gone.failed == 1  # reported, never raised


def test_watchdog_interval_is_half_of_watchdog_usec_and_honours_watchdog_pid():
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "4000000"}).watchdog_interval_s == 2.0
    assert (
        Notifier(
            {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
        ).watchdog_interval_s
        == 0.5
    )
    assert Notifier({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert Notifier({"WATCHDOG_USEC": "soon"}).watchdog_interval_s is None


def test_watchdog_stops_when_a_critical_task_stalls(abstract_socket):
    """WATCHDOG_USEC = 0.2 s: pings every 0.1 s while the camera beats, none once it stalls."""
    name, rx = abstract_socket
    log = []

    async def camera(handle):
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            handle.beat()
            await anyio.sleep(0.02)
        await anyio.sleep_forever()  # stalled

    async def observer(handle):
        await anyio.sleep(0.6)
        log.append(("beating", received(rx)))
        await anyio.sleep(0.3)  # heartbeat timeout 0.15 s passes
        log.append(("stalling", received(rx)))
        await anyio.sleep(0.5)
        log.append(("stalled", received(rx)))
        sup.stop("done")

    notifier = Notifier({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "200000"})
    sup = Supervisor(RestartPolicy(), notifier=notifier, handle_signals=False)
    sup.add("camera", camera, critical=True, heartbeat_timeout_s=0.15)
    sup.add("observer", observer)
    anyio.run(sup.run)
    beating, stalling, stalled = (entry[1] for entry in log)
    assert "STATUS=unhealthy: stalled: camera" in stalling
    assert beating[0].startswith("READY=1")
    assert 2 <= beating.count("WATCHDOG=1") <= 8  # sent while healthy (fewer on a busy machine)
    assert "WATCHDOG=1" not in stalled


def test_watchdog_loop_returns_at_once_without_a_watchdog():
    async def main():
        with anyio.fail_after(1):
            await watchdog_loop(Notifier({}), lambda: True)

    anyio.run(main)


def test_logs_are_json_lines_under_systemd_and_carry_bound_context():
    assert under_systemd({"INVOCATION_ID": "abc"}) and under_systemd({"JOURNAL_STREAM": "8:1"})
    assert not under_systemd({})
    buf = io.StringIO()
    configure_logging(json=True, stream=buf)
    try:
        structlog.contextvars.bind_contextvars(run_id="r5")
        structlog.get_logger("t").info("stage done", stage="collect", seconds=1.5)
        structlog.contextvars.clear_contextvars()
        line = json.loads(buf.getvalue().splitlines()[-1])
        assert line["event"] == "stage done" and line["run_id"] == "r5"
        assert line["stage"] == "collect" and line["level"] == "info" and "timestamp" in line
        console = io.StringIO()
        configure_logging(json=False, stream=console)
        structlog.get_logger("t").warning("hello", x=1)
        assert "hello" in console.getvalue() and not console.getvalue().startswith("{")
        # an error's traceback is there, the frames' local variables (camera frames, maps) not
        for use_json, out in ((True, io.StringIO()), (False, io.StringIO())):
            configure_logging(json=use_json, stream=out)
            secret_frame = "PIXELS" * 50  # noqa: F841 - a local the traceback must not show
            try:
                raise RuntimeError("snap failed")
            except RuntimeError:
                structlog.get_logger("t").exception("run failed")
            text = out.getvalue()
            assert "snap failed" in text and "RuntimeError" in text
            assert "PIXELS" not in text and len(text.splitlines()) < 30, text
        with pytest.raises(ValueError, match="log level"):
            configure_logging(level="loud")
    finally:
        structlog.reset_defaults()
