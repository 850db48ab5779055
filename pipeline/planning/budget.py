"""Work budgets of one planning call, and its wall-clock outer guard.

The searches are limited in *work* (SIPP expansions, re-planning rounds, high-level
nodes), never by the clock, so the same instance and options give the same answer on an
idle or a busy machine. The wall-clock limit stays as an outer guard only: when it fires
the call stops, returns what is consistent so far and says so (``PlanResult.guard_fired``
and the reasons in ``failed``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass
class Budget:
    """Expansions left for the whole call, the cap of one search, and the guard.

    ``deadline``: ``time.perf_counter()`` value after which the guard fires (s).
    """

    expansions: int
    per_search: int
    deadline: float
    spent: int = 0
    guard_fired: bool = False

    @classmethod
    def start(cls, expansions: int, per_search: int, time_limit_s: float) -> Budget:
        return cls(int(expansions), int(per_search), time.perf_counter() + time_limit_s)

    def search_limit(self) -> int:
        """Expansions the next search may use."""
        return max(0, min(self.per_search, self.expansions))

    def charge(self, n: int) -> None:
        self.expansions -= int(n)
        self.spent += int(n)

    @property
    def exhausted(self) -> bool:
        """No expansions left for the call (a work limit: load-independent)."""
        return self.expansions <= 0

    def guard(self) -> bool:
        """True (and remembered) once the wall-clock deadline has passed."""
        if not self.guard_fired and time.perf_counter() > self.deadline:
            self.guard_fired = True
        return self.guard_fired

    def stop(self) -> bool:
        """Whether the call must stop now (work exhausted or guard fired)."""
        return self.exhausted or self.guard()

    def sub(self, expansions: int, per_search: int | None = None) -> Budget:
        """A budget for a sub-search of at most ``expansions`` from this one (same guard,
        optionally a smaller cap per search); charge the parent with :meth:`settle`."""
        cap = self.per_search if per_search is None else min(self.per_search, int(per_search))
        return Budget(min(int(expansions), self.expansions), cap, self.deadline, guard_fired=self.guard_fired)

    def settle(self, child: Budget) -> None:
        self.charge(child.spent)
        self.guard_fired |= child.guard_fired
