"""AA-SIPP(m): geometry kernels against brute force, and planned answers against the
independent checker on seeded random and hand-made instances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan
from oetdm.pipeline.planning import AgentSpec, GridProblem, plan_paths
from oetdm.pipeline.planning.cspace import Boundary, clearance_field, clearance_lattice, segment_is_clear
from oetdm.pipeline.planning.instances import random_instance
from oetdm.pipeline.planning.intervals import INF, departure_blocked_interval, point_blocked_interval
from oetdm.pipeline.planning.prioritized import PlannerOptions


def violations(problem: GridProblem, result) -> list:
    """Checker verdict in grid units (1 µm per cell, 1 µm/s)."""
    tasks = [RobotTask(a.id, a.start, a.goal, a.radius) for a in problem.agents]
    moving = [t for t in tasks if t.id in result.paths]
    resting = [t for t in tasks if t.id in result.failed]
    paths = {k: p.points for k, p in result.paths.items()}
    return check_plan(
        paths, moving, ObstacleMap(problem.blocked, 1.0), 1.0, working_area=problem.area, robots_at_rest=resting
    )


# --- geometry kernels ---------------------------------------------------------------


def _brute_clearance(blocked: np.ndarray) -> np.ndarray:
    h, w = blocked.shape
    ii, jj = np.mgrid[0:h, 0:w] + 0.5
    best = np.full((h, w), np.inf)
    for i, j in np.argwhere(blocked):
        dx = np.maximum(0, np.abs(jj - (j + 0.5)) - 0.5)
        dy = np.maximum(0, np.abs(ii - (i + 0.5)) - 0.5)
        best = np.minimum(best, np.hypot(dx, dy))
    return best


@pytest.mark.parametrize("seed", range(5))
def test_clearance_field_is_exact_distance_to_squares(seed):
    rng = np.random.default_rng(seed)
    blocked = rng.random((40, 47)) < 0.04
    assert np.abs(clearance_field(blocked) - _brute_clearance(blocked)).max() < 1e-4


@pytest.mark.parametrize("exact", [False, True])
def test_segment_test_is_conservative(exact):
    rng = np.random.default_rng(7)
    blocked = rng.random((60, 60)) < 0.01
    clear = clearance_lattice(blocked)
    bnd = Boundary(blocked)
    bi = np.argwhere(blocked)
    accepted = 0
    for _ in range(400):
        ax, ay, bx, by = rng.uniform(5, 55, 4)
        r = rng.uniform(1, 6)
        if not segment_is_clear(clear, bnd.row_start, bnd.cols, ax, ay, bx, by, r, exact):
            continue
        accepted += 1
        u = np.linspace(0, 1, 300)
        px, py = ax + u * (bx - ax), ay + u * (by - ay)
        dx = np.maximum(np.maximum(bi[:, 1][None] - px[:, None], px[:, None] - bi[:, 1][None] - 1), 0)
        dy = np.maximum(np.maximum(bi[:, 0][None] - py[:, None], py[:, None] - bi[:, 0][None] - 1), 0)
        assert np.hypot(dx, dy).min() >= r - 1e-6
    assert accepted > 20


def _brute_departures(px, py, qx, qy, seg, tds):
    t0, t1, ax, ay, wx, wy, rr = seg
    tau = math.hypot(qx - px, qy - py)
    s = np.linspace(0, tau, 500)
    out = []
    for td in tds:
        t = td + s
        m = (t >= t0) & (t <= t1)
        if not m.any():
            out.append(False)
            continue
        x = px + (qx - px) * s[m] / tau - (ax + wx * (t[m] - t0))
        y = py + (qy - py) * s[m] / tau - (ay + wy * (t[m] - t0))
        out.append(bool((np.hypot(x, y) < rr * 0.999).any()))
    return np.array(out)


def test_departure_intervals_match_brute_force_including_holds():
    rng = np.random.default_rng(0)
    tds = np.linspace(-30, 60, 901)
    for trial in range(600):
        px, py, qx, qy, ax, ay = rng.uniform(0, 20, 6)
        t0 = rng.uniform(0, 10)
        hold = trial % 3 == 0
        t1 = INF if hold else t0 + rng.uniform(0, 10)
        wx, wy = (0.0, 0.0) if hold or trial % 5 == 0 else tuple(rng.uniform(-1.5, 1.5, 2))
        seg = (t0, t1, ax, ay, wx, wy, rng.uniform(1, 6))
        found, lo, hi = departure_blocked_interval(px, py, qx, qy, math.hypot(qx - px, qy - py), *seg)
        truth = _brute_departures(px, py, qx, qy, seg, tds)
        pred = (tds >= lo) & (tds <= hi) if found else np.zeros_like(truth)
        assert not (truth & ~pred).any(), trial  # never misses a collision
        if truth.any():  # and is tight
            assert lo >= tds[truth].min() - 0.2 and hi <= max(tds[truth].max(), lo) + 0.2 or hi >= 1e17


def test_point_interval_of_a_passing_robot():
    found, lo, hi = point_blocked_interval(10.0, 0.0, 0.0, 20.0, 0.0, 0.0, 1.0, 0.0, 2.0)
    assert found and lo == pytest.approx(8.0) and hi == pytest.approx(12.0)
    assert not point_blocked_interval(10.0, 5.0, 0.0, 20.0, 0.0, 0.0, 1.0, 0.0, 2.0)[0]


# --- planned answers ------------------------------------------------------------------


def test_random_small_instances_pass_the_checker():
    n, solved, robots = 0, 0, 0
    for seed in range(240):
        rng = np.random.default_rng(10_000 + seed)
        size = int(rng.integers(48, 97))
        try:
            problem = random_instance(
                size,
                int(rng.integers(2, 5)),
                float(rng.uniform(2.0, 5.0)),
                float(rng.uniform(0.1, 0.3)),
                seed,
                min_dist_frac=0.3,
                disk_radius=(2.0, 8.0),
            )
        except RuntimeError:
            continue
        result = plan_paths(problem, PlannerOptions(time_limit_s=60.0))
        assert violations(problem, result) == [], seed
        n += 1
        robots += len(problem.agents)
        solved += len(result.paths)
    assert n >= 200
    assert solved / robots > 0.8, (solved, robots)


def _door_map() -> np.ndarray:
    blocked = np.zeros((60, 120), bool)
    blocked[:, 58:62] = True
    blocked[24:36, 58:62] = False  # door 12 cells high: one robot of radius 5 at a time
    return blocked


def test_narrow_door_robots_wait_for_each_other():
    agents = (
        AgentSpec("a", (20.5, 30.0), (100.5, 30.0), 5.0),
        AgentSpec("b", (100.5, 18.0), (20.5, 40.0), 5.0),
        AgentSpec("c", (20.5, 12.0), (100.5, 48.0), 5.0),
    )
    problem = GridProblem(_door_map(), agents)
    result = plan_paths(problem)
    assert result.failed == {}
    assert violations(problem, result) == []
    lengths = {k: p.length for k, p in result.paths.items()}
    waited = [k for k, p in result.paths.items() if p.arrival > lengths[k] + 1.0]
    assert waited, "someone must wait at the door"


def test_head_on_swap_in_a_corridor_wide_for_two():
    blocked = np.ones((40, 140), bool)
    blocked[9:31, 5:135] = False  # 22 cells high: two robots of radius 5 side by side
    agents = (AgentSpec("a", (15.5, 20.0), (124.5, 20.0), 5.0), AgentSpec("b", (124.5, 20.0), (15.5, 20.0), 5.0))
    problem = GridProblem(blocked, agents)
    result = plan_paths(problem)
    assert result.failed == {}
    assert violations(problem, result) == []
    ys = np.concatenate([p.points[:, 2] for p in result.paths.values()])
    assert np.ptp(ys) > 5.0  # somebody stepped aside


def test_corridor_too_narrow_to_pass_reports_failure_by_work_not_clock():
    blocked = np.ones((30, 140), bool)
    blocked[9:21, 5:135] = False  # 12 cells: no passing
    agents = (AgentSpec("a", (15.5, 15.0), (124.5, 15.0), 5.0), AgentSpec("b", (124.5, 15.0), (15.5, 15.0), 5.0))
    problem = GridProblem(blocked, agents)
    result = plan_paths(problem, PlannerOptions(time_limit_s=600.0))
    assert result.failed and len(result.paths) <= 1 and not result.guard_fired
    assert violations(problem, result) == []


def test_time_limit_is_honoured_on_a_big_map():
    problem = random_instance(512, 5, 30.0, 0.2, 3)
    result = plan_paths(problem, PlannerOptions(time_limit_s=0.05))
    assert result.guard_fired
    assert violations(problem, result) == []
    assert all(r for r in result.failed.values())


def test_unreachable_goal_is_reported_and_others_avoid_the_stuck_robot():
    blocked = np.zeros((60, 100), bool)
    blocked[5:25, 70:72] = True
    blocked[5:7, 70:95] = True
    blocked[23:25, 70:95] = True
    blocked[5:25, 93:95] = True  # closed box around (82, 15)
    agents = (AgentSpec("boxed", (30.0, 30.0), (82.0, 15.0), 4.0), AgentSpec("a", (10.0, 30.0), (55.0, 30.0), 4.0))
    problem = GridProblem(blocked, agents)
    result = plan_paths(problem)
    assert "boxed" in result.failed and "a" in result.paths
    assert violations(problem, result) == []


def test_failed_robot_moves_first_on_replanning():
    # "a" waits in a side pocket and parks in the corridor that "b" must run through:
    # with "a" first, "b" fails; the re-planning rule moves "b" to the front and "a"
    # waits in its pocket until "b" has passed.
    blocked = np.ones((40, 120), bool)
    blocked[14:27, 5:115] = False  # 13 cells high: no passing
    blocked[1:14, 40:56] = False  # the pocket
    agents = (AgentSpec("a", (48.0, 7.5), (70.5, 20.5), 5.0), AgentSpec("b", (10.5, 20.5), (108.5, 20.5), 5.0))
    problem = GridProblem(blocked, agents)
    result = plan_paths(problem, PlannerOptions(method="prioritized"), order=["a", "b"])
    assert result.failed == {}
    assert result.attempts >= 2 and result.order[0] == "b"
    assert violations(problem, result) == []


def test_start_interval_makes_the_robot_leave_in_time():
    blocked = np.zeros((40, 80), bool)
    agent = AgentSpec("a", (10.5, 20.0), (70.5, 20.0), 4.0, start_interval=(5.0, 6.0))
    result = plan_paths(GridProblem(blocked, (agent,)))
    pts = result.paths["a"].points
    moving = np.flatnonzero(np.hypot(*(pts[1:, 1:] - pts[:-1, 1:]).T) > 0)
    assert 5.0 - 1e-9 <= pts[moving[0], 0] <= 6.0 + 1e-9


def test_working_area_keeps_every_disk_inside():
    blocked = np.zeros((60, 100), bool)
    blocked[15:45, 45:55] = True
    agents = (AgentSpec("a", (20.0, 30.0), (80.0, 30.0), 4.0),)
    free = plan_paths(GridProblem(blocked, agents))
    assert free.failed == {}
    area = (0.0, 5.0, 100.0, 55.0)  # detour must stay within y in [9, 51]
    problem = GridProblem(blocked, agents, working_area=area)
    result = plan_paths(problem)
    assert result.failed == {} and violations(problem, result) == []
    pts = result.paths["a"].points
    assert pts[:, 2].min() >= 9.0 - 1e-9 and pts[:, 2].max() <= 51.0 + 1e-9
    assert pts[:, 2].min() < 11.0 or pts[:, 2].max() > 49.0  # went round within the area
    boxed = GridProblem(blocked, agents, working_area=(0.0, 12.0, 100.0, 48.0))
    assert "a" in plan_paths(boxed).failed


def test_any_angle_paths_are_nearly_straight_in_free_space():
    blocked = np.zeros((200, 200), bool)
    agent = AgentSpec("a", (10.3, 20.7), (180.2, 150.9), 5.0)
    for k in (1, 4):
        result = plan_paths(GridProblem(blocked, (agent,)), PlannerOptions(max_ancestors=k))
        lb = math.dist(agent.start, agent.goal)
        assert result.paths["a"].length <= lb * 1.01


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_full_resolution_1024_instances_pass_the_checker(seed):
    problem = random_instance(1024, 4, 60.0, 0.2, 500 + seed)
    result = plan_paths(problem, PlannerOptions(time_limit_s=10.0))
    assert violations(problem, result) == []
