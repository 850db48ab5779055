"""The planning seam in µm (``pipeline.path_plan``): records in, paths out in the caller's
frame with the caller's ids; the grid's origin handled once, inside."""

from __future__ import annotations

import numpy as np
import pytest
from oetdm.pipeline.path_plan import Mover, PathRequest, check_paths, endpoint_problems, plan_request

RES = 5.0


def _wall() -> np.ndarray:
    """A 60 x 60 cell map (300 µm) with a wall across its middle, open at the bottom."""
    blocked = np.zeros((60, 60), bool)
    blocked[:45, 28:32] = True
    return blocked


def _request(origin=(0.0, 0.0), ids=(0, 1)) -> PathRequest:
    ox, oy = origin
    movers = (
        Mover(ids[0], (ox + 60.0, oy + 60.0), (ox + 240.0, oy + 60.0), 20.0),
        Mover(ids[1], (ox + 240.0, oy + 150.0), (ox + 60.0, oy + 150.0), 20.0),
    )
    return PathRequest(_wall(), RES, movers, 50.0, (ox, oy, ox + 300.0, oy + 300.0), origin)


def test_paths_come_back_in_the_requests_frame_with_its_ids():
    here = plan_request(_request())
    there = plan_request(_request(origin=(4000.0, 2500.0)))
    assert not here.failed and not there.failed
    assert set(there.paths) == {0, 1}  # the caller's ids, ints, not the planner's strings
    for k in (0, 1):
        np.testing.assert_allclose(there.paths[k][:, 1:] - (4000.0, 2500.0), here.paths[k][:, 1:], atol=1e-6)
        np.testing.assert_allclose(there.paths[k][:, 0], here.paths[k][:, 0])
        m = next(m for m in _request(origin=(4000.0, 2500.0)).movers if m.id == k)
        assert tuple(there.paths[k][0, 1:]) == m.start and tuple(there.paths[k][-1, 1:]) == m.goal
        # round the wall: the path goes below it (y > 225 µm from the map's corner)
        assert there.paths[k][:, 2].max() > 2500.0 + 225.0
    assert check_paths(_request(origin=(4000.0, 2500.0)), there.paths) == []
    assert there.makespan == max(p[-1, 0] for p in there.paths.values())
    assert there.length_um(0) > 180.0


def test_the_checker_reads_the_map_where_the_request_lays_it():
    request = _request(origin=(4000.0, 2500.0), ids=(7, 9))
    # straight through the wall, in the request's frame
    through = {7: np.array([[0.0, 4060.0, 2560.0], [3.6, 4240.0, 2560.0]])}
    breaches = check_paths(request, through, [request.movers[0]])
    assert [b.violation.kind for b in breaches] == ["obstacle"]
    assert breaches[0].robots == (7,)
    # the same line shifted off the map's origin would miss it: the origin is applied
    at_zero = _request(ids=(7, 9))
    assert "obstacle" not in [b.violation.kind for b in check_paths(at_zero, through, [at_zero.movers[0]])]


def test_endpoint_problems_name_the_callers_robots():
    ox, oy = 1000.0, 1000.0
    movers = (
        Mover(3, (ox + 150.0, oy + 60.0), (ox + 60.0, oy + 60.0), 20.0),  # start on the wall
        Mover(4, (ox + 240.0, oy + 60.0), (ox + 290.0, oy + 60.0), 20.0),  # goal leaves the area
    )
    problems = endpoint_problems(PathRequest(_wall(), RES, movers, 50.0, (ox, oy, ox + 300.0, oy + 300.0), (ox, oy)))
    assert set(problems) == {3, 4}
    assert "overlaps a blocked cell" in problems[3][0] and "not inside the working area" in problems[4][0]


def test_a_request_refuses_ids_the_planner_could_not_tell_apart_and_bad_units():
    m = Mover(1, (60.0, 60.0), (240.0, 60.0), 20.0)
    with pytest.raises(ValueError, match="distinct"):
        PathRequest(_wall(), RES, (m, Mover("1", (60.0, 150.0), (60.0, 200.0), 20.0)), 50.0, (0, 0, 300, 300))
    with pytest.raises(ValueError, match="must be > 0"):
        PathRequest(_wall(), 0.0, (m,), 50.0, (0, 0, 300, 300))
