"""Why a mission could not be planned: the errors, kept apart from the planner so that
code that only needs to name them (the daemon's outcomes, a client) does not load it."""

from __future__ import annotations


class MissionError(RuntimeError):
    """A stage could not be planned or failed the independent check; says which and why.
    ``robots``: the robots the planner found no path for (empty when not one robot's)."""

    def __init__(self, message: str, robots: tuple[int, ...] = ()):
        super().__init__(message)
        self.robots = tuple(robots)


class NoRunIn(MissionError):
    """No clear straight run-in reaches an end point (a pick or a drop), or none keeps the
    robots that run in together apart."""
