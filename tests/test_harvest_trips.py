"""Trips of several targets (pipeline.harvest_rounds): the CVRP's capacity is the
robots', every robot collects up to Q targets of one trip in route order, then all
carry their cargo to a release point each; capacity 1 keeps the one-target rounds."""

import math

import numpy as np
import pytest
from oetdm.pipeline.allocation import allocate
from oetdm.pipeline.harvest_rounds import CargoTrip, HarvestItem, harvest_order, next_trip, place_drops, trip_stages
from oetdm.pipeline.mission import MissionError


def _scatter(n, seed, span=2500.0):
    rng = np.random.default_rng(seed)
    return [tuple(p) for p in rng.uniform(200.0, span, (n, 2))]


def test_capacity_one_is_the_one_target_order_of_before():
    targets, depots = _scatter(9, 1), [(100.0, 100.0)]
    items = harvest_order(targets, depots, 3, (3000.0, 3000.0), solution_limit=50)
    alloc = allocate(
        np.asarray(targets), np.asarray(depots), 3, (3000.0, 3000.0), capacity_per_robot=1, solution_limit=50
    )
    assert [(it.target, it.depot) for it in items] == [
        (m, t.depot) for t in alloc.trips for c in t.clusters for m in alloc.clusters[c].members
    ]
    per_trip = {}
    for it in items:
        per_trip[it.trip] = per_trip.get(it.trip, 0) + 1
    assert max(per_trip.values()) <= 3  # 3 robots × 1 target


@pytest.mark.parametrize("seed", range(4))
def test_a_trip_carries_up_to_q_targets_per_robot_in_route_order(seed):
    targets = _scatter(20, seed)
    by_id = dict(enumerate(targets))
    items = harvest_order(targets, [(100.0, 100.0)], 2, (3000.0, 3000.0), capacity=3, solution_limit=50)
    assert sorted(it.target for it in items) == list(range(20))
    first = [it for it in items if it.trip == items[0].trip]
    assert 1 <= len(first) <= 6 and any(it.trip != items[0].trip for it in items)  # 20 > 2 × 3
    robots = {7: (100.0, 100.0), 9: (400.0, 100.0)}
    trips = next_trip(items, robots, by_id, 3, 230.0)
    got = [t for trip in trips for t in trip.targets]
    assert len(got) == len(set(got)) and set(got) <= {it.target for it in first}
    assert all(len(trip.targets) <= 3 for trip in trips) and {t.robot for t in trips} <= set(robots)
    # route order: what waits for a later trip comes after what was taken, in the queue
    rank = {it.target: i for i, it in enumerate(items)}
    left = [it.target for it in first if it.target not in got]
    if left:
        assert min(rank[t] for t in left) > min(rank[t] for t in got)
    # each collect stage puts the robots on targets that far apart
    for k in range(3):
        stage = [trip.picks[k] for trip in trips if k < len(trip.picks)]
        assert all(math.dist(a, b) >= 230.0 for i, a in enumerate(stage) for b in stage[i + 1 :])


def test_stages_collect_in_order_then_release_together():
    targets = {0: (500.0, 500.0), 1: (900.0, 500.0), 2: (520.0, 900.0), 3: (1500.0, 1500.0)}
    queue = [HarvestItem(0, 0, 0), HarvestItem(1, 0, 0), HarvestItem(2, 0, 0), HarvestItem(3, 0, 1)]
    trips = next_trip(queue, {0: (400.0, 400.0), 1: (1000.0, 400.0)}, targets, 2, 230.0)
    assert sorted(t for tr in trips for t in tr.targets) == [0, 1, 2]  # target 3 is the next trip's
    by_robot = {t.robot: t for t in trips}
    assert by_robot[0].targets[0] == 0 and by_robot[1].targets[0] == 1  # nearest first
    with pytest.raises(MissionError, match="no release point"):
        trip_stages(trips)
    placed = place_drops(trips, [(100.0, 100.0), (100.0, 400.0)])
    assert {p.drop for p in placed} == {(100.0, 100.0), (100.0, 400.0)}
    stages = trip_stages(placed)
    assert len(stages) == 3  # two collects, one release
    assert stages[-1] == {p.robot: (None, p.drop) for p in placed}
    assert [s.get(0, (None,))[0] for s in stages[:-1]] == list(by_robot[0].targets) + [None] * (
        2 - len(by_robot[0].targets)
    )
    with pytest.raises(MissionError, match="1 release points for 2 robots"):
        place_drops(trips, [(100.0, 100.0)])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_capacity_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="capacity"):
        harvest_order([(1.0, 1.0)], [(0.0, 0.0)], 1, (100.0, 100.0), capacity=bad)
    with pytest.raises(ValueError, match="capacity"):
        next_trip([HarvestItem(0, 0)], {0: (0.0, 0.0)}, {0: (1.0, 1.0)}, bad, 10.0)


def test_cargo_trip_is_a_plain_record():
    t = CargoTrip(1, (4,), ((1.0, 2.0),), 0)
    assert t.drop is None and t.targets == (4,)
