"""``oetdm demo`` end to end, as a user runs it: the swap on the simulated rig, and the
recording read back from the file (not trusted from the writer)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from oetdm.daemon.recording_reader import read_recording


def run_demo(tmp_path, *args: str) -> dict:
    record = tmp_path / "demo.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "oetdm", "demo", "--json", "--record", str(record), *args],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.stdout.strip(), proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    summary["returncode"] = proc.returncode
    return summary


def check_swap(summary: dict) -> None:
    assert summary["ok"], (summary["error"], summary["spheres"], summary["contacts"])
    assert summary["returncode"] == 0
    assert len(summary["spheres"]) == 3
    for sphere in summary["spheres"]:
        assert sphere["error_um"] <= 15.0
        assert not sphere["carried"]
    # A swap: every goal is where another sphere lay when it was first seen (a start may
    # have moved a little since, if the closed loop saw the sphere drift and re-planned).
    starts = [s["start"] for s in summary["spheres"]]
    for sphere in summary["spheres"]:
        others = [p for p in starts if p != sphere["start"]]
        assert min(math.dist(sphere["goal"], p) for p in others) <= 10.0
    assert set(summary["durations_s"]) == {"collect", "transport", "release"}
    assert summary["contacts"] == 0
    assert summary["calibration_rms_px"] < 0.5
    assert summary["scheduler"]["ticks"] > 100


@pytest.mark.timeout(900)
def test_demo_swaps_three_spheres_in_closed_loop_and_the_recording_reads_back(tmp_path):
    summary = run_demo(tmp_path, "--seed", "1", "--mode", "closed")
    check_swap(summary)
    assert summary["mode"] == "closed loop"
    rec = read_recording(summary["recording"])
    assert rec.complete
    entities = set(rec.rows)
    for prefix in (
        "camera/",
        "detections/",
        "plan/collect/",
        "plan/transport/",
        "plan/release/",
        "projector/",
        "robots/",
        "timing/",
    ):
        assert any(e.startswith(prefix) for e in entities), (prefix, sorted(entities))
    assert rec.rows["state"] >= 6  # calibrating, detecting, planning, 3 stages, ...
    assert rec.rows.get("events", 0) >= 6
    assert rec.properties["run"]["seed"] == 1
    assert rec.blueprints >= 1


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_by_default_runs_closed_then_open_loop_and_compares(tmp_path):
    """The README's first command as it is: both modes, each in a recording of its own."""
    both = run_demo(tmp_path, "--seed", "1")
    assert both["ok"] == both["closed"]["ok"] and both["returncode"] == (0 if both["ok"] else 1)
    check_swap({**both["closed"], "returncode": both["returncode"]})
    assert both["closed"]["mode"] == "closed loop" and both["open"]["mode"] == "open loop"
    assert both["open"]["max_lag_um"] == {}  # open loop has no camera feedback to measure lag
    assert len(both["open"]["spheres"]) == 3 and both["open"]["scheduler"]["ticks"] > 100
    assert both["open"]["recording"] != both["closed"]["recording"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "args", [("--seed", "2", "--mode", "closed"), ("--seed", "3", "--mode", "closed"), ("--seed", "4", "--open-loop")]
)
def test_demo_on_more_seeds_and_open_loop(tmp_path, args):
    check_swap(run_demo(tmp_path, *args))


def test_demo_refuses_bad_arguments():
    proc = subprocess.run(
        [sys.executable, "-m", "oetdm", "demo", "--robots", "0"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "--robots must be 1 to 6" in proc.stderr


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("seed", ["33", "32"])
def test_demo_delivers_on_seeds_that_lost_spheres_in_transport(tmp_path, seed):
    """Seeds on which the closed loop once left spheres behind in transport (two on 33,
    one on 32, at a load average of 2-8): every sphere delivered, whatever slipped out on
    the way collected again."""
    summary = run_demo(tmp_path, "--seed", seed, "--mode", "closed")
    check_swap(summary)
    assert summary["undelivered"] == []
    for r in summary["recollects"]:  # each lost target was noticed and brought back
        assert r["collected_again"] or r["state"] == "held", r


def test_a_second_demo_finds_its_own_port_when_7447_is_taken():
    """Two demos at once (or a demo beside a service on 7447): the second opens its bus on
    another port instead of failing on the first's (before, a free-port check let the
    second pick 7447 when the first had not bound it yet)."""
    from oetdm.daemon.demo import _open_bus
    from oetdm.daemon.state import StateMachine

    async def main():
        first, p1 = await _open_bus(None, StateMachine())
        try:
            second, p2 = await _open_bus(None, StateMachine())
            second.close()
        finally:
            first.close()
        return p1, p2

    import anyio

    p1, p2 = anyio.run(main)
    assert p1 != p2
