"""The rig's one authoritative state, as an explicit state machine.

States::

    idle ──> calibrating ──> detecting ──> planning ──> running[collect→transport→release]
      ^           │              │            │          │   ^
      │           └──────────────┴────────────┴──> paused ┘   (pause / resume)
      └──────── aborting <── (any busy state)   holding <── (any state, on a fault)

Every change (state, stage or progress) increments :attr:`StateSnapshot.seq` and is sent to
the listeners as a :class:`StateEvent` with the new :class:`StateSnapshot`. An invalid
change raises :class:`TransitionError` and changes nothing. Which command verbs are allowed
in which state is decided here too (:func:`command_allowed`, :meth:`StateMachine.check_command`).

Times are seconds from ``time.monotonic`` (``time_s``) plus wall-clock Unix seconds
(``wall_time``) for people reading the state from other machines.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import structlog

log = structlog.get_logger(__name__)


class State(str, enum.Enum):
    IDLE = "idle"
    CALIBRATING = "calibrating"
    DETECTING = "detecting"
    PLANNING = "planning"
    RUNNING = "running"
    PAUSED = "paused"
    HOLDING = "holding"
    ABORTING = "aborting"


class Stage(str, enum.Enum):
    """The execution stage inside ``running`` (kept while ``paused`` or ``holding``)."""

    COLLECT = "collect"
    TRANSPORT = "transport"
    RELEASE = "release"


S = State
#: Allowed state changes: from -> set of to.
TRANSITIONS: Mapping[State, frozenset[State]] = {
    S.IDLE: frozenset({S.CALIBRATING, S.DETECTING, S.PLANNING, S.HOLDING}),
    S.CALIBRATING: frozenset({S.IDLE, S.DETECTING, S.HOLDING, S.ABORTING}),
    S.DETECTING: frozenset({S.IDLE, S.PLANNING, S.HOLDING, S.ABORTING}),
    S.PLANNING: frozenset({S.IDLE, S.RUNNING, S.DETECTING, S.HOLDING, S.ABORTING}),
    S.RUNNING: frozenset({S.IDLE, S.PAUSED, S.DETECTING, S.PLANNING, S.HOLDING, S.ABORTING}),
    S.PAUSED: frozenset({S.RUNNING, S.HOLDING, S.ABORTING}),
    S.HOLDING: frozenset({S.RUNNING, S.IDLE, S.ABORTING}),
    S.ABORTING: frozenset({S.IDLE, S.HOLDING}),
}

#: Allowed stage changes inside a run (release -> collect starts the next cluster).
STAGE_TRANSITIONS: Mapping[Stage, frozenset[Stage]] = {
    Stage.COLLECT: frozenset({Stage.TRANSPORT}),
    Stage.TRANSPORT: frozenset({Stage.RELEASE}),
    Stage.RELEASE: frozenset({Stage.COLLECT}),
}

#: States that keep the run's stage (a run is in progress, possibly held still).
STAGE_STATES = frozenset({S.RUNNING, S.PAUSED, S.HOLDING})

_ANY = frozenset(State)
_BUSY = frozenset({S.CALIBRATING, S.DETECTING, S.PLANNING, S.RUNNING, S.PAUSED, S.HOLDING})
#: Which verbs may be sent in which states. ``config`` with ``set`` is ``config:set``.
COMMAND_STATES: Mapping[str, frozenset[State]] = {
    "swap": frozenset({S.IDLE}),
    "harvest": frozenset({S.IDLE}),
    "detect": frozenset({S.IDLE}),
    "calibrate": frozenset({S.IDLE}),
    "pause": frozenset({S.RUNNING}),
    "resume": frozenset({S.PAUSED, S.HOLDING}),
    "abort": _BUSY,
    "status": _ANY,
    "config": _ANY,
    "config:set": frozenset({S.IDLE, S.PAUSED, S.HOLDING}),
}


class TransitionError(ValueError):
    """A state change that the transition table does not allow (nothing was changed)."""


class CommandRefused(ValueError):
    """A command verb not allowed in the current state (nothing was changed)."""


@dataclass(frozen=True)
class Fault:
    """What put the rig into ``holding``: a short reason, the source (task or device), time."""

    reason: str
    source: str = ""
    time_s: float = 0.0


@dataclass(frozen=True)
class StateSnapshot:
    """The whole state at one sequence number."""

    state: State = State.IDLE
    stage: Stage | None = None
    run_id: str | None = None
    seq: int = 0
    time_s: float = 0.0
    wall_time: float = 0.0
    last_fault: Fault | None = None
    progress: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict:
        """A JSON-ready dict (enums as their string values)."""
        return {
            "state": self.state.value,
            "stage": self.stage.value if self.stage else None,
            "run_id": self.run_id,
            "seq": self.seq,
            "time_s": self.time_s,
            "wall_time": self.wall_time,
            "last_fault": asdict(self.last_fault) if self.last_fault else None,
            "progress": dict(self.progress),
        }


@dataclass(frozen=True)
class StateEvent:
    """One change. ``kind`` is ``"transition"``, ``"stage"`` or ``"progress"``."""

    kind: str
    from_state: State
    to_state: State
    from_stage: Stage | None
    to_stage: Stage | None
    reason: str
    seq: int
    time_s: float
    run_id: str | None = None

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "from": self.from_state.value,
            "to": self.to_state.value,
            "from_stage": self.from_stage.value if self.from_stage else None,
            "to_stage": self.to_stage.value if self.to_stage else None,
            "reason": self.reason,
            "seq": self.seq,
            "time_s": self.time_s,
            "run_id": self.run_id,
        }


Listener = Callable[[StateEvent, StateSnapshot], None]


def command_allowed(verb: str, state: State, *, mutating: bool = True) -> bool:
    """Whether ``verb`` may be sent in ``state``; ``mutating=False`` for read-only forms
    (``config`` without ``set``)."""
    key = "config:set" if verb == "config" and mutating else verb
    states = COMMAND_STATES.get(key)
    return states is not None and state in states


class StateMachine:
    """The rig's state, changed only through the transition table.

    Thread-safe; listeners are called synchronously after each change, in order, outside
    the lock, and a listener that raises is logged and skipped.
    """

    def __init__(
        self, clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time
    ) -> None:
        self._clock = clock
        self._wall = wall_clock
        self._lock = threading.Lock()
        self._snap = StateSnapshot(time_s=clock(), wall_time=wall_clock())
        self._listeners: list[Listener] = []

    def use_clock(self, clock: Callable[[], float]) -> None:
        """Stamp ``time_s`` from ``clock`` from now on (the lockstep rig's simulated time)."""
        with self._lock:
            self._clock = clock
            self._snap = replace(self._snap, time_s=clock())

    # ---- reading
    @property
    def snapshot(self) -> StateSnapshot:
        return self._snap

    @property
    def state(self) -> State:
        return self._snap.state

    @property
    def stage(self) -> Stage | None:
        return self._snap.stage

    @property
    def seq(self) -> int:
        return self._snap.seq

    def add_listener(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(event, snapshot)`` on every change; returns a remover."""
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener) if listener in self._listeners else None

    # ---- changing
    def transition(
        self, to: State | str, reason: str = "", *, stage: Stage | str | None = None, run_id: str | None = None
    ) -> StateEvent:
        """Move to state ``to``.

        ``stage`` is required when entering ``running`` from ``planning`` (it is kept when
        resuming from ``paused``/``holding``) and refused outside running/paused/holding.
        ``run_id`` starts a new run (only when leaving ``idle``); returning to ``idle``
        clears the run id, stage and progress.
        """
        to = State(to)
        new_stage = Stage(stage) if stage is not None else None
        with self._lock:
            cur = self._snap
            if to not in TRANSITIONS[cur.state]:
                allowed = ", ".join(sorted(s.value for s in TRANSITIONS[cur.state]))
                raise TransitionError(f"cannot go from {cur.state.value} to {to.value} (allowed: {allowed})")
            if run_id is not None and cur.state is not State.IDLE:
                raise TransitionError(f"a run id can only be set when leaving idle, not in {cur.state.value}")
            stage_after = self._stage_after(cur, to, new_stage)
            changes: dict[str, Any] = {"state": to, "stage": stage_after}
            if cur.state is State.IDLE and run_id is not None:
                changes.update(run_id=run_id, progress={})
            if to is State.IDLE:
                changes.update(run_id=None, stage=None, progress={})
            event, snap = self._commit("transition", cur, reason, changes)
        self._notify(event, snap)
        return event

    def set_stage(self, stage: Stage | str, reason: str = "") -> StateEvent:
        """Advance the stage while ``running`` (collect → transport → release → collect)."""
        stage = Stage(stage)
        with self._lock:
            cur = self._snap
            if cur.state is not State.RUNNING:
                raise TransitionError(f"stage can only change while running, not {cur.state.value}")
            if cur.stage is None or stage not in STAGE_TRANSITIONS[cur.stage]:
                allowed = ", ".join(s.value for s in STAGE_TRANSITIONS[cur.stage]) if cur.stage else "-"
                raise TransitionError(
                    f"cannot go from stage {cur.stage.value if cur.stage else None} to "
                    f"{stage.value} (allowed: {allowed})"
                )
            event, snap = self._commit("stage", cur, reason, {"stage": stage})
        self._notify(event, snap)
        return event

    def update_progress(self, reason: str = "progress", **values: Any) -> StateEvent:
        """Merge ``values`` into the progress dict (JSON-ready values)."""
        with self._lock:
            cur = self._snap
            event, snap = self._commit("progress", cur, reason, {"progress": {**cur.progress, **values}})
        self._notify(event, snap)
        return event

    def fault(self, reason: str, source: str = "") -> StateEvent:
        """Record a fault and go to ``holding`` (from any state, holding included: a fault
        while holding only updates ``last_fault``)."""
        with self._lock:
            cur = self._snap
            f = Fault(reason=reason, source=source, time_s=self._clock())
            changes: dict[str, Any] = {"state": State.HOLDING, "last_fault": f}
            if cur.state not in STAGE_STATES:
                changes["stage"] = None
            event, snap = self._commit("transition", cur, f"fault: {reason}", changes)
        self._notify(event, snap)
        return event

    # ---- commands
    def check_command(self, verb: str, *, mutating: bool = True) -> None:
        """Raise :class:`CommandRefused` unless ``verb`` is allowed in the current state."""
        state = self._snap.state
        if command_allowed(verb, state, mutating=mutating):
            return
        key = "config:set" if verb == "config" and mutating else verb
        states = COMMAND_STATES.get(key)
        if states is None:
            raise CommandRefused(f"unknown command {verb!r}")
        allowed = ", ".join(sorted(s.value for s in states))
        raise CommandRefused(f"{key} is not allowed while {state.value} (allowed in: {allowed})")

    # ---- internals
    @staticmethod
    def _stage_after(cur: StateSnapshot, to: State, stage: Stage | None) -> Stage | None:
        if to not in STAGE_STATES:
            if stage is not None:
                raise TransitionError(f"a stage is only valid in running, paused or holding, not {to.value}")
            return None
        if to is State.RUNNING and cur.state is State.PLANNING:
            if stage is None:
                raise TransitionError("entering running from planning needs a stage")
            return stage
        if stage is not None and stage is not cur.stage:
            raise TransitionError(
                f"stage {stage.value} given, but {to.value} keeps the current "
                f"stage {cur.stage.value if cur.stage else None}"
            )
        return cur.stage

    def _commit(
        self, kind: str, cur: StateSnapshot, reason: str, changes: dict[str, Any]
    ) -> tuple[StateEvent, StateSnapshot]:
        now = self._clock()
        new = replace(cur, seq=cur.seq + 1, time_s=now, wall_time=self._wall(), **changes)
        self._snap = new
        event = StateEvent(
            kind=kind,
            from_state=cur.state,
            to_state=new.state,
            from_stage=cur.stage,
            to_stage=new.stage,
            reason=reason,
            seq=new.seq,
            time_s=now,
            run_id=new.run_id or cur.run_id,
        )
        return event, new

    def _notify(self, event: StateEvent, snap: StateSnapshot) -> None:
        for listener in list(self._listeners):
            try:
                listener(event, snap)
            except Exception:  # a broken listener must not break the rig's state
                log.exception("state listener failed", listener=repr(listener))
