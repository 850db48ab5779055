"""Swap missions: target choice, checked stages, and the stages carried out in the world."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from oetdm.pipeline.mission import (
    MissionError,
    MissionSettings,
    SwapTask,
    choose_swap,
    moved_apart,
    plan_swap,
    reachable_targets,
    run_ins_apart,
    turn_then_follow,
    with_headings,
)
from oetdm.pipeline.patterns import PatternPainter
from oetdm.pipeline.scene import OccupancyGrid
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World

RES = 5.0


def occupancy_of(world: World) -> OccupancyGrid:
    """Ground-truth debris rasterised (cells any part of a polygon covers)."""
    n = int(world.params.device_size_um[0] / RES)
    grid = np.zeros((n, n), np.uint8)
    for d in world.debris:
        pts = np.round(d.polygon_um / RES * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(grid, [pts], 1, shift=4)
        cv2.polylines(grid, [pts], True, 1, shift=4)
    return OccupancyGrid(grid.astype(bool), RES)


def swap_in_world(seed: int):
    layout = random_layout(seed, n_robots=3, n_spheres=10, debris="low")
    world = World(layout, seed=seed)
    truth = world.truth("sample")
    robots = {r.id: (r.x, r.y, r.theta) for r in truth.robots}
    spheres = [(t.x, t.y) for t in truth.targets]
    occ = occupancy_of(world)
    area = world.working_area_um()
    radius = world.params.robot.shape.outer_radius
    tasks = choose_swap(robots, spheres, reachable_targets(spheres, occ, radius, area), 2 * radius + 30)
    moved = {t.target for t in tasks}
    others = [(x, y, 5.0) for i, (x, y) in enumerate(spheres) if i not in moved]
    stages = plan_swap(robots, tasks, others, occ, area, radius, 5.0)
    return world, tasks, stages, robots


def execute(world: World, stages, robots, stop_after: str | None = None) -> None:
    """Carry the stages out tick by tick at 60 Hz through the ground-truth optics."""
    p = PatternPainter(
        world.params.optics.dmd_shape, world.optics.camera_to_dmd, world.camera, world.params.robot.shape
    )
    world.show(p.paint([robots[k] for k in sorted(robots)]))
    world.advance(0.5)
    for st in stages:
        tau = 0.0
        while tau < st.duration_s + st.settle_s:
            poses = [st.tracks[k].pose_at(tau) for k in sorted(st.tracks)]
            annuli = list(st.hold_always) + [
                pt for k, pt in st.hold_until_arrival.items() if tau < st.tracks[k].duration_s
            ]
            world.show(p.paint(poses, annuli))
            world.advance(1 / 60, 0.01)
            tau += 1 / 60
        if st.name == stop_after:
            return


@pytest.mark.parametrize("seed", [1, pytest.param(6, marks=pytest.mark.slow)])
def test_planned_swap_moves_every_sphere_to_its_goal_in_the_world(seed):
    world, tasks, stages, robots = swap_in_world(seed)
    assert [s.name for s in stages] == ["collect", "transport", "release"]
    execute(world, stages, robots)
    for t in tasks:
        assert math.dist(world.sph_xy[t.target], t.drop) < 15.0
        assert world.sph_carrier[t.target] == -1
    kinds = [e.kind for e in world.events]
    assert kinds.count("captured") == 3 and kinds.count("released") == 3
    assert "contact_robot" not in kinds and "contact_debris" not in kinds


def test_stages_hold_speed_and_the_approach_faces_the_target():
    _, tasks, stages, _ = swap_in_world(1)
    collect = stages[0]
    for t in tasks:
        track = collect.tracks[t.robot]
        rows = track.rows
        v = np.hypot(*np.diff(rows[:, 1:3], axis=0).T) / np.maximum(np.diff(rows[:, 0]), 1e-12)
        assert v.max() <= 65.0 * 1.001
        # The heading is constant once the robot moves, and points along the last leg.
        moving = np.flatnonzero(v > 1e-6)
        assert np.ptp(rows[moving[0] :, 3]) < 1e-9
        x, y, th = track.pose_at(track.duration_s - 1.0)
        towards = math.atan2(t.pick[1] - y, t.pick[0] - x)
        assert abs((towards - th + math.pi) % (2 * math.pi) - math.pi) < 1e-6


def test_chosen_targets_are_far_enough_apart_for_robots_to_sit_on_all():
    robots = {0: (1000.0, 1000.0, 0.0), 1: (1600.0, 1000.0, 0.0), 2: (2200.0, 1000.0, 0.0)}
    targets = [(1050.0, 1000.0), (1100.0, 1000.0), (1650.0, 1300.0), (2250.0, 1300.0), (1300.0, 1500.0)]
    tasks = choose_swap(robots, targets, list(range(len(targets))), 230.0)
    picks = [t.pick for t in tasks]
    assert all(math.dist(a, b) >= 230.0 for i, a in enumerate(picks) for b in picks[i + 1 :])
    assert sorted(t.drop for t in tasks) == sorted(picks)  # a permutation: a swap
    assert all(t.drop != t.pick for t in tasks)
    with pytest.raises(MissionError, match="reachable targets"):
        choose_swap(robots, targets[:2], [0, 1], 230.0)


def test_with_fewer_targets_than_robots_the_robots_nearest_them_swap_and_the_rest_stay():
    robots = {0: (1000.0, 1000.0, 0.0), 1: (1600.0, 1000.0, 0.0), 2: (2200.0, 1000.0, 0.0)}
    targets = [(1050.0, 1300.0), (2250.0, 1300.0), (2300.0, 1350.0)]  # the last two 71 µm apart
    tasks = choose_swap(robots, targets, [0, 1, 2], 230.0, min_robots=2)
    assert sorted(t.robot for t in tasks) == [0, 2]  # robot 1 is the farthest from both
    assert sorted(t.target for t in tasks) == [0, 1] or sorted(t.target for t in tasks) == [0, 2]
    assert {t.drop for t in tasks} == {t.pick for t in tasks} and all(t.drop != t.pick for t in tasks)
    with pytest.raises(MissionError, match="at least 2 reachable targets"):
        choose_swap(robots, targets[1:], [0, 1], 230.0, min_robots=2)  # two, but too close together
    (alone,) = choose_swap({0: robots[0]}, targets, [0], 230.0, min_robots=2)  # a rig of one robot, as before
    assert alone.robot == 0 and alone.target == 0


def test_targets_next_to_debris_or_the_edge_are_not_reachable():
    blocked = np.zeros((400, 400), bool)
    blocked[100:110, 100:110] = True  # debris at 500-550 µm
    occ = OccupancyGrid(blocked, 5.0)
    targets = [(560.0, 525.0), (1000.0, 1000.0), (1000.0, 1080.0), (1500.0, 1500.0), (1950.0, 1000.0)]
    keep = reachable_targets(targets, occ, 100.0, (0.0, 0.0, 2000.0, 2000.0))
    assert keep == [3]  # next to debris; two too close together; beyond the working area


def test_a_target_deep_in_a_pile_has_no_run_in_and_is_not_reachable():
    occ = OccupancyGrid(np.zeros((400, 400), bool), 5.0)
    centre = (1000.0, 1000.0)
    ring = [
        (centre[0] + 150 * math.cos(a), centre[1] + 150 * math.sin(a)) for a in np.arange(6) * math.pi / 3
    ]  # a depot's hexagonal pile, 150 µm apart
    targets = [centre] + ring
    area = (0.0, 0.0, 2000.0, 2000.0)
    assert 0 in reachable_targets(targets, occ, 100.0, area)  # a robot fits on it...
    keep = reachable_targets(targets, occ, 100.0, area, run_in_um=130.0)
    assert 0 not in keep  # ...but no straight way in passes its neighbours
    assert set(keep) == set(range(1, 7))  # the pile's rim can be reached from outside


def test_heading_helpers_turn_the_short_way_and_keep_the_path():
    path = np.array([[0.0, 0.0, 0.0], [10.0, 650.0, 0.0]])
    track = turn_then_follow(path, 3.0, -3.0, 2.0)
    assert track.pose_at(1.0)[2] == pytest.approx(3.0 + (2 * math.pi - 6.0) / 2)
    assert track.pose_at(2.0)[:2] == (0.0, 0.0)
    assert track.pose_at(12.0)[:2] == pytest.approx((650.0, 0.0))
    slow_turn = with_headings(path, 0.0, math.pi / 2, 0.1)
    assert slow_turn.duration_s == pytest.approx(math.pi / 2 / 0.1)  # finishes turning at the goal
    assert slow_turn.pose_at(10.0)[:2] == pytest.approx((650.0, 0.0))


def test_clearing_a_target_undoes_exactly_what_marking_it_did():
    from oetdm.pipeline.mission import _clear_disk, blocked_with_targets

    occ = OccupancyGrid(np.zeros((200, 200), bool), 5.0, (100.0, 50.0))
    occ.blocked[40:45, 40:45] = True  # debris the clearing must keep
    disks = [(333.3, 277.7, 11.0), (420.0, 290.0, 11.0)]
    marked = blocked_with_targets(occ, disks)
    assert marked.sum() > occ.blocked.sum()
    for x, y, r in disks:
        _clear_disk(marked, occ, (x, y), r)
    assert np.array_equal(marked, occ.blocked)


def test_robots_carrying_their_spheres_are_all_detected_mid_swap():
    """After collect each robot carries a sphere off its chamber's centre, which pulls the
    chamber seed aside; detection must still find every robot where it is (this frame
    once lost two robots of three, and with them the closed loop's re-detection)."""
    from oetdm.pipeline.detect import detect
    from oetdm.sim.render import Renderer

    world, tasks, stages, robots = swap_in_world(1)
    execute(world, stages, robots, stop_after="collect")
    assert (world.sph_carrier >= 0).sum() == 3
    world.show(np.zeros(world.params.optics.dmd_shape, np.uint8))
    frame = Renderer(world, seed=1).render(world)
    found = detect(frame).robots
    truth = world.truth().robots
    assert len(found) == len(truth) == 3
    for r in truth:
        assert min(math.hypot(f.x - r.x, f.y - r.y) for f in found) < 1.5


def pressed_pair(gap_um: float, blocked: np.ndarray | None = None):
    """Two robots ``gap_um`` apart (negative: overlapping, as detection may measure robots
    pressed together), each with a target well away from the other."""
    r = 100.0
    occ = OccupancyGrid(np.zeros((600, 600), bool) if blocked is None else blocked, RES)
    robots = {0: (1000.0, 1000.0, 0.0), 1: (1000.0 + 2 * r + gap_um, 1000.0, 0.0)}
    tasks = [SwapTask(0, 0, (600.0, 1500.0), (600.0, 2200.0)), SwapTask(1, 1, (1900.0, 1500.0), (1900.0, 2200.0))]
    return robots, tasks, occ, (0.0, 0.0, 3000.0, 3000.0), r


def centre_gap(stage, t: float, r: float) -> float:
    a, b = stage.tracks[0].pose_at(t), stage.tracks[1].pose_at(t)
    return math.dist(a[:2], b[:2]) - 2 * r


def test_robots_pressed_together_first_step_straight_apart():
    robots, tasks, occ, area, r = pressed_pair(-1.0)
    collect = plan_swap(robots, tasks, [], occ, area, r, 5.0)[0]  # the checker passed it
    gaps = [centre_gap(collect, t, r) for t in np.linspace(0.0, collect.duration_s, 400)]
    assert gaps[0] == pytest.approx(-1.0)
    first_clear = next(i for i, g in enumerate(gaps) if g >= 0.0)
    assert all(b >= a - 1e-9 for a, b in zip(gaps[:first_clear], gaps[1 : first_clear + 1]))
    assert min(gaps[first_clear:]) >= 0.0
    apart = moved_apart({k: p[:2] for k, p in robots.items()}, r, 20.0, occ.blocked, occ, area)
    assert math.dist(apart[0], apart[1]) == pytest.approx(2 * r + 20.0)
    assert apart[0][0] < robots[0][0] and apart[1][0] > robots[1][0]  # half the step each


def test_a_pressed_robot_against_debris_leaves_the_step_to_the_other():
    blocked = np.zeros((600, 600), bool)
    blocked[180:220, 177] = True  # a wall just left of robot 0 (x 885-890 µm)
    robots, tasks, occ, area, r = pressed_pair(-1.0, blocked)
    apart = moved_apart({k: p[:2] for k, p in robots.items()}, r, 20.0, blocked, occ, area)
    assert apart[0] == robots[0][:2] and apart[1][0] == pytest.approx(robots[0][0] + 2 * r + 20.0)
    plan_swap(robots, tasks, [], occ, area, r, 5.0)  # and the swap plans from there
    blocked[180:220, 262] = True  # a wall right of robot 1 too (x 1310-1315 µm)
    with pytest.raises(MissionError, match="robots 0 and 1 stand -1 µm apart and cannot step apart") as stuck:
        moved_apart({k: p[:2] for k, p in robots.items()}, r, 20.0, blocked, occ, area)
    # named, so a swap of more robots leaves this pair out and goes on (unseen seed 502,
    # 5 robots: the whole swap failed with 0 of 5 delivered)
    assert stuck.value.robots == (0, 1)


def test_robots_apart_keep_their_starts():
    robots, tasks, occ, area, r = pressed_pair(15.0)
    starts = {k: p[:2] for k, p in robots.items()}
    assert moved_apart(starts, r, 20.0, occ.blocked, occ, area) == starts


def test_run_ins_that_cross_are_told_from_run_ins_side_by_side():
    # head on along one line: 260 µm apart at the start, 0 halfway
    assert not run_ins_apart((1000, 0), (1260, 0), (1260, 0), (1000, 0), 200.0)
    # side by side, both moving right: 250 µm apart all along
    assert run_ins_apart((1000, 0), (1130, 0), (1000, 250), (1130, 250), 200.0)
    # apart at both ends, crossing in the middle (an X)
    assert not run_ins_apart((0, 0), (300, 300), (0, 300), (300, 0), 200.0)


def carved(*segments, r: float = 120.0) -> OccupancyGrid:
    """A map blocked everywhere but within ``r`` of the given segments ((x0, y0), (x1, y1))."""
    n = 400
    yy, xx = (np.mgrid[0:n, 0:n] + 0.5) * RES
    free = np.zeros((n, n), bool)
    for (x0, y0), (x1, y1) in segments:
        d = np.subtract((x1, y1), (x0, y0))
        f = np.clip(((xx - x0) * d[0] + (yy - y0) * d[1]) / max(d @ d, 1e-9), 0, 1)
        free |= np.hypot(xx - x0 - f * d[0], yy - y0 - f * d[1]) <= r
    return OccupancyGrid(~free, RES)


def test_run_ins_together_never_bring_two_robots_closer_than_touching():
    from oetdm.pipeline.mission import _approach_points

    a, b = (1000.0, 1000.0), (1300.0, 1000.0)
    # robot 0 can only come in from the right, robot 1 only from the left: their run-ins,
    # run at once, start 40 µm apart
    occ = carved((a, (1130.0, 1000.0)), (b, (1170.0, 1000.0)))
    with pytest.raises(MissionError, match="collect: no straight run-ins keep robots"):
        _approach_points({0: a, 1: b}, 130.0, occ.blocked, occ, 100.0, (0, 0, 2000, 2000), stage="collect")
    # robot 0 may also come in from above: it does, and robot 1 from the left
    occ = carved((a, (1130.0, 1000.0)), (a, (1000.0, 1130.0)), (b, (1170.0, 1000.0)))
    chosen = _approach_points({0: a, 1: b}, 130.0, occ.blocked, occ, 100.0, (0, 0, 2000, 2000))
    assert chosen[0][0] == pytest.approx((1000.0, 1130.0), abs=1e-6)
    assert chosen[1][0] == pytest.approx((1170.0, 1000.0), abs=1e-6)
    # in the open, three robots near each other: every pair of run-ins keeps them apart
    occ = OccupancyGrid(np.zeros((400, 400), bool), RES)
    ends = {0: (1000.0, 1000.0), 1: (1240.0, 1000.0), 2: (1120.0, 1220.0)}
    chosen = _approach_points(
        ends,
        130.0,
        occ.blocked,
        occ,
        100.0,
        (0, 0, 2000, 2000),
        starts={0: (1400.0, 1000.0), 1: (800.0, 1000.0), 2: (1120.0, 700.0)},
    )
    for i in ends:
        for j in ends:
            if i < j:
                assert run_ins_apart(chosen[i][0], ends[i], chosen[j][0], ends[j], 200.0), chosen


def test_a_collect_again_leaves_the_robots_that_still_carry_standing_in_the_way():
    """Mid-transport robot 1 lost its target, robot 0 still carries its own: robot 0
    waits where it stands through the collect (it would back out and spill its target
    if it ran in again) and robot 1 goes round it; then both carry on."""
    r = 100.0
    occ = OccupancyGrid(np.zeros((600, 600), bool), RES)
    robots = {0: (1500.0, 1500.0, 0.3), 1: (1500.0, 1250.0, 0.0)}
    tasks = [
        SwapTask(0, 0, (1500.0, 1500.0), (600.0, 2200.0)),  # robot 0's pick: where it stands
        SwapTask(1, 1, (1500.0, 1800.0), (2400.0, 2200.0)),
    ]  # robot 1's target: beyond robot 0
    collect, transport, release = plan_swap(robots, tasks, [], occ, (0.0, 0.0, 3000.0, 3000.0), r, 5.0, carrying={0})
    assert set(collect.tracks) == {0, 1} and set(collect.hold_until_arrival) == {1}
    for t in np.linspace(0.0, collect.duration_s, 200):
        assert collect.tracks[0].pose_at(t) == pytest.approx(robots[0])
        assert math.dist(collect.tracks[1].pose_at(t)[:2], robots[0][:2]) >= 2 * r - 1e-6
    assert collect.tracks[1].pose_at(collect.duration_s)[:2] == pytest.approx(tasks[1].pick)
    assert transport.tracks[0].pose_at(0.0)[:2] == pytest.approx(robots[0][:2])
    assert transport.tracks[0].pose_at(transport.duration_s)[:2] == pytest.approx(tasks[0].drop)
    with pytest.raises(MissionError, match="every robot already carries"):
        plan_swap(robots, tasks, [], occ, (0.0, 0.0, 3000.0, 3000.0), r, 5.0, carrying={0, 1})


def test_only_a_robot_cramped_by_debris_is_planned_with_a_smaller_margin(monkeypatch):
    """Robot 0's goal sits 4 µm from a wall, too near for the 10 µm margin robots are
    planned with; robot 1 is in the open. Only robot 0's margin is made smaller: robot 1
    keeps its 10 µm, so the two disks still keep 10 µm apart. Before, both fell to a
    smaller margin together (unseen seed 502, 5 robots: two robots planned to touch in
    transport ran into each other)."""
    import oetdm.pipeline.mission as mission
    from oetdm.pipeline.mission import MissionSettings, _plan_stage

    r = 100.0
    blocked = np.zeros((600, 600), bool)
    blocked[:, 301:] = True  # a wall from x = 1505 µm
    occ = OccupancyGrid(blocked, RES)
    starts = {0: (1000.0, 1000.0), 1: (1000.0, 1600.0)}
    goals = {0: (1505.0 - r - 4.0, 1000.0), 1: (700.0, 1600.0)}
    radii: list[dict[int, float]] = []
    plan_request = mission.plan_request

    def watched(request, limit):
        radii.append({m.id: m.radius_um for m in request.movers})
        return plan_request(request, limit)

    monkeypatch.setattr(mission, "plan_request", watched)
    paths = _plan_stage("transport", starts, goals, blocked, occ, r, (0.0, 0.0, 3000.0, 3000.0), MissionSettings())
    assert set(paths) == {0, 1}
    assert radii[0] == {0: r + 10.0, 1: r + 10.0}  # first, both with the full margin
    assert radii[-1][1] == r + 10.0 and radii[-1][0] < r + 4.0, radii  # then only robot 0's is smaller


def test_a_robot_starting_beside_its_own_target_sets_off_round_it_not_over_it():
    """The demo's seed-591 scene (5 robots) as the real-time run saw it: robot 3's target
    had drifted to 108 µm from the robot, inside the 100 + 11 µm the planner keeps clear.
    Such a target was dropped from the map and the robot's way to its run-in start went
    over it (32 µm from its centre), pushing it off; it now keeps what clearance it has
    and the robot goes round it."""
    from oetdm.daemon.demo import build_world

    world = build_world(591, 5)
    truth = world.truth("sample")
    robots = {r.id: (r.x, r.y, r.theta) for r in truth.robots}
    spheres = [(t.x, t.y) for t in truth.targets]
    (rx, ry), (sx, sy) = robots[3][:2], spheres[0]
    d = math.dist((rx, ry), (sx, sy))
    spheres[0] = (rx + (sx - rx) * 108.2 / d, ry + (sy - ry) * 108.2 / d)
    occ, area = occupancy_of(world), world.working_area_um()
    r = world.params.robot.shape.outer_radius
    tasks = choose_swap(robots, spheres, reachable_targets(spheres, occ, r, area), 2 * r + 30)
    (own,) = [t for t in tasks if t.robot == 3]
    assert own.target == 0 and math.dist((rx, ry), own.pick) == pytest.approx(108.2)
    others = [(x, y, 5.0) for i, (x, y) in enumerate(spheres) if i not in {t.target for t in tasks}]
    collect = plan_swap(robots, tasks, others, occ, area, r, 5.0)[0]
    run_in_s = MissionSettings().run_in_factor * r / MissionSettings().speed_um_s
    approach = np.linspace(0.0, collect.duration_s - run_in_s, 600)
    nearest = min(math.dist(collect.tracks[3].pose_at(t)[:2], own.pick) for t in approach)
    assert nearest >= 108.2 - 1e-6, nearest  # never nearer its target than it started, until the run-in
    assert collect.tracks[3].pose_at(collect.duration_s)[:2] == pytest.approx(own.pick)


def test_disks_beside_a_start_are_shrunk_to_the_clearance_they_have_under_it_dropped():
    from oetdm.pipeline.mission import blocked_with_targets, kept_clear_of

    occ = OccupancyGrid(np.zeros((100, 100), bool), RES)
    start = (250.0, 250.0)
    disks = [(250.0 + 108.0, 250.0, 11.0), (250.0, 250.0 + 103.0, 11.0), (250.0, 400.0 + 100.0, 11.0)]
    kept = kept_clear_of(disks, [start], 100.0, RES)
    assert [d[:2] for d in kept] == [disks[0][:2], disks[2][:2]]  # the one under the footprint is gone
    assert 0 < kept[0][2] < 11.0 and kept[1][2] == 11.0
    rows, cols = np.nonzero(blocked_with_targets(occ, kept[:1]))
    assert len(rows)  # the shrunk disk still blocks its cells ...
    dx = np.maximum.reduce([cols * RES - start[0], np.zeros(len(cols)), start[0] - (cols + 1) * RES])
    dy = np.maximum.reduce([rows * RES - start[1], np.zeros(len(rows)), start[1] - (rows + 1) * RES])
    assert np.hypot(dx, dy).min() >= 100.0  # ... and none of them reaches under the robot
