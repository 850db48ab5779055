"""Seeded random planning instances: disk obstacles and disk robots (cells).

Used by the tests and the benchmark. Obstacle disks of random radius are dropped
uniformly until the blocked fraction reaches ``coverage``; robot starts and goals are
drawn in the free configuration space, apart from each other, with start-goal distance at
least ``min_dist_frac`` of the map side and (by default) in the same connected free
region, so every robot alone could reach its goal.
"""

from __future__ import annotations

import math

import numpy as np
from oetdm.pipeline.planning.cspace import CELL_MARGIN, TRACE_MIN_STEP, clearance_field, free_cells
from oetdm.pipeline.planning.records import AgentSpec, GridProblem
from scipy import ndimage


def disk_obstacles(
    size: int, coverage: float, rng: np.random.Generator, radius_range: tuple[float, float]
) -> np.ndarray:
    """A ``size`` x ``size`` grid with random blocked disks covering about ``coverage``."""
    blocked = np.zeros((size, size), bool)
    if coverage <= 0:
        return blocked
    yy, xx = np.ogrid[:size, :size]
    while blocked.mean() < coverage:
        r = rng.uniform(*radius_range)
        cx, cy = rng.uniform(0, size, 2)
        i0, i1 = max(0, int(cy - r) - 1), min(size, int(cy + r) + 2)
        j0, j1 = max(0, int(cx - r) - 1), min(size, int(cx + r) + 2)
        sub = (xx[:, j0:j1] + 0.5 - cx) ** 2 + (yy[i0:i1, :] + 0.5 - cy) ** 2 <= r * r
        blocked[i0:i1, j0:j1] |= sub
    return blocked


def random_instance(
    size: int,
    n_robots: int,
    radius: float,
    coverage: float,
    seed: int,
    min_dist_frac: float = 0.3,
    disk_radius: tuple[float, float] | None = None,
    require_connected: bool = True,
    max_tries: int = 20000,
) -> GridProblem:
    """A random :class:`GridProblem`; raises RuntimeError if robots cannot be placed."""
    rng = np.random.default_rng(seed)
    if disk_radius is None:
        disk_radius = (0.03 * size, 0.09 * size)
    blocked = disk_obstacles(size, coverage, rng, disk_radius)
    clearance = clearance_field(blocked)
    area = (0.0, 0.0, float(size), float(size))
    # robots are placed 1.02 cells clear of the obstacles (as in every earlier version, so
    # a seed keeps its instance)
    free = free_cells(clearance, radius + 1.0 + TRACE_MIN_STEP - 1e-3, area).astype(bool)
    labels, _ = ndimage.label(free, structure=np.ones((3, 3)))
    cand = np.argwhere(free)
    if len(cand) == 0:
        raise RuntimeError("no free cell for a robot")
    starts: list[tuple[float, float]] = []
    goals: list[tuple[float, float]] = []
    gap = 2 * radius + 1.0
    tries = 0
    while len(starts) < n_robots:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could not place {n_robots} robots (seed {seed})")
        si, sj = cand[rng.integers(len(cand))]
        gi, gj = cand[rng.integers(len(cand))]
        s = (sj + rng.uniform(0.2, 0.8), si + rng.uniform(0.2, 0.8))
        g = (gj + rng.uniform(0.2, 0.8), gi + rng.uniform(0.2, 0.8))
        if math.dist(s, g) < min_dist_frac * size:
            continue
        if require_connected and labels[si, sj] != labels[gi, gj]:
            continue
        if any(math.dist(s, o) < gap for o in starts) or any(math.dist(g, o) < gap for o in goals):
            continue
        starts.append(s)
        goals.append(g)
    agents = tuple(AgentSpec(f"r{k}", starts[k], goals[k], radius) for k in range(n_robots))
    return GridProblem(blocked, agents)


def door_instance(
    size: int, n_robots: int, radius: float, seed: int, door_cells: int | None = None, doors: int = 2
) -> GridProblem:
    """Tight passages: two walls (4 cells thick, at a third and two thirds of the side),
    each with ``doors`` doors ``door_cells`` cells high (odd, so the centre line runs on cell
    centres; default: the odd integer nearest 2r). Robots of ``radius`` start in the left
    or the right third and must reach the other one; starts and goals 2r + 1 apart. With
    ``radius = door_cells / 2`` a door is exactly 2r."""
    if door_cells is None:
        door_cells = 2 * int(round(radius - 0.5)) + 1
    if door_cells % 2 != 1:
        raise ValueError(f"door_cells must be odd, got {door_cells}")
    rng = np.random.default_rng(seed)
    blocked = np.zeros((size, size), bool)
    half = door_cells // 2
    for wx in (size // 3, 2 * size // 3):
        blocked[:, wx - 2 : wx + 2] = True
        for c in rng.choice(np.arange(half + 2, size - half - 2), doors, replace=False):
            blocked[c - half : c + half + 1, wx - 2 : wx + 2] = False
    starts: list[tuple[float, float]] = []
    goals: list[tuple[float, float]] = []
    lo_x, hi_x = radius + 1.0, size // 3 - 2 - radius - 1.0
    gap = 2 * radius + 1.0
    tries = 0
    while len(starts) < n_robots:
        tries += 1
        if tries > 20000:
            raise RuntimeError(f"could not place {n_robots} robots (seed {seed})")
        left = rng.random() < 0.5
        sx, gx = rng.uniform(lo_x, hi_x, 2)
        sy, gy = rng.uniform(radius + 1.0, size - radius - 1.0, 2)
        s = (sx if left else size - sx, sy)
        g = (size - gx if left else gx, gy)
        if any(math.dist(s, o) < gap for o in starts) or any(math.dist(g, o) < gap for o in goals):
            continue
        starts.append(s)
        goals.append(g)
    agents = tuple(AgentSpec(f"r{k}", starts[k], goals[k], radius) for k in range(n_robots))
    return GridProblem(blocked, agents)


__all__ = ["disk_obstacles", "door_instance", "random_instance", "CELL_MARGIN"]
