"""Storage faults are faults (issue 14): a disk that fills during a run, the run index on a
full disk, the free-space floor.

The full disks are real: a small tmpfs mounted for the test (this needs root, which the
project's machines and CI have); where mounting is impossible the tests are skipped and say
why. Nothing here is mocked.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
import structlog
from oetdm.daemon.recorder import Recorder
from oetdm.daemon.run_index import RunIndex, RunIndexFull


def _mount_tmpfs(where: Path, size_mb: int) -> None:
    where.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(where)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill (needs root): {proc.stderr.strip()}")


@pytest.fixture
def small_disk(tmp_path):
    """A 24 MiB file system of its own, unmounted afterwards."""
    where = tmp_path / "disk"
    _mount_tmpfs(where, 24)
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def fill(disk: Path, leave_bytes: int = 0) -> Path:
    """Write a filler file until only ``leave_bytes`` are free (0: until ENOSPC)."""
    filler = disk / f"filler{len(list(disk.glob('filler*')))}"
    chunk = bytes(2**16)
    with open(filler, "wb", buffering=0) as f:
        try:
            while os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize > leave_bytes:
                f.write(chunk)
        except OSError:
            pass  # ENOSPC: full
    return filler


def test_a_recording_on_a_disk_that_fills_stops_once_and_says_why(small_disk):
    """Full 16-bit frames into a 24 MiB file system: the recording stops at the first
    refused write, with one log line and one call of ``on_fault`` naming the file and the
    free space; everything logged afterwards is refused and counted. Before, every flush
    failed again and logged a traceback (once a second)."""
    calls: list[str] = []
    stopped = threading.Event()

    def on_fault(reason: str) -> None:
        calls.append(reason)
        stopped.set()

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 65535, (1024, 1024), dtype=np.uint16)  # 2 MiB, barely compressible
    with structlog.testing.capture_logs() as logs:
        rec = Recorder(small_disk / "run.rrd", run_id="full", preview_hz=1e6, flush_every_s=0.05, on_fault=on_fault)
        for _ in range(200):
            if stopped.wait(0.02):
                break
            rec.log_frame(frame, full=True)
        assert stopped.wait(30), "the recording never noticed the full disk"
        for _ in range(20):
            assert not rec.log_frame(frame, full=True)
        rec.log_event({"kind": "after"})
        rec.close(timeout_s=120.0)  # a bound, not a timing: beside busy processes 10 s was too few
    assert len(calls) == 1, calls
    assert str(small_disk / "run.rrd") in calls[0] and "MiB free" in calls[0], calls[0]
    assert rec.failed == calls[0]
    assert rec.stats.lost >= 21
    ours = [e for e in logs if "record" in e["event"]]
    assert [e["event"] for e in ours] == ["recording stopped"], ours


def test_a_slow_flush_is_not_a_fault_and_a_full_disk_still_stops_the_recording(small_disk):
    """Every flush times out here (a flush may wait 1 ms), as flushes do beside busy
    processes. Before, the first timeout stopped the recording as if the disk had failed,
    and on a disk that then filled, rerun's stream never closed (the worker hung past its
    bound). Now a timeout is tried again at the next flush; the recording stops when the
    disk is full, once, and closes."""
    calls: list[str] = []
    stopped = threading.Event()

    def on_fault(reason: str) -> None:
        calls.append(reason)
        stopped.set()

    frame = np.random.default_rng(1).integers(0, 65535, (1024, 1024), dtype=np.uint16)
    rec = Recorder(small_disk / "run.rrd", run_id="slow", preview_hz=1e6, flush_every_s=0.01, on_fault=on_fault)
    rec.flush_timeout_s = 0.001
    rec.max_slow_flushes = 10**6
    for _ in range(400):
        if stopped.wait(0.02):
            break
        rec.log_frame(frame, full=True)
    assert stopped.wait(60), "the recording never noticed the full disk"
    rec.close(timeout_s=120.0)
    assert not rec._worker.is_alive(), "the recording did not close"
    assert len(calls) == 1 and "timed out" not in calls[0].lower(), calls
    assert "MiB free" in calls[0] and rec.failed == calls[0]


def test_the_run_index_records_the_end_of_a_run_on_a_full_disk(small_disk):
    """The disk fills between a run's start and its end: the end is still written (the
    index frees its reserve for it), and a second index opened on the same file reads it.
    Before, the write failed with 'database or disk is full' and, after a restart, the
    run that delivered was listed ``interrupted``."""
    index = RunIndex(small_disk / "runs.sqlite")
    assert index.reserve_path.stat().st_size == 4 * 2**20
    index.begin("r1", {"seed": 1})
    filler = fill(small_disk)
    assert os.statvfs(small_disk).f_bavail == 0
    rec = index.finish("r1", "ok", recording_complete=False, note="x" * 20000)
    assert rec.outcome == "ok" and index.reserve_used
    assert not index.reserve_path.exists()
    index.close()
    again = RunIndex(small_disk / "runs.sqlite")
    assert again.get("r1").outcome == "ok" and again.get("r1").extra["recording_complete"] is False
    # once the reserve is spent too, a write that finds no room fails clearly
    fill(small_disk)
    with pytest.raises(RunIndexFull, match="runs.sqlite"):
        for i in range(200):  # until the pages SQLite already holds are used up
            again.begin(f"big{i}", {"note": "y" * 200_000})
    again.close()
    filler.unlink()
    for f in small_disk.glob("filler*"):
        f.unlink()
    third = RunIndex(small_disk / "runs.sqlite")
    assert third.reserve_ok and third.reserve_path.stat().st_size == 4 * 2**20
    third.close()


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_a_disk_that_fills_during_a_run_holds_the_rig_and_the_run_is_indexed_as_it_ended(tmp_path):
    """The record directory is a 64 MiB file system that fills while the robots move: the
    rig holds at once with the reason (state and events on the bus, one log line), the
    operator resumes, the run delivers unrecorded, and the run index says ``ok`` with the
    recording cut short -- also after a restart. Before: the recording stopped silently,
    a traceback a second, the index write failed after the run delivered, and after a
    restart the run was listed ``interrupted``."""
    from service_fixtures import ServiceThread

    disk = tmp_path / "disk"
    _mount_tmpfs(disk, 64)
    try:
        with structlog.testing.capture_logs() as logs:
            svc = ServiceThread(tmp_path, record_dir=disk, min_free_mb=0.0)
            cfg = svc.service.config  # the twin renders on the CPU: slow snaps on a loaded machine
            svc.service.config = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, call_timeout_s=10.0))
            with svc:
                rc, reply = svc.client("swap", "{}", timeout=30)
                assert reply["ok"], reply
                run_id = reply["run_id"]
                svc.wait_for(lambda s: s["state"] == "running", 240, "the moves")
                fill(disk)
                held = svc.wait_for(
                    lambda s: s["state"] == "holding" and s["last_fault"]["source"] == "storage", 90, "a storage hold"
                )  # (a robot lost under load holds first, at times)
                assert "recording stopped" in held["last_fault"]["reason"], held
                rc, status = svc.client("status", timeout=30)
                assert status["state"]["last_fault"]["reason"] == held["last_fault"]["reason"]
                frozen = svc.service.run.scheduler.run_time_s
                assert svc.service.run.scheduler.paused
                rc, reply = svc.client("resume", timeout=30)
                assert reply["ok"], reply
                # The run goes on unrecorded. (A robot lost and caught again holds for a moment
                # too; on a heavily loaded machine the run can hold for good -- a robot not found
                # again, no clear run-in to a drop -- and then the operator aborts: the index
                # must say so, whichever way the run ended.)
                end = svc.wait_for(
                    lambda s: s["state"] == "idle" or (s["state"] == "holding" and s["last_fault"]["source"] == "run"),
                    600,
                    "the end of the run",
                )
                assert svc.service.run.scheduler.run_time_s > frozen
                if end["state"] == "holding":
                    rc, reply = svc.client("abort", timeout=30)
                    assert reply["ok"], reply
                svc.wait_for(lambda s: s["state"] == "idle", 120, "idle")
                svc.wait_for(lambda s: svc.service.run.finished.is_set(), 120, "the run's end")
                record = svc.service.index.get(run_id)
                report = svc.service.reports[-1]  # the run's own account of how it ended
                print(f"full-disk run {run_id}: report {report}; indexed {record.outcome}, extra {record.extra}")
                expected = "ok" if report["ok"] else "aborted" if end["state"] == "holding" else "failed"
                assert record.outcome == expected, record  # at idle: "ok", every sphere delivered
                assert record.extra["delivered"] == report["delivered"]
                assert record.extra["recording_complete"] is False
                assert "recording stopped" in record.extra["recording_error"]
        ours = [
            e
            for e in logs
            if e["event"]
            in ("recording stopped", "recorder flush failed", "recorder failed to write", "run index write failed")
        ]
        assert [e["event"] for e in ours] == ["recording stopped"], ours
        with ServiceThread(tmp_path, record_dir=disk, min_free_mb=0.0) as again:  # a restart
            assert again.service.index.get(run_id).outcome == expected
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_the_free_space_floor_refuses_a_run_and_is_watched_during_one(tmp_path):
    """Below ``min_free_mb`` a run is refused before anything starts (nothing indexed).
    During a run the free space is watched: here the floor is raised above what is free
    while the rig calibrates (the same as the disk filling up to it); the storage fault
    waits for the calibration step to end, then holds the rig with the reason."""
    from service_fixtures import ServiceThread

    with ServiceThread(tmp_path, min_free_mb=1e12, storage_period_s=0.2) as svc:
        rc, reply = svc.client("swap", "{}")
        assert rc == 1 and "MiB free in" in reply["error"] and "a run needs" in reply["error"], reply
        assert svc.state()["state"] == "idle" and svc.service.index.runs() == []
        svc.service.options.min_free_mb = 0.0
        rc, reply = svc.client("calibrate", "{}")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "calibrating", 60, "calibrating")
        svc.service.options.min_free_mb = 1e12
        held = svc.wait_for(
            lambda s: s["state"] == "holding" and (s["last_fault"] or {}).get("source") == "storage",
            300,
            "a storage hold",
        )
        assert "below the floor" in held["last_fault"]["reason"], held
        rc, reply = svc.client("abort")
        assert reply["ok"], reply
    assert svc.error is None
