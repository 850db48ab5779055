"""The lockstep simulation: the event loop on simulated time, the world stepped to it, and
a demo that does the same twice for a seed whatever else the machine (or the process) is
doing."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import anyio
import anyio.to_thread
import numpy as np
import pytest
from oetdm.daemon.clock import LoopClock, run_lockstep
from oetdm.daemon.demo import DemoOptions, build_world, run_demo, run_lockstep_demo
from oetdm.daemon.recording_reader import column_values
from oetdm.sim.clock import LockstepWorld

#: the summary's fields that are wall time (or name a file / port), not the run's behaviour
WALL_FIELDS = ("wall_s", "durations_s", "detect_s", "plan_s", "recording", "zenoh", "sim_over_wall")
WALL_SCHEDULER_FIELDS = ("render_ms_median", "render_ms_p99")


def test_the_loop_jumps_to_its_next_timer_and_stands_still_while_a_worker_thread_works():
    async def main():
        clock = LoopClock().bind()
        assert clock.simulated
        t0 = clock.now()
        ticks: list[float] = []

        async def ticker() -> None:
            for _ in range(120):
                await clock.sleep_until(clock.now() + 1 / 60)
                ticks.append(clock.now())

        def work() -> tuple[float, float]:
            before = clock.now()
            sum(i * i for i in range(300_000))  # real CPU time, none of it simulated
            return before, clock.now()

        async with anyio.create_task_group() as tg:
            tg.start_soon(ticker)
            seen = await anyio.to_thread.run_sync(work)
        await anyio.sleep(3600.0)  # an hour of simulated time, at once
        return t0, seen, ticks, clock.now()

    t0, seen, ticks, end = run_lockstep(main)
    assert seen == (t0, t0)  # the ticker could not move the time while the worker worked
    assert len(ticks) == 120 and ticks[-1] - t0 == pytest.approx(2.0, abs=1e-6)
    assert np.allclose(np.diff([t0, *ticks]), 1 / 60, atol=1e-9)  # every deadline met exactly
    assert end - t0 == pytest.approx(3602.0, abs=1e-6)


def test_a_paced_loop_follows_the_wall_clock_and_jumps_again_when_the_pacing_ends():
    """A daemon that waits for its operator (paced) waits for real, with the simulated time
    following; a run (not paced) jumps. Only lower bounds on wall time are asserted: a busy
    machine makes a wait longer, never shorter."""
    import asyncio
    import time

    async def main():
        loop = asyncio.get_running_loop()
        paced = True
        loop.pace(lambda: paced)
        clock = LoopClock().bind()
        w0, t0 = time.monotonic(), clock.now()
        await anyio.sleep(0.3)
        paced_wall, paced_sim = time.monotonic() - w0, clock.now() - t0
        paced = False
        t1 = clock.now()
        await anyio.sleep(3600.0)
        return paced_wall, paced_sim, clock.now() - t1

    paced_wall, paced_sim, jumped = run_lockstep(main)
    assert paced_wall >= 0.29 and paced_sim >= 0.3 - 1e-9
    assert paced_sim <= paced_wall + 1e-3  # the simulated time never ran ahead of the wall clock
    assert jumped == pytest.approx(3600.0, abs=1e-6)


def _light_near_robots(world, radius_px: float = 60.0) -> np.ndarray:
    """A DMD image lit in a disc beside each robot (it drives them)."""
    h, w = world.params.optics.dmd_shape
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w), np.uint8)
    for x, y in world.sample_to_dmd(world.rob_xy + np.array([40.0, 0.0])):
        img[(xx - x) ** 2 + (yy - y) ** 2 < radius_px**2] = 255
    return img


def test_the_world_is_stepped_to_the_clock_and_each_image_acts_from_its_simulated_time():
    """Beside a busy thread: a world on its own thread (or on the wall clock) would be at
    the wall time that passed, and the images would act from wall-clock moments."""
    world, reference = build_world(5, 2), build_world(5, 2)
    a, b = _light_near_robots(world), np.zeros(world.params.optics.dmd_shape, np.uint8)
    stop = threading.Event()

    def busy() -> None:
        while not stop.is_set():
            pass

    async def main() -> float:
        clock = LoopClock().bind()
        with LockstepWorld(world, clock.now):
            world.show(a)
            await anyio.sleep(0.5)
            world.show(b)
            await anyio.sleep(0.25)
            world.show(a)
            await anyio.sleep(0.75)
            assert world.catch_up is not None
            world.catch_up()  # a camera looks
            return clock.now()

    spinner = threading.Thread(target=busy, daemon=True)
    spinner.start()
    try:
        end = run_lockstep(main)
    finally:
        stop.set()
        spinner.join()
    for img, dt in ((a, 0.5), (b, 0.25), (a, 0.75)):
        reference.show(img)
        reference.advance(dt, 0.01)
    assert end == pytest.approx(1.5) and world.t_s == pytest.approx(reference.t_s, abs=1e-9)
    assert not np.allclose(reference.rob_xy, build_world(5, 2).rob_xy, atol=1.0)  # the light moved them
    np.testing.assert_array_equal(world.rob_xy, reference.rob_xy)
    np.testing.assert_array_equal(world.sph_xy, reference.sph_xy)


def test_a_lockstep_demo_refuses_an_ordinary_event_loop(tmp_path):
    with pytest.raises(RuntimeError, match="LockstepLoop"):
        anyio.run(run_demo, DemoOptions(seed=1, robots=2, record=tmp_path / "x.rrd", lockstep=True))


def _behaviour(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in WALL_FIELDS}
    out["scheduler"] = {k: v for k, v in summary["scheduler"].items() if k not in WALL_SCHEDULER_FIELDS}
    return out


@pytest.mark.timeout(1200)  # a hang guard: simulated time does the same at any load, only slower
def test_two_lockstep_demos_of_a_seed_do_the_same_even_beside_a_busy_process(tmp_path):
    quiet = run_lockstep_demo(DemoOptions(seed=1, robots=2, record=tmp_path / "quiet.rrd"))
    # a process that takes a core (niced, so it only takes what is spare): a wall-clock
    # run's ticks, frames and physics would all land elsewhere
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=lambda: os.nice(19))
    try:
        loaded = run_lockstep_demo(DemoOptions(seed=1, robots=2, record=tmp_path / "loaded.rrd"))
    finally:
        spinner.kill()
        spinner.wait()
    assert quiet["ok"], (quiet["error"], quiet["spheres"])
    assert quiet["lockstep"] and quiet["physics_time_lost_s"] == 0.0 and quiet["sim_s"] > 10.0
    assert quiet["scheduler"]["missed"] == 0 and quiet["scheduler"]["jitter_ms_p99"] == 0.0
    assert _behaviour(quiet) == _behaviour(loaded)
    assert [s["final"] for s in quiet["spheres"]] == [s["final"] for s in loaded["spheres"]]
    # the recording's timeline is the simulated time too: the same moments in both files
    quiet_t = sorted(column_values(tmp_path / "quiet.rrd", "events", "time"))
    assert len(quiet_t) >= 5, quiet_t  # the state's changes and the run's events
    assert quiet_t == sorted(column_values(tmp_path / "loaded.rrd", "events", "time"))
    assert quiet_t[-1].total_seconds() <= quiet["sim_s"] + 1.0
