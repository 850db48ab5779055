"""Soak: the service on the simulated rig runs tasks back to back for ``OETDM_SOAK_MINUTES``
(default 10): two swaps, then a harvest of every sphere in view to a depot (and a fresh
sample: the spheres scattered as at the start), over and over, with random pauses and
resumes and one camera unplug per run (held, cleared, resumed). The ticks run on their own
thread (``oetdm run --tick-thread``; ``OETDM_SOAK_TICKS=loop`` keeps them on the event loop).
Memory (RSS), open file descriptors, threads, missed scheduler ticks and faults survived are
measured and printed; growth and missed ticks must stay within generous bounds.
Growth is counted from the end of the first run that reached the moves: a run held in
calibration has not yet warmed up detection, planning (numba) and the pattern painter. The
figures are printed also when the soak fails part-way (a run that hangs, a refused command).

    OETDM_SOAK_MINUTES=10 .venv/bin/python -m pytest -m slow -s tests/test_soak.py
    OETDM_SOAK_LOCKSTEP=1 OETDM_SOAK_MINUTES=60 .venv/bin/python -m pytest -m slow -s tests/test_soak.py

By default the simulated rig runs in real time (the world's physics steps with the wall
clock the daemon schedules by), so an hour of harvesting takes an hour. With
``OETDM_SOAK_LOCKSTEP=1`` the service is ``oetdm run --sim --lockstep``: the minutes are
simulated ones (the world steps with the daemon's clock; it jumps while a run works by
itself and follows the wall clock while the soak waits between commands), and the
figures give the simulated-to-real ratio. The soak's own waits between commands stay on
the wall clock: they are an operator's, and in lockstep they land wherever the run has got to.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from oetdm.daemon.heap import trim_heap
from oetdm.daemon.run import RunSettings
from service_fixtures import ServiceThread, free_point

MINUTES = float(os.environ.get("OETDM_SOAK_MINUTES", "10"))
TICKS_ON_THREAD = os.environ.get("OETDM_SOAK_TICKS", "thread") != "loop"
LOCKSTEP = os.environ.get("OETDM_SOAK_LOCKSTEP", "0") not in ("", "0")
RSS_GROWTH_MIB = 300.0  # after the first run that moved (caches, numba, GL, Rerun warmed up)
FD_GROWTH = 16
THREAD_GROWTH = 8  # idle AnyIO workers come and go; a leak per run (Rerun's were 4) does not
MISSED_TICKS_PER_RUN = 3


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def threads() -> int:
    """Native threads of this process (Python's and the libraries' own)."""
    return len(os.listdir("/proc/self/task"))


def _one_run(
    svc: ServiceThread, rng: np.random.Generator, figures: dict, command: str, payload: dict
) -> tuple[dict, bool]:
    """One task with a random pause/resume and a camera unplug during the moves; the final
    status and whether the run reached the moves."""
    rc, reply = svc.client(command, json.dumps(payload))
    assert reply["ok"], reply
    # The run starts in the background: until it leaves idle, "idle" would mean "done".
    svc.wait_for(lambda s: s["state"] != "idle", 60, "the run to start")
    st = svc.wait_for(lambda s: s["state"] in ("running", "holding", "idle"), 300, "the moves")
    moved = st["state"] == "running"
    if moved:
        time.sleep(float(rng.uniform(0.5, 6.0)))
        if svc.state()["state"] == "running":
            rc, reply = svc.client("pause")
            if reply["ok"]:
                time.sleep(float(rng.uniform(0.2, 2.0)))
                rc, reply = svc.client("resume")
                assert reply["ok"], reply
                figures["pauses"] += 1
        time.sleep(float(rng.uniform(0.5, 6.0)))
        if svc.state()["state"] == "running":
            camera = svc.service.rig.twins["camera"]
            camera.faults.inject("unplug")
            try:
                held = svc.wait_for(
                    lambda s: (
                        s["state"] == "idle" or (s["state"] == "holding" and "camera" in json.dumps(s["last_fault"]))
                    ),
                    60,
                    "a hold for the camera",
                )
            finally:
                camera.faults.clear()
            if held["state"] == "holding":
                assert "camera" in json.dumps(held["last_fault"])
                time.sleep(2.0)
                for _ in range(20):  # until the health watch sees the camera back
                    rc, reply = svc.client("resume")
                    if reply["ok"]:
                        figures["faults_survived"] += 1
                        break
                    time.sleep(0.5)
                assert reply["ok"], reply
    end = svc.wait_for(lambda s: s["state"] in ("idle", "holding"), 600, "the run to end")
    run = svc.service.run
    if run is not None and run.scheduler is not None:
        figures["missed_ticks"].append(run.scheduler.stats.missed)
        figures["ticks"] += run.scheduler.stats.ticks
    if end["state"] == "holding":  # the run could not go on (e.g. no plan): end it, go on
        figures["held"].append(end["last_fault"]["reason"])
        rc, reply = svc.client("abort")
        assert reply["ok"], reply
        svc.wait_for(lambda s: s["state"] == "idle", 60, "idle after abort")
    rc, reply = svc.client("status")
    assert rc == 0 and reply["ok"], reply
    return reply, moved


def scatter_again(svc: ServiceThread, layout_xy: np.ndarray) -> None:
    """A fresh sample after a harvest: the spheres back where the layout had them (those a
    robot stands on or carries stay put), so the swaps that follow have targets to swap."""
    world = svc.service.rig.world
    reach = world.params.robot.shape.outer_radius + 30.0
    with svc.service.rig.world_lock:
        for i, xy in enumerate(layout_xy):
            free = all(np.hypot(*(xy - r)) > reach for r in world.rob_xy)
            if world.sph_carrier[i] < 0 and free:
                world.sph_xy[i] = xy


def live_objects() -> dict[str, int]:
    """How many runs, recorders, schedulers and painters are still alive (one each at most
    once a run is over: the service keeps the last run), and Python's threads by name."""
    from oetdm.daemon.engine import RunEngine
    from oetdm.daemon.recorder import Recorder
    from oetdm.daemon.run import SwapRun
    from oetdm.daemon.scheduler import PatternScheduler
    from oetdm.pipeline.patterns import PatternPainter

    gc.collect()
    kinds = (RunEngine, SwapRun, Recorder, PatternScheduler, PatternPainter)
    counts = {k.__name__: 0 for k in kinds}
    for obj in gc.get_objects():
        for k in kinds:
            if isinstance(obj, k):
                counts[k.__name__] += 1
    names = collections.Counter(t.name.split("-")[0].rstrip("_0123456789 ") or t.name for t in threading.enumerate())
    return {**counts, "python_threads": dict(names)}


def sample(objects: bool = False) -> dict:
    """RSS (MiB), open file descriptors and threads of this process now (and, if asked,
    what is still alive)."""
    out = {"rss_mib": round(rss_mib(), 1), "fds": open_fds(), "threads": threads()}
    if not objects:
        return out
    return {**out, "alive": live_objects(), "rss_after_trim_mib": round(rss_after_trim_mib(), 1)}


def rss_after_trim_mib() -> float:
    """RSS once glibc has handed its free heap pages back (``malloc_trim``; the daemon does
    the same when a run ends): what is left is memory in use."""
    trim_heap()
    return rss_mib()


@pytest.mark.slow
@pytest.mark.timeout(int(MINUTES * 60) + 900)
def test_soak_swaps_and_harvests_with_pauses_and_camera_unplugs(tmp_path):
    rng = np.random.default_rng(2026)
    figures: dict = {
        "runs": 0,
        "ok": 0,
        "harvests": 0,
        "delivered": 0,
        "pauses": 0,
        "faults_survived": 0,
        "ticks": 0,
        "ticks_on": "thread" if TICKS_ON_THREAD else "loop",
        "missed_ticks": [],
        "held": [],
        "warm_after_run": None,
        "per_run": [],
    }
    t0 = time.monotonic()
    if LOCKSTEP:  # simulated time: the ticks on the loop, as a lockstep run keeps them
        figures["ticks_on"] = "lockstep loop"
        svc = ServiceThread(tmp_path, lockstep=True)
    else:
        svc = ServiceThread(tmp_path, run=RunSettings(tick_thread=TICKS_ON_THREAD))
    config = svc.service.config
    svc.service.config = dataclasses.replace(
        config, projector=dataclasses.replace(config.projector, realtime_priority=10)
    )
    load_at_start = [round(x, 1) for x in os.getloadavg()]
    with svc:
        depot = free_point(svc.service.rig.world)
        layout_xy = svc.service.rig.world.sph_xy.copy()
        start, warm = sample(), None
        sim_t0 = svc.service.now()  # the service's time: simulated in lockstep
        try:
            while (
                warm is None
                or figures["runs"] <= figures["warm_after_run"]
                or svc.service.now() - sim_t0 < MINUTES * 60
            ):
                if figures["runs"] % 3 == 2:
                    status, moved = _one_run(svc, rng, figures, "harvest", {"depots": [list(depot)]})
                    figures["harvests"] += 1
                    last = status["last_run"] or {}
                    figures["delivered"] += int(last.get("delivered") or 0)
                    scatter_again(svc, layout_xy)
                else:
                    status, moved = _one_run(svc, rng, figures, "swap", {})
                figures["runs"] += 1
                ok = bool(
                    status["last_run"]
                    and status["last_run"]["ok"]
                    and status["last_run"]["run_id"] == status["runs"][-1]["run_id"]
                )
                figures["ok"] += ok
                now = sample(objects=True)
                figures["per_run"].append(
                    [
                        (status["last_run"] or {}).get("kind"),
                        ok,
                        now["rss_mib"],
                        now["rss_after_trim_mib"],
                        now["threads"],
                        now["alive"],
                    ]
                )
                if warm is None and (moved or figures["runs"] >= 3):
                    warm, figures["warm_after_run"] = sample(), figures["runs"]
        finally:  # the figures so far, also when a run hangs or fails
            end = sample()
            bus = svc.service.bus.counters
            projector = svc.service.rig.projector
            shown = projector.timing()
            run = svc.service.run
            wall_s, rig_s = time.monotonic() - t0, svc.service.now() - sim_t0
            report = {
                "minutes": round(wall_s / 60, 1),
                "lockstep": LOCKSTEP,
                "rig_minutes": round(rig_s / 60, 1),  # simulated in lockstep, else the wall's
                "rig_over_wall": round(rig_s / wall_s, 2),
                **{k: v for k, v in figures.items() if k not in ("missed_ticks", "ticks")},
                "start": start,
                "warm": warm,
                "end": end,
                "ticks": figures["ticks"],
                "missed_ticks_per_run": figures["missed_ticks"],
                "bus": {
                    "queries": bus.queries,
                    "replied_ok": bus.replied_ok,
                    "replied_error": bus.replied_error,
                    "busy": bus.busy,
                },
                "ticker_priority": run.scheduler.priority if run and run.scheduler else None,
                "projector": {
                    "priority": getattr(projector, "priority", None),  # the direct hand-over (lockstep) has none
                    "submitted": shown.submitted,
                    "presented": shown.presented,
                    "replaced": shown.replaced,
                },
                "load_average": {"start": load_at_start, "end": [round(x, 1) for x in os.getloadavg()]},
            }
            print("\nsoak figures: " + json.dumps(report))
    assert svc.error is None
    assert end["rss_mib"] - warm["rss_mib"] <= RSS_GROWTH_MIB, report
    assert end["fds"] - warm["fds"] <= FD_GROWTH, report
    assert end["threads"] - warm["threads"] <= THREAD_GROWTH, report
    assert all(m <= MISSED_TICKS_PER_RUN for m in figures["missed_ticks"]), report
    assert figures["faults_survived"] >= 1, report
    assert figures["ok"] >= max(1, figures["runs"] // 2), report
