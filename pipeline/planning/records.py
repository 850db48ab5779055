"""Records of the grid-level planning problem and its answer (cells, unit-speed time)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class AgentSpec:
    """One robot: centre start and goal (cells, continuous), radius (cells).

    ``start_interval``: optional ``(t0, t1)`` (time units) — the robot is at its start
    from ``t0`` and must have left it by ``t1``.
    """

    id: str
    start: tuple[float, float]
    goal: tuple[float, float]
    radius: float
    start_interval: tuple[float, float] | None = None


@dataclass(frozen=True)
class GridProblem:
    """Blocked cells (``blocked[i, j]``, row = y) and the robots to move.

    ``working_area``: ``(x0, y0, x1, y1)`` in cells; every robot disk must stay inside.
    Defaults to the whole grid.
    """

    blocked: np.ndarray
    agents: tuple[AgentSpec, ...]
    working_area: tuple[float, float, float, float] | None = None

    @property
    def area(self) -> tuple[float, float, float, float]:
        h, w = self.blocked.shape
        if self.working_area is None:
            return (0.0, 0.0, float(w), float(h))
        x0, y0, x1, y1 = self.working_area
        return (max(0.0, x0), max(0.0, y0), min(float(w), x1), min(float(h), y1))


@dataclass
class AgentPath:
    """A planned path: rows ``(t, x, y)``, piecewise linear, held at the last row forever.

    Time starts at 0 at the start; speed is 1 cell per time unit on every moving piece.
    """

    id: str
    points: np.ndarray

    @property
    def arrival(self) -> float:
        """Time of the last row (the robot stays at its goal afterwards)."""
        return float(self.points[-1, 0])

    @property
    def length(self) -> float:
        d = np.diff(self.points[:, 1:], axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())


@dataclass
class PlanResult:
    """Paths of the robots that were planned, reasons for those that were not.

    ``seconds``: planning wall time (compilation excluded); ``expansions``: SIPP work.
    """

    paths: dict[str, AgentPath]
    failed: dict[str, str]
    seconds: float
    order: list[str] = field(default_factory=list)
    attempts: int = 1
    expansions: int = 0
    method: str = "prioritized"  # which method gave the answer ("pbs", "prioritized" or "aside")
    guard_fired: bool = False  # the wall-clock outer guard stopped the work
    pbs_nodes: int = 0  # high-level PBS nodes generated

    @property
    def sum_of_costs(self) -> float:
        return float(sum(p.arrival for p in self.paths.values()))

    @property
    def makespan(self) -> float:
        return float(max((p.arrival for p in self.paths.values()), default=0.0))
