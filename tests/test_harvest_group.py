"""The study's group in one field of view (sim.harvest_group): every robot of a round in
one 3.3 mm view, every robot's leg counted (idle ones too), starts where the last round
left them, trips of several targets, robots that cannot follow counted out of view,
messages in device µm, and the same numbers on every run."""

from collections import defaultdict
from dataclasses import asdict, replace

import numpy as np
import pytest
from oetdm.sim.harvest_env import KINDS, OUTCOMES, Environment, StudySettings, Task
from oetdm.sim.harvest_group import GroupRun, run_task
from oetdm.sim.tissue.model import load_default_model
from scipy import ndimage as ndi

S = StudySettings(device_um=6000.0, resolution_um=10.0, plan_time_limit_s=30.0, cvrp_solutions=20, max_hops=6)


def _environment(s, targets, walls=()):
    """An empty device with small target cells (labels 1..n) and wall boxes (µm)."""
    n = int(round(s.device_um / s.resolution_um))
    labels = np.zeros((n, n), np.int32)
    for k, (x, y) in enumerate(targets, start=1):
        i, j = int(y / s.resolution_um), int(x / s.resolution_um)
        labels[i - 1 : i + 1, j - 1 : j + 1] = k
    blocked = labels > 0
    res = s.resolution_um
    for x0, y0, x1, y1 in walls:
        blocked[int(y0 / res) : int(y1 / res), int(x0 / res) : int(x1 / res)] = True
    return Environment(
        labels, blocked, np.array(targets, float), np.arange(1, len(targets) + 1), 1.0, ndi.find_objects(labels)
    )


def _by_round(journeys):
    out = defaultdict(list)
    for j in journeys:
        out[j.round].append(j)
    return out


@pytest.fixture(scope="module")
def open_run():
    """Three robots, nine targets spread over more than one view, Q = 2."""
    s = replace(S, capacity=2)
    targets = [
        (1200.0, 1200.0),
        (1500.0, 900.0),
        (900.0, 1600.0),
        (4800.0, 4700.0),
        (5100.0, 5000.0),
        (4600.0, 5200.0),
        (5200.0, 1000.0),
        (4900.0, 800.0),
        (3000.0, 3600.0),
    ]
    run = GroupRun(s, _environment(s, targets), Task(1.0, 0, 3))
    return s, run, run.run()


def test_every_round_plans_the_whole_group_in_one_view(open_run):
    s, run, journeys = open_run
    half = s.field_of_view_um / 2
    for _rnd, js in _by_round(journeys).items():
        assert len({(j.fov_x, j.fov_y) for j in js}) == 1  # one view per round
        if js[0].kind != "return":
            assert sorted(j.robot for j in js) == [0, 1, 2]  # every robot counted
        for j in js:
            if j.outcome == "success":
                for x, y in ((j.start_x, j.start_y), (j.goal_x, j.goal_y)):
                    assert abs(x - j.fov_x) <= half - s.robot_radius_um + 1e-6
                    assert abs(y - j.fov_y) <= half - s.robot_radius_um + 1e-6
    assert {j.kind for j in journeys} <= set(KINDS) and {j.outcome for j in journeys} <= set(OUTCOMES)
    assert {"target", "idle", "transit", "return"} <= {j.kind for j in journeys}
    # the targets lie wider apart than one view: the view moved with the group
    assert max(j.fov_x for j in journeys) - min(j.fov_x for j in journeys) > s.field_of_view_um / 2


def test_robots_start_where_the_last_round_left_them(open_run):
    _, run, journeys = open_run
    where = dict(enumerate(run.slots))
    for _rnd, js in sorted(_by_round(journeys).items()):
        for j in js:
            assert (j.start_x, j.start_y) == pytest.approx(where[j.robot], abs=0.06)
        for j in js:
            if j.outcome == "success":
                where[j.robot] = (j.goal_x, j.goal_y)


def test_trips_carry_several_targets_up_to_the_capacity(open_run):
    s, run, journeys = open_run
    loads = [j.load for j in journeys]
    assert max(loads) == s.capacity  # some robot carried two at once
    assert all(0 <= k <= s.capacity for k in loads)
    collected = sum(j.kind == "target" and j.outcome == "success" for j in journeys)
    assert run.delivered == collected  # everything collected was brought back


def test_a_robot_that_cannot_follow_is_out_of_view_and_the_others_go_on():
    s = replace(S, device_um=8000.0)
    # robot 1 (start slot right of the centre) sits in a closed box: it can never leave
    c = s.device_um / 2
    d = 3 * s.robot_radius_um
    box = (c + d - 150, c - 150, c + d + 150, c + 150)
    walls = [
        (box[0], box[1], box[2], box[1] + 20),
        (box[0], box[3] - 20, box[2], box[3]),
        (box[0], box[1], box[0] + 20, box[3]),
        (box[2] - 20, box[1], box[2], box[3]),
    ]
    targets = [(7300.0, 7300.0), (7100.0, 7500.0)]
    run = GroupRun(s, _environment(s, targets, walls), Task(1.0, 0, 2))
    journeys = run.run()
    mine = [j for j in journeys if j.robot == 1]
    assert {j.outcome for j in mine} - {"success"}  # it never got out
    assert any(j.outcome == "out_of_view" for j in mine)
    away = [j for j in mine if j.outcome == "out_of_view"][0]
    assert "outside the field of view" in away.detail and "µm" in away.detail
    assert any(j.robot == 0 and j.kind == "target" and j.outcome == "success" for j in journeys)


def test_invalid_goals_are_told_in_device_micrometres():
    s = S
    # a target walled in: no robot disk fits on it
    targets = [(1500.0, 1500.0), (2000.0, 2000.0)]
    walls = [(1390.0, 1380.0, 1480.0, 1620.0)]
    journeys = GroupRun(s, _environment(s, targets, walls), Task(1.0, 0, 1)).run()
    bad = [j for j in journeys if j.outcome == "invalid_goal" and j.kind == "target"]
    assert bad, [asdict(j) for j in journeys]
    assert "(1500, 1500) µm" in bad[0].detail and "obstacle" in bad[0].detail
    assert "np.float64" not in "".join(j.detail for j in journeys)


def test_the_same_row_gives_the_same_numbers_twice():
    s = StudySettings(
        device_um=4000.0, resolution_um=10.0, min_targets=8, max_targets=8, plan_time_limit_s=30.0, cvrp_solutions=20
    )
    import json

    model_json = json.dumps(load_default_model().to_json())
    task = Task(0.05, 0, 2)
    runs = [run_task(task, model_json, s) for _ in range(2)]
    strip = [[{k: v for k, v in asdict(j).items() if k != "plan_s"} for j in r] for r in runs]
    assert strip[0] == strip[1] and len(strip[0]) > 4
    assert all(j.outcome != "time_limit" for j in runs[0])


def test_legs_cut_short_by_the_planners_clock_are_counted_as_time_limit():
    """The outcome comes from the planner's record (its wall-clock guard fired), not from
    the words of its message: with no time at all, every planned leg is a time limit."""
    s = replace(S, plan_time_limit_s=1e-9)
    targets = [(1200.0, 1200.0), (1500.0, 900.0), (900.0, 1600.0)]
    journeys = GroupRun(s, _environment(s, targets), Task(1.0, 0, 2)).run()
    planned = [j for j in journeys if j.outcome in ("time_limit", "planning_failure", "success")]
    assert planned and all(j.outcome == "time_limit" for j in planned), [(j.outcome, j.detail) for j in planned]
