"""Benchmark: the pattern scheduler at 60 Hz with 5 robots and 40 annuli, beside the daemon's
other threads.

Runs the real :class:`daemon.scheduler.PatternScheduler` for ``--minutes`` (default 2;
DESIGN §7 asks for 10) on the simulated rig as ``oetdm run --sim`` builds it
(:func:`devices.rig.open_rig`: the projector twin's GL window, headless, read back into the
world; the camera twin; the stage twin), a seeded world of 5 robots and 20 spheres. With
``--beside daemon`` (default) the rest of a run's threads work meanwhile, as in
``daemon/run.py``: the physics thread (:class:`sim.clock.RealTimeWorld`), tracking at 8 Hz
(camera snap, then ``track_robots`` in a worker thread) and the Rerun recorder logging the
patterns and tick timing. ``--beside physics`` keeps only the physics thread, ``none``
nothing. Prints render time, tick lateness (jitter: a tick's start after its deadline),
missed ticks and the machine.

    .venv/bin/python tests/bench/bench_scheduler.py [--minutes 10] [--beside physics]
        [--ticker loop|thread|loop-yield] [--rt-priority 0] [--gl-priority 10] [--no-tune] [--gl none]

By default the ticks run as the daemon should run them: on the scheduler's ticker thread
(``submit=``) at ``SCHED_FIFO`` priority 10 (``--rt-priority 0``: normal scheduling; the
header says what the thread got), after :func:`daemon.scheduler.tune_interpreter_for_ticks`
(``--no-tune``: Python's 5 ms switch interval). ``--ticker loop`` ticks on the event loop
(what ``daemon/run.py`` does until it passes ``submit``); ``--ticker loop-yield --no-tune
--rt-priority 0`` is the scheduler as it was before (its spin gave the GIL away).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import anyio
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import describe  # noqa: E402
from oetdm.daemon.clock import WallClock  # noqa: E402
from oetdm.daemon.heap import freeze_startup_objects  # noqa: E402
from oetdm.daemon.logs import configure_logging  # noqa: E402
from oetdm.daemon.scheduler import PatternScheduler, tune_interpreter_for_ticks  # noqa: E402
from oetdm.devices.config import load_rig_config  # noqa: E402
from oetdm.devices.rig import open_rig, start_world  # noqa: E402
from oetdm.pipeline.mission import StagePlan  # noqa: E402
from oetdm.pipeline.patterns import PatternPainter  # noqa: E402
from oetdm.pipeline.tracking import TrackingParams, track_robots  # noqa: E402
from oetdm.pipeline.trajectory import PoseTrack  # noqa: E402
from oetdm.sim.layout import random_layout  # noqa: E402
from oetdm.sim.world import World  # noqa: E402

SIM_CONFIG = ROOT / "deploy" / "rig.sim.toml"
RATE_HZ = 60.0


def circle_track(cx: float, cy: float, r: float, speed: float, duration: float, phase: float) -> PoseTrack:
    """A robot going round a circle (centre µm, radius µm) at ``speed`` µm/s for ``duration`` s."""
    t = np.arange(0.0, duration + 0.05, 0.05)
    a = phase + speed * t / r
    rows = np.stack([t, cx + r * np.cos(a), cy + r * np.sin(a), a + math.pi / 2], axis=1)
    return PoseTrack(rows)


def stage_for(world: World, duration_s: float) -> StagePlan:
    """5 robots going round 150 µm circles from where they lie (65 µm/s), 40 annuli held."""
    x0, y0, x1, y1 = world.working_area_um(margin_px=80)
    tracks = {}
    for k, ((x, y), _th) in enumerate(zip(world.rob_xy, world.rob_theta)):
        phase = float(k)
        tracks[k] = circle_track(
            x - 150.0 * math.cos(phase), y - 150.0 * math.sin(phase), 150.0, 65.0, duration_s, phase
        )
    annuli = [(x0 + 100 + 70 * (i % 20), y0 + 120 + 1000 * (i // 20)) for i in range(40)]
    return StagePlan("transport", tracks, hold_always=annuli, settle_s=0.0)


async def track_loop(rig, world: World, counts: dict) -> None:
    """The closed loop's tracking as ``SwapRun._track`` does it: snap, track in a worker, 8 Hz."""
    with rig.world_lock:
        robots = tuple(r for r in world.truth("camera").robots if not r.cut_by_border)
    while True:
        try:
            frame = (await rig.camera.snap()).image
        except Exception:  # a camera timeout on a starved machine: the run would hold; go on
            counts["camera_errors"] += 1
            await anyio.sleep(0.5)
            continue
        result = await anyio.to_thread.run_sync(track_robots, frame, robots, TrackingParams())
        robots = result.robots
        counts["frames"] += 1
        await anyio.sleep(1.0 / 8.0)


class YieldingClock(WallClock):
    """The loop ticks' wait before this benchmark's remedies: the spin gave the GIL away."""

    async def sleep_until(self, t_s: float) -> None:
        rest = t_s - time.monotonic() - self.spin_s
        if rest > 0:
            await anyio.sleep(rest)
        while time.monotonic() < t_s:
            time.sleep(0)


async def run(
    minutes: float,
    beside: str,
    gl: str,
    seed: int,
    ticker: str,
    rt_priority: int | None,
    spin_ms: float | None,
    gl_priority: int | None = None,
    freeze: bool = True,
) -> dict:
    world = World(random_layout(seed, n_robots=5, n_spheres=20, debris="low"), seed=seed)
    config = load_rig_config(SIM_CONFIG, sim=True)
    config = dataclasses.replace(
        config,
        rig=dataclasses.replace(config.rig, gl=gl),
        projector=dataclasses.replace(config.projector, realtime_priority=gl_priority or None),
    )
    rig = open_rig(config, world)
    painter = PatternPainter(
        tuple(rig.projector.shape), world.optics.camera_to_dmd, world.camera, world.params.robot.shape
    )
    duration = minutes * 60.0
    stage = stage_for(world, duration)
    counts = {"frames": 0, "camera_errors": 0}
    physics = None
    recorder = None
    tmp = tempfile.TemporaryDirectory()
    async with rig:
        if beside != "none":
            physics = start_world(world, rig.world_lock)
        if beside == "daemon":
            from oetdm.daemon.recorder import Recorder

            recorder = Recorder(Path(tmp.name) / "bench.rrd", run_id="bench")

        async def show(image: np.ndarray) -> None:  # SwapRun._show
            await rig.projector.show(image)
            if recorder is not None:
                recorder.log_pattern(image)

        def on_tick(_stage: str, tau: float, _poses) -> None:  # SwapRun._on_tick
            st = sched.stats
            if recorder is not None and st.ticks % 6 == 0:
                recorder.log_timing("tick_render_ms", st.render_s[-1] * 1e3)
                recorder.log_timing("tick_lateness_ms", st.lateness_s[-1] * 1e3)
                recorder.log_timing("run_time_s", tau)

        def submit(image: np.ndarray) -> None:  # the ticker thread's hand-over
            rig.projector.submit(image)
            if recorder is not None:
                recorder.log_pattern(image)

        clock = YieldingClock() if ticker == "loop-yield" else WallClock()
        if spin_ms is not None:
            clock.spin_s = spin_ms / 1e3
        sched = PatternScheduler(
            painter,
            show,
            rate_hz=RATE_HZ,
            on_tick=on_tick,
            clock=clock,
            submit=submit if ticker == "thread" else None,
            realtime_priority=rt_priority or None,
        )
        if freeze:
            freeze_startup_objects()  # as RigService.serve does once it is up
        cpu0 = time.process_time()
        try:
            async with anyio.create_task_group() as tg:
                if beside == "daemon":
                    tg.start_soon(track_loop, rig, world, counts)
                t0 = time.perf_counter()
                await sched.run_stage(stage)
                wall = time.perf_counter() - t0
                tg.cancel_scope.cancel()
        finally:
            if physics is not None:
                physics.stop()
            if recorder is not None:
                recorder.close()
            timing = rig.projector.timing()
    cpu = time.process_time() - cpu0
    tmp.cleanup()
    late = np.asarray(sched.stats.lateness_s) * 1e3
    out = sched.stats.summary()
    out.update(
        wall_s=wall,
        expected_ticks=int(round(duration * RATE_HZ)),
        presented=timing.presented,
        projector=type(rig.projector).__name__,
        tracking_hz=counts["frames"] / wall,
        camera_errors=counts["camera_errors"],
        jitter_ms_p999=float(np.percentile(late, 99.9)),
        jitter_ms_max=float(late.max()),
        late_over_2ms=int(np.sum(late > 2.0)),
        cpu_cores=cpu / wall,
        priority=sched.priority,
        spin_ms=clock.spin_s * 1e3,
        gl_priority=getattr(rig.projector, "priority", "—"),
        physics_lost_s=physics.time_lost_s if physics is not None else 0.0,
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--beside", choices=["none", "physics", "daemon"], default="daemon")
    ap.add_argument(
        "--gl",
        choices=["auto", "egl", "none"],
        default="auto",
        help="the sim rig's projector: auto/egl = the GL window twin, none = direct hand-over",
    )
    ap.add_argument("--no-tune", action="store_true", help="leave the switch interval at its default")
    ap.add_argument(
        "--ticker",
        choices=["loop", "thread", "loop-yield"],
        default="thread",
        help="ticks on the event loop, on a ticker thread (submit), or on the loop "
        "with the spin giving the GIL away (the scheduler before these remedies)",
    )
    ap.add_argument(
        "--rt-priority", type=int, default=10, help="SCHED_FIFO priority of the ticker thread (0: normal scheduling)"
    )
    ap.add_argument(
        "--gl-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority of the projector window's thread (0: normal scheduling)",
    )
    ap.add_argument(
        "--no-freeze",
        action="store_true",
        help="leave the start-up objects to the garbage collector (as before daemon/heap.py)",
    )
    ap.add_argument("--spin-ms", type=float, default=None, help="the scheduler's spin window (default 2 ms)")
    ap.add_argument("--switch-ms", type=float, default=None, help="switch interval to tune to (ms)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="also print the figures as one JSON line")
    args = ap.parse_args()
    configure_logging(level="warning")
    if not args.no_tune:
        if args.switch_ms is None:
            tune_interpreter_for_ticks()
        else:
            tune_interpreter_for_ticks(args.switch_ms / 1e3)
    switch_ms = sys.getswitchinterval() * 1e3
    r = anyio.run(
        run,
        args.minutes,
        args.beside,
        args.gl,
        args.seed,
        args.ticker,
        args.rt_priority,
        args.spin_ms,
        args.gl_priority,
        not args.no_freeze,
    )
    r.update(switch_interval_ms=switch_ms, minutes=args.minutes, beside=args.beside, ticker=args.ticker)
    print(
        f"# pattern scheduler, 60 Hz, 5 robots + 40 annuli, {args.minutes:g} min, "
        f"beside: {args.beside}, projector {r['projector']}"
    )
    print(
        f"# ticks on the {args.ticker}, priority {r['priority']}, switch interval {switch_ms:g} ms, "
        f"spin {r['spin_ms']:g} ms; projector window thread: {r['gl_priority']}; "
        f"start-up objects {'left to the collector' if args.no_freeze else 'frozen'}"
    )
    print(f"# {describe()}")
    print("| figure | value | goal |\n|---|---|---|")
    print(f"| render, median / p99 | {r['render_ms_median']:.2f} / {r['render_ms_p99']:.2f} ms | ≤ 3 ms |")
    print(
        f"| tick lateness (jitter), median / p99 | {r['jitter_ms_median']:.2f} / "
        f"{r['jitter_ms_p99']:.2f} ms | p99 ≤ 2 ms |"
    )
    print(f"| tick lateness, p99.9 / max | {r['jitter_ms_p999']:.2f} / {r['jitter_ms_max']:.2f} ms | |")
    print(f"| ticks later than 2 ms | {r['late_over_2ms']} | |")
    print(f"| ticks / expected | {r['ticks']} / {r['expected_ticks']} | |")
    print(f"| missed ticks | {r['missed']} | 0 |")
    print(f"| patterns presented by the projector | {r['presented']} | |")
    if args.beside == "daemon":
        print(
            f"| tracking beside, frames/s (camera timeouts) | {r['tracking_hz']:.1f} ({r['camera_errors']}) | 8 (0) |"
        )
    print(f"| process CPU | {r['cpu_cores']:.2f} cores | |")
    if args.beside != "none":
        print(f"| physics time lost | {r['physics_lost_s']:.2f} s | |")
    if args.json:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
