"""The Zenoh bus on loopback: another process queries the daemon's command queryables.

Real sessions only: the bus runs in this process (peer mode on a free port), a querier
subprocess connects in client mode, sends good and hostile payloads and prints the replies.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import textwrap
from pathlib import Path

import anyio
import pytest
from oetdm.daemon.bus import Bus, BusConfig, BusError, free_port, key_prefix
from oetdm.daemon.requests import Limits, StatusRequest, SwapRequest
from oetdm.daemon.state import StateMachine

ROOT = Path(__file__).resolve().parents[1]

QUERIER = textwrap.dedent("""
    import json, sys, time, zenoh
    from oetdm.daemon.bus import client_config
    session = zenoh.open(client_config(sys.argv[1], 3.0))
    try:
        for line in sys.stdin:
            job = json.loads(line)
            if job.get("liveliness"):
                replies = [str(r.ok.key_expr) for r in
                           session.liveliness().get(job["key"], timeout=2.0) if r.ok]
                print(json.dumps({"key": job["key"], "alive": replies}), flush=True)
                continue
            payload = bytes.fromhex(job["payload"]) if job.get("payload") is not None else None
            t0 = time.perf_counter()
            replies = []
            kw = {"payload": payload} if payload is not None else {}
            for r in session.get(job["key"], timeout=job.get("timeout", 3.0), **kw):
                sample = r.ok if r.ok is not None else r.err
                replies.append({"is_ok": r.ok is not None,
                                "body": json.loads(sample.payload.to_bytes())})
            print(json.dumps({"key": job["key"], "replies": replies,
                              "ms": (time.perf_counter() - t0) * 1e3}), flush=True)
    finally:
        session.close()
""")


def job(key: str, payload: bytes | str | None = None, **kw) -> dict:
    if isinstance(payload, str):
        payload = payload.encode()
    return {"key": key, "payload": payload.hex() if payload is not None else None, **kw}


async def run_querier(port: int, jobs: list[dict]) -> list[dict]:
    """Run the querier in another process; one result per job."""
    stdin = "".join(json.dumps(j) + "\n" for j in jobs).encode()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = await anyio.run_process(
        [sys.executable, "-c", QUERIER, f"tcp/127.0.0.1:{port}"], input=stdin, check=False, env=env
    )
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    return [json.loads(line) for line in proc.stdout.decode().splitlines()]


def serve_and_query(
    jobs: list[dict], *, state: StateMachine | None = None, config: dict | None = None, handlers: dict | None = None
):
    """Open a bus with handlers, run the querier subprocess against it, return results."""
    port = free_port()
    seen: list = []

    async def record(request):
        seen.append(request)
        return {"accepted": request.verb}

    async def main():
        async with Bus(BusConfig.on_port(port, **(config or {})), state) as bus:
            for verb in ("swap", "harvest", "pause", "status", "config"):
                bus.on(verb, record)
            for verb, h in (handlers or {}).items():
                bus.on(verb, h)
            async with anyio.create_task_group() as tg:
                await tg.start(bus.serve)
                results = await run_querier(port, jobs)
                tg.cancel_scope.cancel()
            return results, bus.counters

    results, counters = anyio.run(main)
    return results, seen, counters


def only_reply(result: dict) -> dict:
    assert len(result["replies"]) == 1, result
    return result["replies"][0]["body"]


def test_commands_cross_process_and_hostile_payloads_get_clear_errors():
    sm = StateMachine()
    p = key_prefix("rig0")

    async def boom(request):
        raise RuntimeError("driver on fire")

    async def slow(request):
        await anyio.sleep(5)

    jobs = [
        job(f"{p}/cmd/swap", '{"robots": 3, "speed_um_s": 50}'),
        job(f"{p}/cmd/status"),
        job(f"{p}/cmd/fly", "{}"),
        job(f"{p}/cmd/swap", "not json at all"),
        job(f"{p}/cmd/swap", "[1, 2, 3]"),
        job(f"{p}/cmd/swap", '{"robots": "three"}'),
        job(f"{p}/cmd/swap", '{"speed_um_s": NaN}'),
        job(f"{p}/cmd/harvest", '{"depots": [[1, 2], "x"]}'),
        job(f"{p}/cmd/swap", b'{"pad": "' + b"x" * (100 << 10) + b'"}'),  # > 1 MiB: test_probe
        job(f"{p}/cmd/swap", bytes(range(256))),
        job(f"{p}/cmd/pause", "{}"),
        job(f"{p}/cmd/detect", "{}"),
        job(f"{p}/cmd/calibrate", "{}"),
        job(f"{p}/cmd/abort", "{}"),
        job(f"{p}/cmd/*", "{}"),
        job(f"{p}/state"),
        job(f"{p}/alive", liveliness=True),
    ]
    results, seen, counters = serve_and_query(
        jobs, state=sm, config={"handler_timeout_s": 0.3}, handlers={"detect": boom, "calibrate": slow}
    )
    r = {i: res for i, res in enumerate(results)}
    assert len(results) == len(jobs)
    assert only_reply(r[0]) == {"ok": True, "error": None, "accepted": "swap"}
    assert only_reply(r[1])["ok"] is True
    assert seen == [SwapRequest(robots=3, speed_um_s=50.0), StatusRequest()]

    def error_of(i: int) -> str:
        body = only_reply(r[i])
        assert body["ok"] is False and isinstance(body["error"], str), body
        return body["error"]

    assert error_of(2).startswith("verb: unknown command 'fly' (expected: swap, harvest")
    assert "expected a JSON object, got invalid JSON" in error_of(3)
    assert error_of(4) == "payload: expected a JSON object, got array"
    assert error_of(5) == "robots: expected an integer in [1, 16], got string 'three'"
    assert "NaN is not valid JSON" in error_of(6)
    assert error_of(7) == "depots[1]: expected [x, y] in µm, got string 'x'"
    assert error_of(8) == "payload: expected at most 65536 bytes, got 102411"
    assert "invalid JSON" in error_of(9)
    assert error_of(10) == "pause is not allowed while idle (allowed in: running)"
    assert error_of(11) == "detect: internal error: RuntimeError: driver on fire"
    assert error_of(12) == "calibrate: no answer within 0.3 s"
    assert error_of(13).startswith("abort is not allowed while idle")
    wildcard = r[14]["replies"]
    assert len(wildcard) == 1 and not wildcard[0]["is_ok"]
    assert "needs a concrete key" in wildcard[0]["body"]["error"]
    state = only_reply(r[15])
    assert state["state"] == "idle" and state["seq"] == 0
    assert r[16]["alive"] == [f"{p}/alive"]
    # nothing bad changed anything
    assert sm.seq == 0 and len(seen) == 2
    assert counters.replied_ok == 2 and counters.replied_error == 13
    assert max(res.get("ms", 0) for res in results[:2]) < 10_000  # answered, not timed out


def test_state_changes_are_published_and_the_latest_state_is_served():
    sm = StateMachine()
    p = key_prefix("lab-2")
    port = free_port()
    got: dict[str, list] = {"state": [], "events": []}

    async def main():
        async with Bus(BusConfig.on_port(port, rig="lab-2"), sm):
            # a second real session (client mode) subscribes in this process
            import zenoh
            from oetdm.daemon.bus import client_config

            session = await anyio.to_thread.run_sync(zenoh.open, client_config(f"tcp/127.0.0.1:{port}"))
            try:
                subs = [
                    session.declare_subscriber(
                        f"{p}/{k}", lambda s, k=k: got[k].append(json.loads(s.payload.to_bytes()))
                    )
                    for k in ("state", "events")
                ]
                await anyio.sleep(0.5)  # let the subscription reach the daemon
                sm.transition("detecting", "go", run_id="r1")
                sm.update_progress(found=3)
                sm.transition("idle", "done")
                for _ in range(100):
                    if len(got["state"]) >= 3 and len(got["events"]) >= 2:
                        break
                    await anyio.sleep(0.02)
                latest = [json.loads(r.ok.payload.to_bytes()) for r in session.get(f"{p}/state", timeout=2.0) if r.ok]
                for s in subs:
                    s.undeclare()
            finally:
                session.close()
            return latest

    latest = anyio.run(main)
    assert [s["seq"] for s in got["state"]] == [1, 2, 3]
    assert got["state"][1]["progress"] == {"found": 3} and got["state"][1]["run_id"] == "r1"
    assert [(e["from"], e["to"]) for e in got["events"]] == [("idle", "detecting"), ("detecting", "idle")]
    assert latest[0]["seq"] == 3 and latest[0]["state"] == "idle"


def test_busy_when_the_buffer_is_full_and_handlers_run_in_order():
    """Buffer of 1 and a slow handler: queries beyond the buffer get an immediate 'busy'."""
    port = free_port()
    p = key_prefix("rig0")
    order: list[int] = []

    async def slow_swap(request):
        order.append(request.seed)
        await anyio.sleep(0.3)

    async def main():
        import zenoh
        from oetdm.daemon.bus import client_config

        async with Bus(BusConfig.on_port(port, query_buffer=1)) as bus:
            bus.on("swap", slow_swap)
            async with anyio.create_task_group() as tg:
                await tg.start(bus.serve)
                session = await anyio.to_thread.run_sync(zenoh.open, client_config(f"tcp/127.0.0.1:{port}"))
                try:
                    handlers = [
                        session.get(f"{p}/cmd/swap", payload=json.dumps({"seed": i}).encode(), timeout=3.0)
                        for i in range(4)
                    ]

                    def collect():
                        return [json.loads(next(iter(h)).ok.payload.to_bytes()) for h in handlers]

                    replies = await anyio.to_thread.run_sync(collect)
                finally:
                    session.close()
                tg.cancel_scope.cancel()
            return replies, bus.counters

    replies, counters = anyio.run(main)
    oks = [i for i, rep in enumerate(replies) if rep["ok"]]
    busy = [rep for rep in replies if not rep["ok"]]
    assert order == sorted(order) and order == oks and len(oks) >= 2
    assert busy and all(rep["error"].startswith("busy:") for rep in busy)
    assert counters.busy == len(busy)


def test_bad_rig_names_and_port_in_use_are_clear_errors():
    for bad in ("", "a/b", "r*", "x$y", " r"):
        with pytest.raises(BusError, match="rig name"):
            key_prefix(bad)
    port = free_port()
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", port))
    blocker.listen()
    try:

        async def main():
            async with Bus(BusConfig.on_port(port)):
                pass

        with pytest.raises(BusError, match="cannot open the Zenoh session"):
            anyio.run(main)
    finally:
        blocker.close()


def test_dispatch_without_a_session_uses_the_limits():
    bus = Bus(BusConfig(limits=Limits(max_robots=2)))

    async def ok(request):
        return {"robots": request.robots, "ok": "ignored"}

    bus.on("swap", ok)
    good = anyio.run(bus.dispatch, "swap", b'{"robots": 2}')
    bad = anyio.run(bus.dispatch, "swap", b'{"robots": 3}')
    assert good == {"ok": True, "error": None, "robots": 2}
    assert bad == {"ok": False, "error": "robots: expected an integer in [1, 2], got 3"}
    assert anyio.run(bus.dispatch, "harvest", b'{"depots": [[0, 0]]}')["error"] == "harvest: not served by this daemon"
