"""How a run ended, as values rather than words in a message.

:class:`Outcome` is what the run index stores and the replies carry; :class:`Aborted` is
what a run raises when an operator's abort reaches one of its checkpoints.
"""

from __future__ import annotations

import enum

from oetdm.pipeline.mission_errors import MissionError


class Outcome(str, enum.Enum):
    """A run's outcome in the run index and in ``status`` replies."""

    RUNNING = "running"  #: begun, not ended (yet)
    OK = "ok"  #: every target delivered
    FAILED = "failed"  #: ended without every delivery, or held for a fault and ended so
    ABORTED = "aborted"  #: an operator's abort ended it
    ERROR = "error"  #: the daemon itself failed while the run was going on
    INTERRUPTED = "interrupted"  #: the daemon stopped (killed, power lost) before the run ended


class Aborted(Exception):
    """An operator's abort reached the run at a checkpoint; ``during`` says where."""

    def __init__(self, during: str):
        super().__init__(f"aborted during {during}")
        self.during = during


class DoubtfulScene(MissionError):
    """The first look is not good enough to plan on (too few robots, or a robot found with
    a low score); ``problems`` says each reason. The run holds before anything moves."""

    def __init__(self, problems: list[str]):
        super().__init__("not planning on this detection: " + "; ".join(problems))
        self.problems = list(problems)
