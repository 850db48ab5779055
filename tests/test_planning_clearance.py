"""Exact clearance: a disk may touch a blocked square, as the independent checker allows,
so a corridor or a door exactly 2r wide is passable and one 2r - ε wide is not."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.planning import AgentSpec, GridProblem, PlannerOptions, plan_paths
from oetdm.pipeline.planning.cspace import Boundary, clearance_lattice, segment_is_clear
from plan_checks import plan_violations

EPS = 1.0e-3  # cells: 20 times finer than the old vertex margin of 0.02
HALF = 5.5  # half the corridor width (cells): the centre line runs on cell centres


def _corridor() -> tuple[np.ndarray, float]:
    """A straight corridor 2 * HALF cells wide (rows 10..20), closed at both ends."""
    blocked = np.ones((31, 100), bool)
    blocked[10:21, 2:98] = False
    return blocked, 10.0 + HALF


@pytest.mark.parametrize(
    "radius, passable",
    [(HALF, True), (HALF - EPS / 2, True), (HALF + EPS / 2, False)],
    ids=["width 2r", "width 2r+eps", "width 2r-eps"],
)
def test_corridor_of_width_2r(radius, passable):
    blocked, yc = _corridor()
    problem = GridProblem(blocked, (AgentSpec("a", (9.5, yc), (90.5, yc), radius),))
    result = plan_paths(problem, PlannerOptions(time_limit_s=30.0))
    assert plan_violations(problem, result, in_area=False) == []
    if passable:
        assert result.failed == {}
        assert result.paths["a"].length == pytest.approx(81.0, abs=1e-9)  # straight down the middle
    else:
        assert "a" in result.failed and not result.guard_fired
        assert "overlaps a blocked cell" in result.failed["a"]  # no room even at the start


def _door() -> np.ndarray:
    """A wall 4 cells thick (columns 48-51) with a door 2 * HALF high (rows 25..35)
    centred on y = 30.5."""
    blocked = np.zeros((60, 100), bool)
    blocked[:, 48:52] = True
    blocked[int(30.5 - HALF) : int(30.5 + HALF), 48:52] = False
    return blocked


@pytest.mark.parametrize(
    "radius, passable",
    [(HALF, True), (HALF - EPS / 2, True), (HALF + EPS / 2, False)],
    ids=["door 2r", "door 2r+eps", "door 2r-eps"],
)
def test_two_robots_swap_sides_through_a_door_of_width_2r(radius, passable):
    """Diagonal approaches: the door's corners are met at exactly the radius; one robot
    must wait for the other to come through."""
    blocked = _door()
    agents = (AgentSpec("a", (15.5, 10.5), (85.5, 50.5), radius), AgentSpec("b", (85.5, 10.5), (15.5, 50.5), radius))
    problem = GridProblem(blocked, agents)
    result = plan_paths(problem, PlannerOptions(time_limit_s=30.0))
    assert plan_violations(problem, result, in_area=False) == []
    if passable:
        assert result.failed == {}
    else:
        assert set(result.failed) == {"a", "b"} and not result.guard_fired
        assert all("not reachable" in why for why in result.failed.values())


def test_exact_segment_test_decides_both_ways_near_touching():
    """Against a dense brute force: every accepted segment keeps the disk at >= r, and
    every segment whose true clearance exceeds r by 4e-3 (the sampling error) is accepted
    (short moves; the conservative tracer alone needs up to 0.4 cells more)."""
    rng = np.random.default_rng(11)
    blocked = rng.random((50, 50)) < 0.02
    lattice, bnd = clearance_lattice(blocked), Boundary(blocked)
    bi = np.argwhere(blocked)
    checked = 0
    for _ in range(1500):
        ax, ay = rng.uniform(8, 42, 2)
        ang = rng.uniform(0, 2 * np.pi)
        bx, by = ax + 1.5 * np.cos(ang), ay + 1.5 * np.sin(ang)
        u = np.linspace(0, 1, 400)
        px, py = ax + u * (bx - ax), ay + u * (by - ay)
        dx = np.maximum(np.maximum(bi[:, 1][None] - px[:, None], px[:, None] - bi[:, 1][None] - 1), 0)
        dy = np.maximum(np.maximum(bi[:, 0][None] - py[:, None], py[:, None] - bi[:, 0][None] - 1), 0)
        true = np.hypot(dx, dy).min()  # >= the exact minimum, within 0.004 cells of it
        for r in (true - 0.005, true - 0.05, true + 1e-6):
            if r <= 0.5:
                continue
            ok = segment_is_clear(lattice, bnd.row_start, bnd.cols, ax, ay, bx, by, r, True)
            if r <= true - 0.004:
                assert ok, (ax, ay, bx, by, r, true)
                checked += 1
            if r > true:
                assert not ok, (ax, ay, bx, by, r, true)
                checked += 1
    assert checked > 1000
