"""The Rerun recorder: real files read back, drop-and-count, and a SIGKILLed writer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
from oetdm.daemon.recorder import Recorder, bin_to_u8
from oetdm.daemon.recording_reader import column_values, read_recording
from oetdm.daemon.state import StateMachine
from oetdm.pipeline.scene import Debris, Robot, Scene, Target

ROOT = Path(__file__).resolve().parents[1]


def scene() -> Scene:
    return Scene(
        robots=(Robot(100, 120, 62, 0.5, id=0), Robot(400, 300, 62, -1.0, id=1)),
        targets=(Target(200, 210, 3.1, id=0),),
        debris=(Debris(50, 60, 80.0, (40, 50, 60, 70)),),
    )


def test_everything_logged_is_read_back(tmp_path):
    path = tmp_path / "runs" / "r1.rrd"
    sm = StateMachine()
    rng = np.random.default_rng(0)
    with Recorder(path, run_id="r1", preview_hz=1000.0, pattern_hz=1000.0) as rec:
        sm.add_listener(lambda ev, snap: (rec.log_event(ev.to_json()), rec.log_state(snap.to_json())))
        rec.set_metadata({"seed": 7, "robots": 2, "mode": "sim", "depots": [[1, 2]]})
        t0 = time.monotonic()
        frame = rng.integers(0, 4096, (512, 512), dtype=np.uint16)
        for i in range(5):
            assert rec.log_frame(frame, t0 + i * 0.01, full=(i == 4))
            rec.log_timing("tick_ms", 1.0 + i, t0 + i * 0.01)
        rec.log_detections(scene(), t0)
        rec.log_plan({0: [[0, 100, 120], [2, 200, 120]], 1: [[0, 400, 300], [3, 400, 100]]}, t0)
        rec.log_pattern(np.zeros((80, 128), np.uint8), t0)
        sm.transition("detecting", "go", run_id="r1")
        sm.transition("idle", "done")
    assert rec.stats.dropped == 0 and rec.stats.errors == 0
    s = read_recording(path)
    assert s.complete and s.recording_id == "r1" and s.recording_name == "r1"
    assert s.application_id == "oetdm" and s.blueprints == 1
    assert s.properties["run"] == {"seed": 7, "robots": 2, "mode": "sim", "depots": "[[1, 2]]"}
    expected = {
        "camera/preview": 5,
        "camera/full": 1,
        "timing/tick_ms": 5,
        "detections/robots": 1,
        "detections/headings": 1,
        "detections/targets": 1,
        "detections/debris": 1,
        "robots/0": 1,
        "robots/1": 1,
        "plan/0": 1,
        "plan/1": 1,
        "projector/pattern": 1,
        "state": 2,
        "events": 2,
    }
    for entity, n in expected.items():
        assert s.rows.get(entity) == n, (entity, s.rows)
    assert s.static_rows.get("camera/preview") == 1  # the preview's scale to camera pixels
    assert column_values(path, "timing/tick_ms", "Scalars:scalars") == [1.0, 2.0, 3.0, 4.0, 5.0]
    texts = column_values(path, "events", "TextLog:text")
    assert texts == ["idle -> detecting: go", "detecting -> idle: done"]


def test_preview_rate_limit_in_the_caller(tmp_path):
    with Recorder(tmp_path / "r.rrd", run_id="r2", preview_hz=2.0) as rec:
        frame = np.zeros((64, 64), np.uint16)
        queued = [rec.log_frame(frame, t) for t in np.arange(0, 2.0, 0.05)]  # 20 Hz for 2 s
        assert rec.log_frame(frame, 2.01, full=True)  # on demand, whatever the rate
    assert sum(queued) == 4 and rec.stats.skipped_rate == 36
    assert read_recording(tmp_path / "r.rrd").rows["camera/preview"] == 5


class StuckRecorder(Recorder):
    """A recorder whose worker is stuck on its first frame until released."""

    release = threading.Event()

    def _write_frame(self, frame):
        self.release.wait(10)
        super()._write_frame(frame)


def test_full_queue_drops_bulk_but_never_state_or_events_and_the_caller_never_waits(tmp_path):
    path = tmp_path / "stuck.rrd"
    rec = StuckRecorder(path, run_id="r3", queue_size=8, preview_hz=1e6)
    frame = np.zeros((256, 256), np.uint16)
    t0 = time.perf_counter()
    for i in range(100):
        rec.log_frame(frame, float(i))
        rec.log_state({"seq": i, "state": "running"}, float(i))
    rec.log_event({"from": "running", "to": "holding", "reason": "fault: test"}, 100.0)
    elapsed = time.perf_counter() - t0
    assert elapsed < 10.0  # 201 calls while the worker is stuck: nobody waited for it (it never ends)
    assert rec.stats.dropped >= 100 - 8 - 1
    StuckRecorder.release.set()
    rec.close()
    s = read_recording(path)
    assert s.rows["state"] == 100 and s.rows["events"] == 1
    assert s.rows["camera/preview"] == 100 - rec.stats.dropped
    assert [v for v in column_values(path, "events", "TextLog:level")] == ["WARN"]


RERUN_THREADS = ("ChunkBatcher", "RecordingStream", "file_writer")  # a stream's own threads


def rerun_threads() -> int:
    """Native threads of this process that belong to Rerun streams, by name (Linux). Other
    threads (the AnyIO workers earlier tests left, which come and go) are not counted."""
    n = 0
    for tid in os.listdir("/proc/self/task"):
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:  # the thread ended meanwhile
            continue
        n += name.startswith(RERUN_THREADS)
    return n


def test_closed_recorders_leave_no_threads_behind_and_a_live_one_keeps_recording(tmp_path):
    """Rerun keeps each stream made from Python (two threads each, and the memory their
    allocator holds) until swept; the blueprint stream of ``save`` was never freed. With one
    recorder per run, the daemon leaked four threads and 5-20 MiB a run."""
    frame = np.zeros((256, 256), np.uint16)
    with Recorder(tmp_path / "warm.rrd", run_id="warm") as rec:  # rerun's own pools start once
        rec.log_frame(frame, full=True)
    before = rerun_threads()
    live = Recorder(tmp_path / "live.rrd", run_id="live", pattern_hz=1e6)
    live.log_pattern(np.zeros((80, 128), np.uint8), 0.0)
    for i in range(5):
        with Recorder(tmp_path / f"r{i}.rrd", run_id=f"r{i}") as rec:
            rec.log_frame(frame, full=True)
            rec.log_state({"seq": i, "state": "running"})
        assert read_recording(tmp_path / f"r{i}.rrd").blueprints == 1
    live.log_pattern(np.zeros((80, 128), np.uint8), 1.0)  # still recording after the sweeps
    live.close()
    assert rerun_threads() <= before
    s = read_recording(tmp_path / "live.rrd")
    assert s.complete and s.blueprints == 1 and s.rows["projector/pattern"] == 2


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from oetdm.daemon.recorder import Recorder
    rec = Recorder(sys.argv[1], run_id="crash", flush_every_s=0.2, preview_hz=5)
    rec.set_metadata({"seed": 1})
    rec.log_state({"seq": 1, "state": "running"})
    frame = np.zeros((128, 128), np.uint16)
    i = 0
    while True:
        rec.log_timing("i", i)
        rec.log_frame(frame)
        if i % 10 == 0:
            print(i, flush=True)
        i += 1
        time.sleep(0.01)
""")


def test_a_sigkilled_writer_leaves_a_file_that_opens(tmp_path):
    path = tmp_path / "crash.rrd"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        last = 0
        for line in proc.stdout:
            last = int(line)
            if last >= 150:  # ~1.5 s of logging at 100 Hz
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    s = read_recording(path)
    assert not s.complete  # no footer: the process never closed it
    assert s.recording_id == "crash" and s.properties["run"] == {"seed": 1}
    assert s.rows["state"] == 1
    values = column_values(path, "timing/i", "Scalars:scalars")
    assert values == [float(v) for v in range(len(values))]  # a clean prefix
    assert len(values) >= last - 100  # at most ~1 s (100 records) lost
    assert s.rows["camera/preview"] >= 3


def test_bin_to_u8_stretches_and_bins():
    frame = np.arange(16, dtype=np.uint16).reshape(4, 4) * 100
    out = bin_to_u8(frame, 2)
    assert out.shape == (2, 2) and out.dtype == np.uint8
    assert out[0, 0] == 0 and out[1, 1] == 255
    assert bin_to_u8(np.full((5, 5), 7, np.uint16), 2).tolist() == [[0, 0], [0, 0]]
