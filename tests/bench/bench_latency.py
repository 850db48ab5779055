"""Benchmark: camera frame -> tracking -> published state -> a Zenoh subscriber in another process.

Runs the rig service (:class:`daemon.service.RigService`, as ``oetdm run --sim`` does, in
this process on its own event loop: ``tests/service_fixtures.py``) and has it do
``--runs`` swaps on the simulated rig while a Zenoh client session in a separate process
subscribes over loopback and stamps every sample it receives (``time.monotonic``, one
clock for every process on the host). Per stage it prints median, p90 and p99 (ms):

- snap call -> frame timestamp (``CameraFrame.t_s``: exposure, the twin's render, readout);
- frame -> tracking started (the hand-over to a worker thread), tracking compute;
- tracking done -> published (back on the event loop, JSON, ``put``) -> received;
- frame -> received, end to end;
- full-frame detection, frame -> detections (a run detects a few times only);
- the service's own topics: ``{rig}/state`` changes committed (``time_s``) -> received,
  and ``{rig}/frame`` previews (every 0.25 s here, while idle) published -> received.

The service publishes no tracking results (``SwapRun._track`` only feeds the governor), so
the benchmark times that chain from outside: it wraps the camera's ``snap`` and
``daemon.run.track_robots`` in this process and, when a frame is tracked, publishes the
poses on ``oetdm/{rig}/bench/tracking`` from the service's event loop through the
service's own Zenoh session, as a publishing hook in the service would.

    .venv/bin/python tests/bench/bench_latency.py [--runs 2] [--no-tune]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import oetdm.daemon.run as run_module  # noqa: E402
from machine import describe  # noqa: E402
from oetdm.daemon.bus import dumps  # noqa: E402
from oetdm.daemon.logs import configure_logging  # noqa: E402
from oetdm.daemon.scheduler import tune_interpreter_for_ticks  # noqa: E402
from service_fixtures import ServiceThread  # noqa: E402

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    from oetdm.daemon.bus import client_config
    endpoint, prefix = sys.argv[1], sys.argv[2]
    got = {"state": [], "frame": [], "tracking": []}
    lock = __import__("threading").Lock()

    def on_sample(sample):
        t = time.monotonic()
        key = str(sample.key_expr)
        if key.endswith("/frame"):
            meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
            row = ("frame", [meta.get("t"), t])
        else:
            data = json.loads(sample.payload.to_bytes())
            if key.endswith("/state"):
                row = ("state", [data.get("seq"), data.get("time_s"), t])
            else:
                row = ("tracking", [data["n"], data["frame_t"], data["track_start_t"],
                                    data["tracked_t"], data["published_t"], t])
        with lock:
            got[row[0]].append(row[1])

    s = zenoh.open(client_config(endpoint, 5.0))
    subs = [s.declare_subscriber(f"{prefix}/{k}", on_sample) for k in ("state", "frame", "bench/tracking")]
    print("ready", flush=True)
    sys.stdin.read()  # until the benchmark closes it
    for sub in subs:
        sub.undeclare()
    with lock:
        print(json.dumps(got), flush=True)
    s.close()
""")


class Probe:
    """Times the tracking chain from outside the service (see the module docstring)."""

    def __init__(self, svc: ServiceThread):
        self.svc = svc
        self.frames: OrderedDict[int, tuple[float, float]] = OrderedDict()  # id(image) -> (call t, frame t)
        self.snaps: list[float] = []  # snap call -> frame timestamp, s
        self.detections: list[float] = []  # frame -> detections, s
        self.tracked = 0
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        service = svc.service
        self.publisher = service.bus.session.declare_publisher(f"{service.bus.prefix}/bench/tracking")
        camera = service.rig.camera
        snap = camera.snap

        async def timed_snap(*args, **kw):
            self._loop = asyncio.get_running_loop()
            t_call = time.monotonic()
            frame = await snap(*args, **kw)
            with self._lock:
                self.snaps.append(frame.t_s - t_call)
                self.frames[id(frame.image)] = (t_call, frame.t_s)
                while len(self.frames) > 64:
                    self.frames.popitem(last=False)
            return frame

        camera.snap = timed_snap
        self._track, self._detect = run_module.track_robots, run_module.detect
        run_module.track_robots = self._timed_track
        run_module.detect = self._timed_detect

    def close(self) -> None:
        run_module.track_robots, run_module.detect = self._track, self._detect
        self.publisher.undeclare()

    def _frame_t(self, frame: np.ndarray) -> float | None:
        with self._lock:
            got = self.frames.pop(id(frame), None)
        return None if got is None else got[1]

    def _timed_detect(self, frame, *args, **kw):
        frame_t = self._frame_t(frame)
        scene = self._detect(frame, *args, **kw)
        if frame_t is not None:
            self.detections.append(time.monotonic() - frame_t)
        return scene

    def _timed_track(self, frame, robots, *args, **kw):
        """``track_robots`` in its worker thread; the result is published from the loop."""
        start = time.monotonic()
        frame_t = self._frame_t(frame)
        result = self._track(frame, robots, *args, **kw)
        done = time.monotonic()
        if frame_t is not None and self._loop is not None:
            self.tracked += 1
            poses = [[r.id, r.x, r.y, r.theta] for r in result.robots]
            self._loop.call_soon_threadsafe(self._publish, self.tracked, frame_t, start, done, poses, list(result.lost))
        return result

    def _publish(self, n: int, frame_t: float, start: float, done: float, poses: list, lost: list) -> None:
        self.publisher.put(
            dumps(
                {
                    "n": n,
                    "frame_t": frame_t,
                    "track_start_t": start,
                    "tracked_t": done,
                    "published_t": time.monotonic(),
                    "robots": poses,
                    "lost": lost,
                }
            )
        )


def stats_ms(values) -> tuple[int, float, float, float]:
    v = np.asarray([x for x in values if x is not None], float) * 1e3
    if v.size == 0:
        return 0, float("nan"), float("nan"), float("nan")
    return int(v.size), *(float(np.percentile(v, q)) for q in (50, 90, 99))


def first_of_each_seq(states: list, since: float) -> list[float]:
    """Commit -> receipt of each state change committed after ``since`` (monotonic s): the
    first sample of each ``seq`` (the service also re-publishes the current snapshot every
    second, with its old ``time_s``)."""
    seen: dict[int, float] = {}
    for seq, t_commit, t_recv in states:
        if seq not in seen and t_commit is not None and t_commit > since:
            seen[seq] = t_recv - t_commit
    return list(seen.values())


def run(runs: int, seed: int, idle_s: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp, ServiceThread(Path(tmp), seed=seed, preview_period_s=0.25) as svc:
        prefix = svc.service.bus.prefix
        sub = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, f"tcp/127.0.0.1:{svc.port}", prefix],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        probe = Probe(svc)
        try:
            assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
            ready_t = time.monotonic()
            time.sleep(idle_s)  # previews are published while the rig is idle
            reports = []
            for _ in range(runs):
                rc, reply = svc.client("swap", "{}")
                assert rc == 0 and reply["ok"], reply
                svc.wait_for(lambda s: s["state"] == "running", 240, "the run to start")
                svc.wait_for(lambda s: s["state"] in ("idle", "holding"), 600, "the run to end")
                svc.wait_for(lambda s: svc.service.run.finished.is_set(), 60, "the run's report")
                run_ = svc.service.run
                reports.append({"ok": run_.report.ok, "scheduler": run_.report.scheduler})
            out, _ = sub.communicate("", timeout=60)
        finally:
            probe.close()
            if sub.poll() is None:
                sub.kill()
        got = json.loads(out.strip().splitlines()[-1])
    return {
        "got": got,
        "snaps": probe.snaps,
        "detections": probe.detections,
        "reports": reports,
        "tracked": probe.tracked,
        "ready_t": ready_t,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1, help="swaps to run (each about a minute)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--idle-s", type=float, default=10.0, help="idle time first, for previews (s)")
    ap.add_argument("--no-tune", action="store_true", help="leave the switch interval at its default")
    args = ap.parse_args()
    configure_logging(level="warning")
    if not args.no_tune:
        tune_interpreter_for_ticks()
    r = run(args.runs, args.seed, args.idle_s)
    tr = r["got"]["tracking"]  # n, frame_t, track_start_t, tracked_t, published_t, received_t
    rows = [
        ("snap call -> frame timestamp (exposure 10 ms + render + readout)", r["snaps"]),
        ("frame -> tracking started (hand-over to a worker thread)", [x[2] - x[1] for x in tr]),
        ("tracking (track_robots, 3 robots)", [x[3] - x[2] for x in tr]),
        ("tracking done -> published (event loop, JSON, put)", [x[4] - x[3] for x in tr]),
        ("published -> received (Zenoh, loopback, other process)", [x[5] - x[4] for x in tr]),
        ("**frame -> tracked poses received**, end to end", [x[5] - x[1] for x in tr]),
        ("full-frame detection, frame -> detections", r["detections"]),
        ("service `state` change: committed -> received", first_of_each_seq(r["got"]["state"], r["ready_t"])),
        (
            "service `frame` preview 512² u8: published -> received",
            [x[1] - x[0] for x in r["got"]["frame"] if x[0] is not None],
        ),
    ]
    ok = sum(1 for rep in r["reports"] if rep and rep.get("ok"))
    print(
        f"# frame -> tracking -> Zenoh subscriber, rig service on the simulated rig, "
        f"{args.runs} swap run(s) ({ok} ok), seed {args.seed}; switch interval "
        f"{sys.getswitchinterval() * 1e3:g} ms; {len(tr)}/{r['tracked']} tracked frames received"
    )
    print(f"# {describe()}")
    print("| stage | n | median ms | p90 ms | p99 ms |\n|---|---|---|---|---|")
    for name, values in rows:
        n, p50, p90, p99 = stats_ms(values)
        print(f"| {name} | {n} | {p50:.2f} | {p90:.2f} | {p99:.2f} |")
    for i, rep in enumerate(r["reports"]):
        sch = rep["scheduler"] or {}
        if sch:
            print(
                f"# run {i}: pattern ticks {sch['ticks']}, missed {sch['missed']}, render median "
                f"{sch['render_ms_median']:.2f} ms, lateness median / p99 {sch['jitter_ms_median']:.2f} / "
                f"{sch['jitter_ms_p99']:.2f} ms"
            )


if __name__ == "__main__":
    main()
