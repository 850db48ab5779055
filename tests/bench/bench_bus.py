"""Benchmark of the daemon's infrastructure (not collected by pytest).

    .venv/bin/python tests/bench/bench_bus.py [--queries 1000] [--frames 60]

- command round trip over Zenoh between two processes (a client-mode querier subprocess ->
  the bus's ``cmd/status`` queryable in this process -> reply), median and p99 ms;
- state publish rate: ``StateMachine.update_progress`` -> listener -> ``{prefix}/state`` put,
  per second, and how many a subscriber in another process received;
- recorder cost per 2048x2048 uint16 frame: the ``log_frame`` call in the caller (µs), and the
  worker's throughput (frames/s) for binned previews and for full frames.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import anyio
import numpy as np
from oetdm.daemon.bus import free_port

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from oetdm.daemon.bus import Bus, BusConfig  # noqa: E402
from oetdm.daemon.logs import configure_logging  # noqa: E402
from oetdm.daemon.recorder import Recorder  # noqa: E402
from oetdm.daemon.state import StateMachine  # noqa: E402

PEER = textwrap.dedent("""
    import json, sys, time, zenoh
    from oetdm.daemon.bus import client_config
    mode, endpoint, n = sys.argv[1], sys.argv[2], float(sys.argv[3])
    s = zenoh.open(client_config(endpoint, 3.0))
    try:
        if mode == "query":
            for _ in range(20):  # warm up
                list(s.get("oetdm/rig0/cmd/status", timeout=3))
            lat = []
            for _ in range(int(n)):
                t0 = time.perf_counter()
                replies = list(s.get("oetdm/rig0/cmd/status", timeout=3))
                lat.append((time.perf_counter() - t0) * 1e3)
                assert len(replies) == 1
            print(json.dumps(lat))
        else:
            count = [0]
            sub = s.declare_subscriber("oetdm/rig0/state", lambda x: count.__setitem__(0, count[0] + 1))
            print("ready", flush=True)
            time.sleep(n)  # the parent publishes meanwhile
            print("received", count[0], flush=True)
            sub.undeclare()
    finally:
        s.close()
""")


def machine() -> dict:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from importlib.metadata import version

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable cores": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "eclipse-zenoh": version("eclipse-zenoh"),
        "rerun-sdk": version("rerun-sdk"),
        "load average": os.getloadavg()[0],
    }


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


async def bench_zenoh(n_queries: int, n_states: int) -> dict:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    sm = StateMachine()

    async def status(request):
        return {"state": sm.snapshot.to_json()}

    async with Bus(BusConfig.on_port(port), sm) as bus:
        bus.on("status", status)
        async with anyio.create_task_group() as tg:
            await tg.start(bus.serve)
            proc = await anyio.run_process(
                [sys.executable, "-c", PEER, "query", f"tcp/127.0.0.1:{port}", str(n_queries)], env=env
            )
            lat = json.loads(proc.stdout)
            async with await anyio.open_process(
                [sys.executable, "-c", PEER, "sub", f"tcp/127.0.0.1:{port}", "4"], env=env
            ) as sub:
                text = b""
                async for chunk in sub.stdout:
                    text += chunk
                    if b"ready" in text:
                        break
                await anyio.sleep(0.5)
                t0 = time.perf_counter()
                for i in range(n_states):
                    sm.update_progress(i=i)
                publish_s = time.perf_counter() - t0
                async for chunk in sub.stdout:
                    text += chunk
                await sub.wait()
                received = int(text.decode().split()[-1])
            tg.cancel_scope.cancel()
    return {
        "rtt_median_ms": statistics.median(lat),
        "rtt_p99_ms": pct(lat, 99),
        "n_queries": len(lat),
        "state_rate_hz": n_states / publish_s,
        "states_sent": n_states,
        "states_received": received,
    }


def bench_recorder(n_frames: int) -> dict:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 4096, (2048, 2048), dtype=np.uint16) for _ in range(4)]
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, full in (("preview", False), ("full", True)):
            calls = []
            rec = Recorder(Path(tmp) / f"{kind}.rrd", run_id=kind, preview_hz=1e9, queue_size=n_frames + 1)
            t0 = time.perf_counter()
            for i in range(n_frames):
                c0 = time.perf_counter()
                rec.log_frame(frames[i % 4], time.monotonic(), full=full)
                calls.append((time.perf_counter() - c0) * 1e6)
            rec.close(timeout_s=300)
            total = time.perf_counter() - t0
            size = (Path(tmp) / f"{kind}.rrd").stat().st_size
            out[kind] = {
                "call_median_us": statistics.median(calls),
                "call_p99_us": pct(calls, 99),
                "worker_fps": rec.stats.written / total,
                "written": rec.stats.written,
                "dropped": rec.stats.dropped,
                "mib_per_frame": size / n_frames / 2**20,
            }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--states", type=int, default=20000)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    configure_logging(level="warning")
    m = machine()
    z = anyio.run(bench_zenoh, args.queries, args.states)
    r = bench_recorder(args.frames)
    print("| machine | |\n|---|---|")
    for k, v in m.items():
        print(f"| {k} | {v} |")
    print()
    print("| what | figure |\n|---|---|")
    print(
        f"| command round trip, 2 processes, loopback ({z['n_queries']} queries) | "
        f"median {z['rtt_median_ms']:.3f} ms, p99 {z['rtt_p99_ms']:.3f} ms |"
    )
    print(
        f"| state publish (state machine -> listener -> put) | {z['state_rate_hz']:,.0f} /s; "
        f"subscriber in another process got {z['states_received']}/{z['states_sent']} |"
    )
    for kind in ("preview", "full"):
        x = r[kind]
        label = "binned 8-bit preview (512x512)" if kind == "preview" else "full 16-bit frame + preview"
        print(
            f"| recorder, 2048x2048 u16 -> {label}: log_frame call | median "
            f"{x['call_median_us']:.1f} µs, p99 {x['call_p99_us']:.1f} µs |"
        )
        print(
            f"| recorder worker, {label} | {x['worker_fps']:.1f} frames/s "
            f"({x['mib_per_frame']:.2f} MiB/frame on disk, {x['dropped']} dropped) |"
        )


if __name__ == "__main__":
    main()
