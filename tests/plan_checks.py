"""The independent checker's verdict on a planner's answer, for the planning tests."""

from __future__ import annotations

from oetdm.pipeline.checker import ObstacleMap, RobotTask, check_plan
from oetdm.pipeline.planning.records import GridProblem, PlanResult


def plan_violations(problem: GridProblem, result: PlanResult, in_area: bool = True) -> list:
    """What :func:`pipeline.checker.check_plan` finds wrong with ``result`` (empty when it is
    valid): the planned robots' paths on the problem's map (1 cell = 1 unit), the unplanned
    ones resting at their starts; with ``in_area``, every robot inside the problem's area."""
    tasks = [RobotTask(a.id, a.start, a.goal, a.radius) for a in problem.agents]
    return check_plan(
        {k: p.points for k, p in result.paths.items()},
        [t for t in tasks if t.id in result.paths],
        ObstacleMap(problem.blocked, 1.0),
        1.0,
        working_area=problem.area if in_area else None,
        robots_at_rest=[t for t in tasks if t.id in result.failed],
    )
