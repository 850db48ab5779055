"""``oetdm client`` in another process against a real bus, and against nobody."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import anyio
import zenoh
from oetdm.daemon.bus import Bus, BusConfig, free_port
from oetdm.daemon.state import StateMachine

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def client_argv(port: int, *args: str, timeout: float = 2.0) -> list[str]:
    return [
        sys.executable,
        "-m",
        "oetdm",
        "client",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--timeout",
        str(timeout),
        *args,
    ]


def test_no_daemon_at_all_reports_no_reply_within_the_timeout():
    t0 = time.monotonic()
    proc = subprocess.run(
        client_argv(free_port(), "status", timeout=1.0), capture_output=True, text=True, env=ENV, timeout=20
    )
    elapsed = time.monotonic() - t0
    assert proc.returncode == 3, proc.stderr
    assert "no reply: daemon absent or access denied" in proc.stderr
    assert proc.stdout == ""
    assert elapsed < 30.0  # never hangs (timeout 1 s + interpreter start; generous for slow machines)


def test_a_peer_without_the_daemon_gets_no_reply_within_the_timeout():
    """Connected, but nobody serves the key (the same as an ACL denial): zero replies."""
    port = free_port()
    cfg = BusConfig.on_port(port).zenoh_config()
    session = zenoh.open(cfg)
    try:
        t0 = time.monotonic()
        proc = subprocess.run(
            client_argv(port, "swap", "{}", timeout=1.0), capture_output=True, text=True, env=ENV, timeout=20
        )
        elapsed = time.monotonic() - t0
    finally:
        session.close()
    assert proc.returncode == 3, proc.stderr
    # it says under which key it asked: a daemon of another rig name answers elsewhere
    assert (
        proc.stderr.strip()
        == "no reply: daemon absent or access denied (asked under oetdm/rig0/; another rig's name: --rig NAME)"
    )
    assert elapsed < 30.0  # zero replies: never a hang (generous bound for slow machines)


def test_commands_state_and_watch_against_a_running_bus():
    port = free_port()
    sm = StateMachine()

    async def swap(request):
        sm.transition("detecting", "swap", run_id="r42")
        return {"run_id": "r42"}

    async def main():
        async with Bus(BusConfig.on_port(port), sm) as bus:
            bus.on("swap", swap)
            async with anyio.create_task_group() as tg:
                await tg.start(bus.serve)
                state0 = await anyio.run_process(client_argv(port, "state"), env=ENV, check=False)
                events = await anyio.open_process(
                    client_argv(port, "events", "--count", "2", "--duration", "60"), env=ENV
                )
                async with (
                    events,
                    await anyio.open_process(
                        client_argv(port, "watch", "--count", "3", "--duration", "60"), env=ENV
                    ) as watcher,
                ):
                    lines = []
                    async for chunk in watcher.stdout:  # the initial state line
                        lines.append(chunk.decode())
                        break
                    await anyio.sleep(0.3)  # subscription reaches the daemon
                    swapped = await anyio.run_process(client_argv(port, "swap", '{"robots": 2}'), env=ENV, check=False)
                    refused = await anyio.run_process(client_argv(port, "pause", "{}"), env=ENV, check=False)
                    sm.transition("planning", "planned")
                    with anyio.fail_after(60):  # --count ends it; the bound is for a hang
                        async for chunk in watcher.stdout:
                            lines.append(chunk.decode())
                        await watcher.wait()
                    watch_rc = watcher.returncode
                    with anyio.fail_after(60):
                        event_lines = b"".join([chunk async for chunk in events.stdout])
                        await events.wait()
                tg.cancel_scope.cancel()
        return state0, swapped, refused, "".join(lines), watch_rc, event_lines.decode()

    state0, swapped, refused, watched, watch_rc, event_lines = anyio.run(main)
    assert state0.returncode == 0 and json.loads(state0.stdout)["state"] == "idle"
    assert swapped.returncode == 0, swapped.stderr
    assert json.loads(swapped.stdout) == {"ok": True, "error": None, "run_id": "r42"}
    assert refused.returncode == 1
    assert json.loads(refused.stdout)["error"] == "pause is not allowed while detecting (allowed in: running)"
    assert watch_rc == 0
    assert watched.splitlines() == ["seq 0: idle", "seq 1: detecting run r42", "seq 2: planning run r42"]
    events = [json.loads(line) for line in event_lines.splitlines()]
    assert [(e["from"], e["to"], e["reason"]) for e in events] == [
        ("idle", "detecting", "swap"),
        ("detecting", "planning", "planned"),
    ]


def test_a_client_command_does_not_load_the_planner_or_the_simulator():
    """A remote operator's command starts without the heavy parts of the daemon: the
    planner's numba kernels, the simulator, scipy. ``oetdm --help`` still lists every
    command group."""
    probe = (
        "import sys\n"
        "from oetdm.daemon.cli import main\n"
        "rc = main(['client', '--connect', sys.argv[1], '--timeout', '0.3', 'status'])\n"
        "heavy = sorted(m for m in ('numba', 'scipy', 'oetdm.pipeline.planning', 'oetdm.sim.world') if m in sys.modules)\n"
        "print(rc, ','.join(heavy))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe, f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert proc.stdout.split() == ["3"], (proc.stdout, proc.stderr[-2000:])  # no reply, nothing heavy loaded
    helped = subprocess.run(
        [sys.executable, "-m", "oetdm", "--help"], capture_output=True, text=True, env=ENV, timeout=60
    )
    assert helped.returncode == 0
    for name in ("calibrate", "client", "demo", "detect", "plan", "run", "schema", "sim"):
        assert name in helped.stdout, name
