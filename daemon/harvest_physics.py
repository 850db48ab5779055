"""The harvest study with physics: the daemon's own harvest run on the lockstep world.

``oetdm sim harvest`` (:mod:`oetdm.sim.harvest`) plans journeys on the seed paper's
1 cm tissue environments and counts the plans that succeed; nothing moves. This module
executes harvests instead: for each case (debris density, robot count, seed) a seeded
field of view with spheres and debris, the daemon's :class:`~oetdm.daemon.harvest_run.HarvestRun`
on the simulated rig in lockstep (robots dragged by their traps, spheres captured,
slipping and drifting, tracking, cargo recovery), and the world's truth read at the end.
Per case it reports how many of the targets in view the harvest *planned* a journey for
and how many the world shows *delivered* (within ``delivered_within_um`` of the drop it
was planned to), beside the planned-only figure: the gap is what execution loses.

Runs on simulated time, so a case does the same on any machine (the wall time it takes
is reported, not used).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np
from oetdm.daemon.clock import LoopClock, run_lockstep
from oetdm.daemon.engine import RunEngine, RunSettings
from oetdm.daemon.harvest_run import HarvestRun
from oetdm.daemon.state import StateMachine
from oetdm.devices.config import parse_rig_config
from oetdm.devices.rig import open_rig, start_lockstep_world
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World


@dataclass(frozen=True)
class PhysicsCase:
    """One executed harvest: ``debris_per_mm2`` objects per mm², ``robots``, ``spheres`` in
    the field of view, the layout's ``seed``."""

    debris_per_mm2: float
    robots: int
    spheres: int
    seed: int


@dataclass(frozen=True)
class PhysicsResult:
    """What one case did. ``targets``: spheres in the working area at the start (truth);
    ``planned``: targets the harvest planned a journey for; ``delivered``: targets the
    world shows at their drop at the end; ``free_space``: the share of the working area
    where a robot fits (:func:`free_space`); times in s."""

    debris_per_mm2: float
    robots: int
    spheres: int
    seed: int
    free_space: float
    targets: int
    planned: int
    delivered: int
    skipped: int
    rounds: int
    recollects: int
    slips: int
    contacts: int
    ok: bool
    error: str
    why_skipped: str  # the distinct reasons targets were left, "; "-joined
    sim_s: float
    wall_s: float

    @property
    def planned_rate(self) -> float:
        return self.planned / self.targets if self.targets else 0.0

    @property
    def executed_rate(self) -> float:
        return self.delivered / self.targets if self.targets else 0.0


def depot_for(world: World, margin_um: float = 250.0) -> tuple[float, float]:
    """The point of the working area (µm) farthest from every sphere, robot and piece of
    debris: where a user would put a depot, in an empty corner of the view."""
    x0, y0, x1, y1 = world.working_area_um(40)
    xs = np.linspace(x0 + margin_um, x1 - margin_um, 15)
    ys = np.linspace(y0 + margin_um, y1 - margin_um, 15)
    grid = np.array([(x, y) for x in xs for y in ys])
    spheres = np.asarray(world.sph_xy, float).reshape(-1, 2)
    robots = np.asarray(world.rob_xy, float).reshape(-1, 2)
    near = np.full(len(grid), np.inf)
    if len(spheres):
        near = np.minimum(near, np.hypot(*(grid[:, None] - spheres[None]).transpose(2, 0, 1)).min(axis=1))
    if len(robots):
        clear = np.hypot(*(grid[:, None] - robots[None]).transpose(2, 0, 1)).min(axis=1) - 200.0
        near = np.minimum(near, clear)
    if world.debris:  # clear of each outline by a robot's width
        outline = np.concatenate([d.polygon_um for d in world.debris]).astype(float)
        clear = np.hypot(*(grid[:, None] - outline[None]).transpose(2, 0, 1)).min(axis=1) - 200.0
        near = np.minimum(near, clear)
    x, y = grid[int(np.argmax(near))]
    return float(x), float(y)


def _in_area(xy: np.ndarray, area: tuple[float, float, float, float]) -> np.ndarray:
    x0, y0, x1, y1 = area
    return (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)


def free_space(world: World, robot_radius_um: float = 100.0, cell_um: float = 5.0) -> float:
    """The share of the working area where a robot fits (at least ``robot_radius_um`` from
    every piece of debris), the harvest study's definition of free space."""
    x0, y0, x1, y1 = world.working_area_um(0)
    h, w = int(math.ceil((y1 - y0) / cell_um)), int(math.ceil((x1 - x0) / cell_um))
    free = np.full((h, w), 255, np.uint8)
    for d in world.debris:
        pts = np.round((np.asarray(d.polygon_um, float) - (x0, y0)) / cell_um).astype(np.int32)
        cv2.fillPoly(free, [pts.reshape(-1, 1, 2)], 0)
    if free.all():
        return 1.0
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5) * cell_um
    return float((dist >= robot_radius_um).mean())


async def run_case(case: PhysicsCase, settings: RunSettings = RunSettings()) -> PhysicsResult:
    """Execute one harvest on the lockstep world (call on a lockstep loop: :func:`run_cases`)."""
    # spheres spread over the working area, none dropped against a robot's rim (the rig's
    # test layouts put 30 % there, and a harvest leaves those: "no robot can sit on it")
    layout = random_layout(
        case.seed, n_robots=case.robots, n_spheres=case.spheres, debris=case.debris_per_mm2, near_robot_fraction=0.0
    )
    world = World(layout, seed=case.seed)
    config = parse_rig_config(
        {"rig": {"name": "harvest-physics", "sim": True, "seed": case.seed, "gl": "none"}}, source="<harvest physics>"
    )
    rig = open_rig(config, world)
    clock = LoopClock().bind()
    machine = StateMachine(clock=clock.now)
    start = np.asarray(world.sph_xy, float).copy()
    targets = int(_in_area(start, world.working_area_um(0)).sum())
    depot = depot_for(world)
    sim0, wall0 = clock.now(), time.perf_counter()
    async with rig:
        physics = start_lockstep_world(world, rig.world_lock, clock.now)
        try:
            engine = RunEngine(rig, machine, settings.for_lockstep(), clock=clock)
            report = await engine.run(HarvestRun(engine, [depot]))
        finally:
            physics.catch_up()
            physics.stop()
    final = np.asarray(world.sph_xy, float)
    within = settings.delivered_within_um
    delivered = sum(1 for task in report.tasks if len(final) and np.hypot(*(final - task.drop).T).min() <= within)
    kinds = [e.kind for e in world.events]
    return PhysicsResult(
        debris_per_mm2=case.debris_per_mm2,
        robots=case.robots,
        spheres=case.spheres,
        seed=case.seed,
        free_space=round(free_space(world), 4),
        targets=targets,
        planned=len(report.first_picks),
        delivered=delivered,
        skipped=len(report.skipped),
        rounds=report.rounds,
        recollects=len(report.recollects),
        slips=kinds.count("slipped"),
        contacts=sum(k.startswith("contact") for k in kinds),
        ok=report.ok,
        error=report.error or "",
        why_skipped="; ".join(sorted({str(d.get("why", "")) for d in report.skipped})),
        sim_s=round(clock.now() - sim0, 1),
        wall_s=round(time.perf_counter() - wall0, 1),
    )


def run_cases(cases: Iterable[PhysicsCase], settings: RunSettings = RunSettings()) -> list[PhysicsResult]:
    """Each case on a lockstep loop of its own, one after the other."""
    return [run_lockstep(run_case, case, settings) for case in cases]


def write_results(path: Path, results: list[PhysicsResult]) -> None:
    """One CSV row per case, with the two rates."""
    names = [f.name for f in fields(PhysicsResult)] + ["planned_rate", "executed_rate"]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for r in results:
            w.writerow(
                {**asdict(r), "planned_rate": round(r.planned_rate, 3), "executed_rate": round(r.executed_rate, 3)}
            )


def summary_lines(results: list[PhysicsResult]) -> list[str]:
    """The planned-vs-executed table per debris density and robot count (sums over seeds)."""
    groups: dict[tuple[float, int], list[PhysicsResult]] = {}
    for r in results:
        groups.setdefault((r.debris_per_mm2, r.robots), []).append(r)
    lines = [
        "| debris /mm² | free space | robots | runs | targets | planned | delivered | planned % | executed % | "
        "re-collects | slips | contacts | sim s / wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (density, robots), rs in sorted(groups.items()):
        t = sum(r.targets for r in rs)
        p = sum(r.planned for r in rs)
        d = sum(r.delivered for r in rs)
        sim_s, wall_s = sum(r.sim_s for r in rs), sum(r.wall_s for r in rs)
        lines.append(
            f"| {density:g} | {100 * float(np.mean([r.free_space for r in rs])):.1f} % | {robots} | {len(rs)} | "
            f"{t} | {p} | {d} | {100 * p / max(t, 1):.0f} | {100 * d / max(t, 1):.0f} | "
            f"{sum(r.recollects for r in rs)} | {sum(r.slips for r in rs)} | {sum(r.contacts for r in rs)} | "
            f"{sim_s:.0f} / {wall_s:.0f} |"
        )
    return lines


def cases_for(
    densities: Iterable[float], robots: Iterable[int], seeds: Iterable[int], spheres: int
) -> list[PhysicsCase]:
    """Every combination, densities outermost."""
    if spheres < 1:
        raise ValueError(f"spheres must be at least 1, got {spheres}")
    out: list[PhysicsCase] = []
    for density in densities:
        if not (density >= 0 and math.isfinite(density)):
            raise ValueError(f"debris density must be a finite number >= 0, got {density}")
        for m in robots:
            if not 1 <= m <= 6:
                raise ValueError(f"robot counts must be between 1 and 6 in one field of view, got {m}")
            out.extend(PhysicsCase(float(density), int(m), spheres, int(seed)) for seed in seeds)
    return out


def run_command(args) -> int:
    """``oetdm sim harvest --physics``: the cases, ``physics.csv`` in ``--out``, the table
    printed; 0, or 2 on bad input."""
    import sys

    robots = args.robots if args.robots is not None else [2, 3]
    try:
        cases = cases_for(args.debris, robots, range(args.seed, args.seed + args.seeds), args.spheres)
    except ValueError as exc:
        print(f"oetdm sim harvest --physics: error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for i, case in enumerate(cases, 1):
        r = run_lockstep(run_case, case, RunSettings())
        results.append(r)
        write_results(args.out / "physics.csv", results)  # what is done is kept
        if not args.no_progress:
            print(
                f"[{i}/{len(cases)}] debris {case.debris_per_mm2:g}/mm², {case.robots} robots, seed {case.seed}: "
                f"{r.delivered}/{r.targets} delivered, {r.planned} planned ({r.sim_s:.0f} s simulated in {r.wall_s:.0f} s)",
                flush=True,
            )
    print("\n".join(summary_lines(results)))
    return 0
