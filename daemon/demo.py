"""``oetdm demo``: the whole autonomous task on the simulated rig.

A seeded world (robots, microspheres, a little debris) behind the devices' twins: the
camera is a Python device in the Micro-Manager core rendering the world, the projector
the pyglet window read back (or the direct hand-over where no GL exists), the stage a
simulated ProScan on a pty. The run calibrates, detects, swaps the spheres of three
robots (collect, transport, release), records to Rerun, and serves the Zenoh bus on
loopback meanwhile. By default it does so twice on the same seed, closed loop and then
open loop (the seed paper's mode), and reports the two side by side. The world's ground
truth is used only to score the result.

With ``lockstep`` (``oetdm demo --lockstep``) the demo runs on simulated time
(:class:`~oetdm.daemon.clock.LockstepLoop`, run it with :func:`run_lockstep_demo`): the
world has no thread and is stepped to the daemon's clock, the projector hands each image
straight to the world (no GL window: its own thread would show images at wall-clock
moments), the ticks run on the event loop, and detection, tracking and planning are
charged to the simulated clock at ``RunSettings.charge_*_s``. It goes as fast as the CPU
allows and does the same for a seed at any load; ``sim_over_wall`` says how much faster
than real time it went.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import anyio
import numpy as np
from oetdm.daemon.bus import Bus, BusConfig, BusError, free_port
from oetdm.daemon.clock import LoopClock, on_lockstep_loop, run_lockstep
from oetdm.daemon.engine import RunEngine
from oetdm.daemon.recorder import Recorder, machine_to_recording
from oetdm.daemon.run import RunReport, RunSettings, SwapRun
from oetdm.daemon.state import State, StateMachine
from oetdm.devices.config import parse_rig_config
from oetdm.devices.rig import open_rig, start_lockstep_world, start_world
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World

if TYPE_CHECKING:
    from oetdm.sim.clock import LockstepWorld, RealTimeWorld


@dataclass(frozen=True)
class DemoOptions:
    seed: int = 0
    robots: int = 3
    record: Path | None = None
    open_loop: bool = False
    zenoh_port: int | None = None  # None: 7447 if free, else any free port
    gl: str = "auto"
    lockstep: bool = False  # simulated time, as fast as the CPU allows (run_lockstep_demo)


async def _open_bus(port: int | None, machine: StateMachine) -> tuple[Bus, int]:
    """The demo's bus, open, and its port: ``port`` if given, else 7447 or, when another
    process listens there (a second demo, a service), a free port. Trying the bind itself
    leaves no gap for another process to take the port between the check and the use."""
    if port:
        return await Bus(BusConfig.on_port(port, rig="rig0"), state=machine).open(), port
    error: BusError | None = None
    for candidate in (7447, free_port(), free_port()):
        try:
            return await Bus(BusConfig.on_port(candidate, rig="rig0"), state=machine).open(), candidate
        except BusError as exc:
            error = exc
    assert error is not None
    raise error


def build_world(seed: int, robots: int) -> World:
    """The demo's sample: ``robots`` robots, four spheres per robot, little debris."""
    layout = random_layout(seed, n_robots=robots, n_spheres=4 * robots + 2, debris="low")
    return World(layout, seed=seed)


def run_lockstep_demo(opts: DemoOptions, both: bool = False) -> dict:
    """The demo (``both``: the closed / open loop comparison) in lockstep, on a
    :class:`~oetdm.daemon.clock.LockstepLoop`."""
    opts = dataclasses.replace(opts, lockstep=True)
    return run_lockstep(run_comparison if both else run_demo, opts)


def lockstep_settings(settings: RunSettings) -> RunSettings:
    """A run's settings on the lockstep rig (:meth:`RunSettings.for_lockstep`)."""
    return settings.for_lockstep()


async def run_demo(opts: DemoOptions) -> dict:
    """Run the demo; returns the DESIGN §5 summary (µm, s)."""
    if opts.lockstep and not on_lockstep_loop():
        raise RuntimeError("a lockstep demo runs on a LockstepLoop: use run_lockstep_demo")
    world = build_world(opts.seed, opts.robots)
    gl = "none" if opts.lockstep else opts.gl  # lockstep: the image straight to the world
    config = parse_rig_config({"rig": {"name": "demo", "sim": True, "seed": opts.seed, "gl": gl}}, source="<demo>")
    rig = open_rig(config, world)
    record = opts.record or Path("runs") / f"demo_{opts.seed}.rrd"
    record.parent.mkdir(parents=True, exist_ok=True)
    settings = RunSettings(closed_loop=not opts.open_loop, resume_when_camera_back=True)  # unattended
    clock = LoopClock().bind() if opts.lockstep else None
    now = clock.now if clock is not None else time.monotonic  # the state's and the recording's time
    machine = StateMachine(clock=now)
    if opts.lockstep:
        settings = lockstep_settings(settings)
    sim_t0 = world.t_s
    start_truth = world.sph_xy.copy()
    t_wall = time.perf_counter()
    recorder = Recorder(record, run_id=f"demo-{opts.seed}", clock=now)
    try:
        recorder.set_metadata(
            {
                "seed": opts.seed,
                "robots": opts.robots,
                "mode": "open loop" if opts.open_loop else "closed loop",
                "rig": "simulated",
            }
        )
        machine_to_recording(machine, recorder)
        async with rig:
            if clock is not None:
                physics: RealTimeWorld | LockstepWorld = start_lockstep_world(world, rig.world_lock, clock.now)
            else:
                physics = start_world(world, rig.world_lock)
            try:
                bus, port = await _open_bus(opts.zenoh_port, machine)
                async with bus:
                    run = RunEngine(rig, machine, settings, recorder=recorder, clock=clock)
                    _serve_commands(bus, run, machine)
                    async with anyio.create_task_group() as tg:
                        await tg.start(bus.serve)
                        report = await run.run(SwapRun(run))
                        tg.cancel_scope.cancel()
            finally:
                physics.stop()
    finally:
        recorder.close()
    wall_s = time.perf_counter() - t_wall
    summary = summarise(report, world, start_truth, opts, record, wall_s, port, rig.projector.__class__.__name__)
    summary["physics_time_lost_s"] = round(physics.time_lost_s, 3)  # world time the busy machine dropped
    summary["physics_thread"] = physics.thread_set_up_as
    summary["lockstep"] = opts.lockstep
    summary["sim_s"] = round(world.t_s - sim_t0, 3)  # the sample's time the demo took
    summary["sim_over_wall"] = round((world.t_s - sim_t0) / wall_s, 3) if wall_s > 0 else None
    return summary


def _serve_commands(bus: Bus, run: RunEngine, machine: StateMachine) -> None:
    """Status, pause, resume and abort over Zenoh while the demo runs."""

    async def status(_req):
        return {"state": machine.snapshot.to_json()}

    async def pause(_req):
        if run.scheduler is None:
            raise ValueError("nothing is moving yet")
        run.scheduler.pause()
        machine.transition(State.PAUSED, "pause command")
        return {}

    async def resume(_req):
        if run.scheduler is None:
            raise ValueError("nothing to resume")
        run.resume_by_operator()
        return {}

    async def abort(_req):
        run.abort()
        return {}

    for verb, fn in (("status", status), ("pause", pause), ("resume", resume), ("abort", abort)):
        bus.on(verb, fn)


def summarise(
    report: RunReport,
    world: World,
    start_truth: np.ndarray,
    opts: DemoOptions,
    record: Path,
    wall_s: float,
    port: int,
    projector: str,
) -> dict:
    """The demo's JSON summary, scored against the world's ground truth (sample µm)."""
    spheres: list[dict[str, Any]] = []
    for task in [*report.tasks, *report.given_up]:  # a task given up mid-run is scored too
        # the world's sphere: the one where the run first chose it (a re-collect moves the pick)
        first = report.first_picks.get(task.target, task.pick)
        i = int(np.argmin(np.hypot(*(start_truth - first).T)))
        final = world.sph_xy[i]
        spheres.append(
            {
                "id": task.target,
                "robot": task.robot,
                "start": [round(float(v), 2) for v in first],
                "goal": [round(float(v), 2) for v in task.drop],
                "final": [round(float(v), 2) for v in final],
                "error_um": round(math.dist(final, task.drop), 2),
                "carried": bool(world.sph_carrier[i] >= 0),
            }
        )
    ok = report.ok and bool(spheres) and all(s["error_um"] <= 15.0 and not s["carried"] for s in spheres)
    return {
        "ok": ok,
        "seed": opts.seed,
        "recording": str(record),
        "mode": "open loop" if opts.open_loop else "closed loop",
        "spheres": spheres,
        "durations_s": report.durations_s,
        "detect_s": report.detect_s,
        "plan_s": report.plan_s,
        "calibration_rms_px": report.calibration_rms_px,
        "scheduler": report.scheduler,
        "max_lag_um": {str(k): round(v, 2) for k, v in report.max_lag_um.items()},
        "replans": report.replans,
        "recollects": report.recollects,
        "robots_lost": sum(" lost:" in str(r.get("why", "")) for r in report.replans),
        "undelivered": report.undelivered_detail,
        "left_out": [d for d in report.skipped if "robot" in d],
        "error": report.error,
        "wall_s": round(wall_s, 2),
        "zenoh": f"tcp/127.0.0.1:{port}",
        "projector": projector,
        "contacts": sum(e.kind.startswith("contact") for e in world.events),
        "slips": sum(e.kind == "slipped" for e in world.events),  # ground truth: spheres that slipped out
        # ground truth: spheres taken into a chamber (a collect that ends with fewer than its
        # spheres failed to capture one), let go by a cage (a release), slipped out
        "sphere_events": {k: sum(e.kind == k for e in world.events) for k in ("captured", "released", "slipped")},
    }


async def run_comparison(opts: DemoOptions) -> dict:
    """The demo twice on the same seed, closed loop then open loop (the seed paper's
    mode), each with its own recording; ``ok`` is the closed loop's."""
    record = opts.record or Path("runs") / f"demo_{opts.seed}.rrd"
    runs = {}
    for mode, open_loop in (("closed", False), ("open", True)):
        path = record.with_name(f"{record.stem}_{mode}{record.suffix}")
        runs[mode] = await run_demo(dataclasses.replace(opts, open_loop=open_loop, record=path))
    return {"ok": runs["closed"]["ok"], "seed": opts.seed, "closed": runs["closed"], "open": runs["open"]}


def print_comparison(c: dict) -> None:
    """Both runs' summaries, then their figures side by side."""
    for mode in ("closed", "open"):
        print_summary(c[mode])
        print()
    closed, open_ = c["closed"], c["open"]
    rows = [("result", "OK" if closed["ok"] else "FAILED", "OK" if open_["ok"] else "FAILED")]
    for a, b in zip(closed["spheres"], open_["spheres"]):
        rows.append(
            (f"sphere error (robot {a['robot']} / {b['robot']}), µm", f"{a['error_um']:.1f}", f"{b['error_um']:.1f}")
        )
    for stage in ("collect", "transport", "release"):
        rows.append(
            (
                f"{stage}, s",
                f"{closed['durations_s'].get(stage, float('nan')):.1f}",
                f"{open_['durations_s'].get(stage, float('nan')):.1f}",
            )
        )
    lag = [max(s["max_lag_um"].values(), default=float("nan")) for s in (closed, open_)]
    rows.append(
        (
            "largest lag behind a trap, µm",
            f"{lag[0]:.1f}" if closed["max_lag_um"] else "not measured",
            f"{lag[1]:.1f}" if open_["max_lag_um"] else "not measured (no camera feedback)",
        )
    )
    rows.append(("re-plans", str(len(closed["replans"])), str(len(open_["replans"]))))
    rows.append(("contacts", str(closed["contacts"]), str(open_["contacts"])))
    width = max(len(r[0]) for r in rows)
    print(f"  {'':<{width}}  {'closed loop':>12}  {'open loop':>12}")
    for name, a, b in rows:
        print(f"  {name:<{width}}  {a:>12}  {b:>12}")


def print_summary(s: dict) -> None:
    print(
        f"oetdm demo: seed {s['seed']}, {s['mode']}, {'OK' if s['ok'] else 'FAILED'}"
        + (f" ({s['error']})" if s["error"] else "")
    )
    if s["calibration_rms_px"] is not None:
        print(
            f"  calibration {s['calibration_rms_px']:.3f} DMD px RMS; detection {s['detect_s'] or 0:.3f} s;"
            f" planning {s['plan_s'] or 0:.2f} s"
        )
    for stage, d in s["durations_s"].items():
        print(f"  {stage:<10} {d:7.2f} s")
    for sp in s["spheres"]:
        print(
            f"  sphere {sp['id']} (robot {sp['robot']}): ({sp['start'][0]:.0f}, {sp['start'][1]:.0f}) -> "
            f"({sp['goal'][0]:.0f}, {sp['goal'][1]:.0f}) µm, ended {sp['error_um']:.1f} µm from its goal"
        )
    sch = s.get("scheduler") or {}
    if sch:
        print(
            f"  ticks {sch['ticks']} (missed {sch['missed']}), render {sch['render_ms_median']:.2f} ms median,"
            f" jitter p99 {sch['jitter_ms_p99']:.2f} ms; projector: {s['projector']}"
        )
    for r in s.get("replans", []):
        print(f"  re-planned: {r['why']}")
    for d in s.get("left_out", []):
        print(f"  robot {d['robot']} {d['why']}")
    for d in s.get("undelivered", []):
        print(
            f"  undelivered: target {d['target']} (robot {d['robot']}): {d['why']}"
            + (f", seen at ({d['seen_at'][0]:.0f}, {d['seen_at'][1]:.0f}) µm" if d.get("seen_at") else "")
        )
    print(f"  recording {s['recording']}; Zenoh {s['zenoh']}; {s['wall_s']:.1f} s")
    if s.get("lockstep"):
        print(f"  lockstep: {s['sim_s']:.1f} s of the sample's time in {s['wall_s']:.1f} s, x{s['sim_over_wall']:.2f}")
