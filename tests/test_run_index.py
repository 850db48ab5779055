"""The run index: begin/finish/recover, restarts, and a SIGKILLed writer's run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from oetdm.daemon.run_index import RunIndex, RunIndexError, config_digest, state_directory

ROOT = Path(__file__).resolve().parents[1]


def test_begin_then_finish_records_the_run(tmp_path: Path) -> None:
    with RunIndex(tmp_path / "runs.sqlite") as index:
        rec = index.begin(
            "r1", {"config_digest": "sha256:ab", "seed": 3, "recording": tmp_path / "r1.rrd", "robots": 4}
        )
        assert rec.outcome == "running" and not rec.finished and rec.pid == os.getpid()
        assert rec.extra == {"robots": 4} and rec.recording == str(tmp_path / "r1.rrd")
        done = index.finish("r1", "ok", spheres_done=8)
    assert done.outcome == "ok" and done.finished
    assert done.ended_at is not None and done.ended_at >= done.started_at
    assert done.extra == {"robots": 4, "spheres_done": 8}
    assert (done.seed, done.config_digest) == (3, "sha256:ab")


def test_index_survives_reopening_and_lists_oldest_first(tmp_path: Path) -> None:
    path = tmp_path / "state" / "runs.sqlite"
    with RunIndex(path) as index:
        index.begin("a", {"started_at": 100.0})
        index.begin("b", {"started_at": 50.0})
        index.finish("b", "aborted", reason="operator")
    with RunIndex(path) as index:
        assert [r.run_id for r in index.runs()] == ["b", "a"]
        assert [r.run_id for r in index.runs(outcome="running")] == ["a"]
        assert index.get("b").extra == {"reason": "operator"}
        assert index.recover() == []  # "a" belongs to this live process


def test_bad_calls_are_refused_and_change_nothing(tmp_path: Path) -> None:
    with RunIndex(tmp_path / "runs.sqlite") as index:
        index.begin("r1")
        with pytest.raises(RunIndexError, match="already in the index"):
            index.begin("r1")
        with pytest.raises(RunIndexError, match="expected one of"):
            index.finish("r1", "great")
        with pytest.raises(RunIndexError, match="not in the index"):
            index.finish("nope", "ok")
        with pytest.raises(RunIndexError, match="seed"):
            index.begin("r2", {"seed": "3"})
        with pytest.raises(RunIndexError, match="NaN"):
            index.finish("r1", "ok", error_um=float("nan"))
        assert [(r.run_id, r.outcome) for r in index.runs()] == [("r1", "running")]
        index.finish("r1", "failed")
        with pytest.raises(RunIndexError, match="already finished"):
            index.finish("r1", "ok")


WRITER = textwrap.dedent("""
    import sys, time
    from oetdm.daemon.run_index import RunIndex
    index = RunIndex(sys.argv[1])
    index.begin("crashed", {"seed": 7, "recording": "/var/lib/oetdm/crashed.rrd"})
    index.begin("clean", {"seed": 8})
    index.finish("clean", "ok")
    print("begun", flush=True)
    time.sleep(60)
""")


def test_sigkilled_writer_run_shows_as_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "runs.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "begun"
        with RunIndex(path) as index:  # while it runs: not interrupted
            assert index.recover() == []
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    with RunIndex(path) as index:  # "the next start"
        marked = index.recover()
        assert [r.run_id for r in marked] == ["crashed"]
        crashed = index.get("crashed")
        assert crashed.outcome == "interrupted" and crashed.seed == 7
        assert "recovered_at" in crashed.extra and str(proc.pid) in crashed.extra["detail"]
        assert index.get("clean").outcome == "ok"
        assert index.recover() == []  # idempotent
        with pytest.raises(RunIndexError, match="already finished"):
            index.finish("crashed", "ok")


def test_config_digest_and_state_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "rig.toml"
    f.write_text("[rig]\nname = 'rig0'\n")
    assert config_digest(f) == config_digest(f.read_text()) == config_digest(f.read_bytes())
    assert config_digest(f).startswith("sha256:") and config_digest(b"x") != config_digest(b"y")
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/oetdm:/var/lib/other")
    assert state_directory() == Path("/var/lib/oetdm")
    monkeypatch.delenv("STATE_DIRECTORY")
    assert state_directory().parts[-2:] == ("state", "oetdm")
