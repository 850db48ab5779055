"""AA-SIPP(m): prioritised any-angle safe-interval path planning for disk robots.

Everything here works in **grid units**: lengths in cells (cell ``(i, j)`` is the
square ``[j, j+1) x [i, i+1)``, row = y), and time in cells travelled at unit speed
(one time unit = the time to travel one cell). :mod:`pipeline.scenario` converts to
µm and seconds.

Modules:

- :mod:`.cspace` — exact clearance field of the blocked squares, free-cell masks and the
  segment line-of-sight test (numba).
- :mod:`.intervals` — continuous-time collision intervals of a disk against the
  constant-velocity segments of other disks (numba).
- :mod:`.reservations` — the segment table of higher-priority paths and its bucket index.
- :mod:`.heuristic` — backward Dijkstra cost-to-go field (numba).
- :mod:`.sipp` — the single-agent any-angle SIPP search kernel (numba).
- :mod:`.prioritized` — the AA-SIPP(m) driver: priorities, re-planning, parking rule.
- :mod:`.conflicts` — exact first contact of two planned motions.
- :mod:`.pbs` — Priority-Based Search over the SIPP kernel.
- :mod:`.budget` — work budgets and the wall-clock outer guard.
- :mod:`.warmup` — compiling the kernels before any plan is timed.
- :mod:`.planner` — :func:`plan_paths`, the entry point.
"""

from oetdm.pipeline.planning.planner import plan_paths
from oetdm.pipeline.planning.prioritized import PlannerOptions
from oetdm.pipeline.planning.records import AgentPath, AgentSpec, GridProblem, PlanResult
from oetdm.pipeline.planning.warmup import warm_up

__all__ = ["AgentPath", "AgentSpec", "GridProblem", "PlanResult", "PlannerOptions", "plan_paths", "warm_up"]
