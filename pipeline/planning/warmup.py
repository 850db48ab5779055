"""Compile the planning kernels before any plan is timed.

The numba kernels are compiled with ``cache=True``: the machine code is stored beside the
sources (``__pycache__``, or ``NUMBA_CACHE_DIR`` when set) the first time and loaded from
there afterwards. :func:`warm_up` plans a small hand-made instance that runs every kernel
with the argument types real plans use, once per process; :func:`.planner.plan_paths`
calls it before starting its clock, and the daemon calls it at start before it says
ready, so neither a plan's time limit nor its ``seconds`` ever include compilation.
"""

from __future__ import annotations

import threading
import time

import numpy as np

_lock = threading.Lock()
_done = False


def warm_up() -> float:
    """Compile or load every planning kernel (idempotent); returns the seconds it took."""
    global _done
    if _done:
        return 0.0
    with _lock:
        if _done:
            return 0.0
        from oetdm.pipeline.planning.planner import _plan
        from oetdm.pipeline.planning.prioritized import PlannerOptions

        t0 = time.perf_counter()
        _plan(warm_up_problem(), PlannerOptions(time_limit_s=3600.0), None)
        _done = True
        return time.perf_counter() - t0


def warm_up_problem():
    """Two robots crossing through a door, a third resting off their way, a fourth whose
    goal is walled off: corridors, waits, PBS branching, re-planning and the withdrawal
    of paths crossing an unplanned robot all run (grid units)."""
    from oetdm.pipeline.planning.records import AgentSpec, GridProblem

    blocked = np.zeros((24, 64), bool)
    blocked[:, 23:25] = True
    blocked[9:15, 23:25] = False
    blocked[2:22, 50:52] = True  # a closed box round (57, 12)
    blocked[2:22, 62:64] = True
    blocked[2:4, 50:64] = True
    blocked[20:22, 50:64] = True
    agents = (
        AgentSpec("a", (4.5, 12.0), (43.5, 12.0), 2.5),
        AgentSpec("b", (43.5, 11.5), (4.5, 12.5), 2.5),
        AgentSpec("c", (10.0, 3.5), (10.0, 3.5), 2.5),
        AgentSpec("d", (33.0, 12.0), (57.0, 12.0), 2.5),
    )
    return GridProblem(blocked, agents)
