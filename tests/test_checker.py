"""The independent plan checker catches every kind of violation on hand-made plans."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan, segment_square_distance

RES = 2.0  # µm per cell
SPEED = 10.0


def _map(h: int = 50, w: int = 50) -> ObstacleMap:
    blocked = np.zeros((h, w), bool)
    blocked[20:30, 20:30] = True  # square 40..60 µm
    return ObstacleMap(blocked, RES)


def _kinds(v) -> set[str]:
    return {x.kind for x in v}


def test_valid_plan_has_no_violation():
    task = RobotTask("a", (10.0, 10.0), (90.0, 10.0), 5.0)
    path = np.array([[0.0, 10.0, 10.0], [8.0, 90.0, 10.0]])
    assert check_plan({"a": path}, [task], _map(), SPEED) == []


def test_format_violations():
    task = RobotTask("a", (10.0, 10.0), (90.0, 10.0), 5.0)
    late = np.array([[1.0, 10.0, 10.0], [9.0, 90.0, 10.0]])
    back = np.array([[0.0, 10.0, 10.0], [8.0, 50.0, 10.0], [7.0, 90.0, 10.0]])
    assert _kinds(check_plan({"a": late}, [task], _map(), SPEED)) == {"format"}
    assert _kinds(check_plan({"a": back}, [task], _map(), SPEED)) == {"format"}
    assert _kinds(check_plan({"b": late}, [task], _map(), SPEED)) == {"format"}


def test_start_and_goal_violations():
    task = RobotTask("a", (10.0, 10.0), (90.0, 10.0), 5.0)
    path = np.array([[0.0, 12.0, 10.0], [8.0, 88.0, 10.0]])
    assert _kinds(check_plan({"a": path}, [task], _map(), SPEED)) == {"start", "goal"}


def test_speed_violation_including_jumps():
    task = RobotTask("a", (10.0, 10.0), (90.0, 10.0), 5.0)
    fast = np.array([[0.0, 10.0, 10.0], [7.9, 90.0, 10.0]])
    jump = np.array([[0.0, 10.0, 10.0], [0.0, 90.0, 10.0]])
    v = check_plan({"a": fast}, [task], _map(), SPEED)
    assert _kinds(v) == {"speed"} and v[0].robots == ("a",)
    assert "speed" in _kinds(check_plan({"a": jump}, [task], _map(), SPEED))


def test_working_area_violation_counts_the_whole_disk():
    task = RobotTask("a", (10.0, 10.0), (90.0, 10.0), 5.0)
    path = np.array([[0.0, 10.0, 10.0], [8.0, 90.0, 10.0]])
    area = (0.0, 0.0, 94.0, 100.0)  # centre inside, disk pokes out at x = 95
    v = check_plan({"a": path}, [task], _map(), SPEED, working_area=area)
    assert _kinds(v) == {"working_area"}
    v = check_plan({"a": path}, [task], _map(), SPEED, working_area=(0.0, 0.0, 95.0, 100.0))
    assert v == []


def test_obstacle_violation_near_a_corner_is_exact():
    # blocked square [40, 60]^2; a disk of radius 5 passing its corner (40, 40) diagonally
    for gap, bad in ((4.99, True), (5.01, False)):
        off = 40.0 - gap / np.sqrt(2.0)
        task = RobotTask("a", (off - 20.0, off + 20.0), (off + 20.0, off - 20.0), 5.0)
        path = np.array([[0.0, *task.start], [10.0, *task.goal]])
        v = check_plan({"a": path}, [task], _map(), SPEED)
        assert (_kinds(v) == {"obstacle"}) is bad, (gap, v)


def test_obstacle_violation_deep_inside_and_at_rest():
    inside = RobotTask("a", (50.0, 50.0), (50.0, 50.0), 2.0)
    assert _kinds(check_plan({"a": np.array([[0.0, 50.0, 50.0]])}, [inside], _map(), SPEED)) == {"obstacle"}
    edge = RobotTask("b", (36.0, 50.0), (36.0, 50.0), 5.0)  # 4 µm from the square's side
    assert _kinds(check_plan({"b": np.array([[0.0, 36.0, 50.0]])}, [edge], _map(), SPEED)) == {"obstacle"}


def test_robot_collision_between_breakpoints():
    # head-on on one line: no breakpoint shows the overlap, only the closest approach does
    a = RobotTask("a", (0.0 + 10, 80.0), (90.0, 80.0), 5.0)
    b = RobotTask("b", (90.0, 80.0 + 0.0), (10.0, 80.0), 5.0)
    pa = np.array([[0.0, 10.0, 80.0], [8.0, 90.0, 80.0]])
    pb = np.array([[0.0, 90.0, 85.0], [8.0, 10.0, 85.0]])
    b = RobotTask("b", (90.0, 85.0), (10.0, 85.0), 5.0)
    v = check_plan({"a": pa, "b": pb}, [a, b], _map(), SPEED)
    assert _kinds(v) == {"robot"}
    assert v[0].robots == ("a", "b") and v[0].time_s == pytest.approx(4.0, abs=1e-6)
    pb_far = pb.copy()
    pb_far[:, 2] = 91.0
    b_far = RobotTask("b", (90.0, 91.0), (10.0, 91.0), 5.0)
    assert check_plan({"a": pa, "b": pb_far}, [a, b_far], _map(), SPEED) == []


def test_robot_collision_after_arrival_and_with_resting_robot():
    a = RobotTask("a", (10.0, 80.0), (50.0, 80.0), 5.0)
    b = RobotTask("b", (50.0, 95.0), (50.0, 65.0), 5.0)
    pa = np.array([[0.0, 10.0, 80.0], [4.0, 50.0, 80.0]])  # parks at (50, 80)
    pb = np.array([[0.0, 50.0, 95.0], [5.0, 50.0, 95.0], [8.0, 50.0, 65.0]])  # passes later
    v = check_plan({"a": pa, "b": pb}, [a, b], _map(), SPEED)
    assert _kinds(v) == {"robot"} and v[0].time_s > 4.0
    stuck = RobotTask("c", (30.0, 80.0), (30.0, 80.0), 5.0)
    v = check_plan({"a": pa}, [a], _map(), SPEED, robots_at_rest=[stuck])
    assert _kinds(v) == {"robot"} and set(v[0].robots) == {"a", "c"}


def test_segment_square_distance_matches_sampling():
    rng = np.random.default_rng(3)
    for _ in range(200):
        ax, ay, bx, by = rng.uniform(-3, 3, 4)
        x0, y0 = rng.uniform(-2, 1, 2)
        x1, y1 = x0 + rng.uniform(0.1, 2), y0 + rng.uniform(0.1, 2)
        d = segment_square_distance(ax, ay, bx, by, np.array([x0]), np.array([y0]), np.array([x1]), np.array([y1]))[0]
        u = np.linspace(0, 1, 2001)
        px, py = ax + u * (bx - ax), ay + u * (by - ay)
        dx = np.maximum(np.maximum(x0 - px, px - x1), 0)
        dy = np.maximum(np.maximum(y0 - py, py - y1), 0)
        brute = np.hypot(dx, dy).min()
        assert d <= brute + 1e-9 and d >= brute - 0.01


def test_robots_starting_in_contact_may_only_move_apart():
    a = RobotTask("a", (30.0, 80.0), (24.0, 80.0), 5.0)
    b = RobotTask("b", (39.0, 80.0), (45.0, 80.0), 5.0)  # centres 9 µm apart, radii 5 + 5
    apart = {
        "a": np.array([[0.0, 30.0, 80.0], [0.8, 24.0, 80.0]]),
        "b": np.array([[0.0, 39.0, 80.0], [0.8, 45.0, 80.0]]),
    }
    assert check_plan(apart, [a, b], _map(), SPEED) == []
    # moving apart, then back into contact later, is a collision like any other
    back = {"a": np.vstack([apart["a"], [[3.0, 40.0, 80.0]]]), "b": apart["b"]}
    a_back = RobotTask("a", (30.0, 80.0), (40.0, 80.0), 5.0)
    v = check_plan(back, [a_back, b], _map(), SPEED)
    assert _kinds(v) == {"robot"} and v[0].time_s > 0.8 and "start in contact" not in v[0].detail
    # pressing on, or staying in contact, is refused from the start
    b_rest = RobotTask("b", (39.0, 80.0), (39.0, 80.0), 5.0)
    a_in = RobotTask("a", (30.0, 80.0), (33.0, 80.0), 5.0)
    closer = {"a": np.array([[0.0, 30.0, 80.0], [0.5, 33.0, 80.0]])}
    v = check_plan(closer, [a_in], _map(), SPEED, robots_at_rest=[b_rest])
    assert _kinds(v) == {"robot"} and "move closer" in v[0].detail
    a_stay = RobotTask("a", (30.0, 80.0), (30.0, 80.0), 5.0)
    v = check_plan(
        {"a": np.array([[0.0, 30.0, 80.0], [1.0, 30.0, 80.0]])}, [a_stay], _map(), SPEED, robots_at_rest=[b_rest]
    )
    assert _kinds(v) == {"robot"} and "never apart" in v[0].detail
    a_off = RobotTask("a", (30.0, 80.0), (30.0, 60.0), 5.0)
    sideways = {"a": np.array([[0.0, 30.0, 80.0], [0.4, 30.0, 79.0], [3.0, 30.0, 60.0]])}
    assert check_plan(sideways, [a_off], _map(), SPEED, robots_at_rest=[b_rest]) == []
    assert _kinds(check_plan({}, [], _map(), SPEED, robots_at_rest=[a, b_rest])) == {"robot"}


@pytest.mark.parametrize(
    "eps, ok", [(0.0, True), (-1e-3, True), (1e-3, False)], ids=["width 2r", "width 2r+eps", "width 2r-eps"]
)
def test_touching_is_allowed_so_a_corridor_of_exactly_2r_passes(eps, ok):
    """The contract the planner's exact clearance follows: distance = radius passes."""
    blocked = np.ones((31, 100), bool)
    blocked[10:21, 2:98] = False  # 11 cells = 22 µm wide, centre y = 31 µm
    r = 11.0 + eps
    task = RobotTask("a", (20.0, 31.0), (180.0, 31.0), r)
    path = np.array([[0.0, 20.0, 31.0], [16.0, 180.0, 31.0]])
    v = check_plan({"a": path}, [task], ObstacleMap(blocked, RES), SPEED)
    assert (v == []) == ok
    if not ok:
        assert _kinds(v) == {"obstacle"}
