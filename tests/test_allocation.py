"""Allocation: capacity and working-area limits of clusters, CVRP trips, in-cluster
assignment, Poisson-disk goals and the sphere-swap task; trajectories' headings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from oetdm.pipeline.allocation import allocate, assign_in_cluster, cluster_targets, fits, poisson_disk_goals, solve_cvrp
from oetdm.pipeline.trajectory import trajectory_from_path


@pytest.mark.parametrize("seed", range(12))
def test_clusters_respect_capacity_and_area(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 300))
    pts = rng.uniform(0, 10_000, (n, 2))
    if seed % 3 == 0:  # dense blobs
        pts = np.vstack([rng.normal(c, 300, (40, 2)) for c in rng.uniform(0, 10_000, (4, 2))])
    cap = int(rng.integers(3, 41))
    area = (float(rng.uniform(500, 3300)), float(rng.uniform(500, 3300)))
    clusters = cluster_targets(pts, cap, area, seed)
    members = sorted(i for c in clusters for i in c.members)
    assert members == list(range(len(pts)))  # every target exactly once
    for c in clusters:
        assert 1 <= len(c.members) <= cap
        assert fits(pts[list(c.members)], area)


def test_cvrp_trips_cover_all_clusters_within_capacity():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 8000, (120, 2))
    clusters = cluster_targets(pts, 24, (3300, 3300))
    depots = np.array([[4000.0, 4000.0], [500.0, 500.0]])
    trips, dist = solve_cvrp(clusters, depots, 24, time_limit_s=0.5)
    seen = sorted(c for t in trips for c in t.clusters)
    assert seen == list(range(len(clusters)))
    for t in trips:
        assert t.load == sum(len(clusters[c].members) for c in t.clusters) <= 24
        assert t.depot in (0, 1)
    # not worse than sending every cluster on its own trip from its nearest depot
    alone = sum(2 * min(math.dist(d, c.centroid) for d in depots) for c in clusters)
    assert 0 < dist <= alone + 1e-6


def test_allocation_with_a_solution_budget_repeats_exactly():
    """A budget in solutions, not seconds: the same trips whatever the machine's load."""
    rng = np.random.default_rng(2)
    pts, depot = rng.uniform(0, 10_000, (150, 2)), np.array([[5000.0, 5000.0]])
    a, b = (allocate(pts, depot, 5, (3300, 3300), solution_limit=30, seed=4) for _ in range(2))
    assert sum(t.load for t in a.trips) == 150
    assert [t.clusters for t in a.trips] == [t.clusters for t in b.trips]
    assert [c.members for c in a.clusters] == [c.members for c in b.clusters]
    assert a.distance_um == b.distance_um
    with pytest.raises(ValueError, match="solution_limit"):
        allocate(pts[:5], depot, 1, (3300, 3300), solution_limit=0)
    with pytest.raises(ValueError, match="capacity per robot"):
        allocate(pts[:5], depot, 1, (3300, 3300), capacity_per_robot=0)


def test_each_robot_takes_no_more_than_its_room():
    robots = np.array([[0.0, 0.0], [1000.0, 0.0]])
    targets = np.array([[10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [990.0, 0.0]])
    plan = assign_in_cluster(robots, targets, [1, 3])  # robot 0 already carries Q - 1
    assert plan[0] == [0] and sorted(plan[1]) == [1, 2, 3]
    with pytest.raises(ValueError, match="2 capacities for 3 robots"):
        assign_in_cluster(np.zeros((3, 2)), targets, [1, 1])


def test_robots_take_nearest_distinct_targets():
    robots = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    targets = np.array([[101.0, 5.0], [1.0, 5.0], [150.0, 50.0], [199.0, 3.0], [0.0, 40.0]])
    plan = assign_in_cluster(robots, targets, capacity_per_robot=2)
    assert [p[0] for p in plan] == [1, 0, 3]
    assert sorted(i for p in plan for i in p) == list(range(5))
    assert all(len(p) <= 2 for p in plan)


def test_poisson_goals_are_free_apart_and_inside():
    blocked = np.zeros((100, 100), bool)
    blocked[40:60, 40:60] = True
    area = (100.0, 100.0, 900.0, 900.0)
    occupied = np.array([[200.0, 200.0]])
    goals = poisson_disk_goals(6, area, 60.0, blocked, 10.0, occupied, seed=3)
    assert len(goals) == 6
    for k, g in enumerate(goals):
        assert area[0] + 60 <= g[0] <= area[2] - 60 and area[1] + 60 <= g[1] <= area[3] - 60
        assert math.dist(g, occupied[0]) >= 120
        assert all(math.dist(g, h) >= 120 for h in goals[k + 1 :])
        dx = max(400 - g[0], 0, g[0] - 600)
        dy = max(400 - g[1], 0, g[1] - 600)
        assert math.hypot(dx, dy) >= 60
    with pytest.raises(RuntimeError):
        poisson_disk_goals(50, area, 60.0, blocked, 10.0)


def test_trajectory_turns_to_face_travel_and_target():
    pts = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [12.0, 100.0, 0.0], [22.0, 100.0, 100.0]])
    tr = trajectory_from_path(pts, theta0=math.pi, max_omega_rad_s=2.0, face=(0.0, 100.0))
    assert tr.pose_at(1.0)[:2] == (0.0, 0.0)
    assert tr.pose_at(2.0)[2] == pytest.approx(0.0, abs=1e-9)  # turned during the wait
    assert tr.pose_at(7.0) == pytest.approx((50.0, 0.0, 0.0))
    assert tr.pose_at(20.0)[2] == pytest.approx(math.pi / 2, abs=1e-9)
    assert tr.pose_at(tr.duration_s)[2] == pytest.approx(math.pi, abs=1e-9)
    samples = tr.sample(0.5)
    assert samples[0, 0] == 0 and samples[-1, 0] == pytest.approx(tr.duration_s)
    omega = np.abs(np.diff(np.unwrap(samples[:, 3]))) / np.diff(samples[:, 0])
    assert omega.max() <= 2.0 + 1e-6


def test_a_trajectory_is_a_pose_track_holding_the_planned_rows():
    """One trajectory model: the headed path is a PoseTrack (what the mission planner and the
    scheduler use), and every row of the plan is one of its rows, unchanged."""
    from oetdm.pipeline.trajectory import PoseTrack

    pts = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [12.0, 100.0, 0.0], [22.0, 100.0, 100.0]])
    tr = trajectory_from_path(pts, theta0=math.pi, max_omega_rad_s=2.0)
    assert isinstance(tr, PoseTrack) and np.all(np.diff(tr.rows[:, 0]) >= 0)
    for row in pts:
        assert any(np.array_equal(row, r) for r in tr.path), row
    assert len(tr.rows) > len(pts)  # the turns add rows of their own
