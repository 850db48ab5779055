"""What a run did, as records its steps return, and the report built from them once.

A step of a plan or of the engine does not fill in the report: it returns (or adds to the
run's :class:`RunLog`) a small frozen record of what happened: a calibration, a look, a
plan, a stage run, a re-plan, a target given up, the closing look, the verdict. When the
run ends the engine folds the log into one :class:`RunReport` (:func:`build_report`);
nothing changes it after. A step that needs to know what was booked so far (the verdict
asks which targets were given up) reads the log (:meth:`RunLog.so_far`), not a half-made
report.

Positions are sample µm, times seconds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TypeAlias

from oetdm.daemon.outcomes import Outcome
from oetdm.pipeline.mission import SwapTask

Point = tuple[float, float]


@dataclass(frozen=True)
class Calibrated:
    """The projector was calibrated to the camera: residual ``rms_px`` (DMD px RMS)."""

    rms_px: float


@dataclass(frozen=True)
class Looked:
    """A detection ran for ``seconds`` (the report keeps the last)."""

    seconds: float


@dataclass(frozen=True)
class Planned:
    """Planning took ``seconds`` (a run's plans add up); ``first_picks`` (target id -> µm):
    where the targets lay when the run chose them, if this plan chose them (a harvest's
    rounds each choose theirs: the report keeps every target's first)."""

    seconds: float
    first_picks: Mapping[int, Point] | None = None


@dataclass(frozen=True)
class StageRan:
    """A stage (collect, transport, release) ran to its end for ``seconds``."""

    stage: str
    seconds: float


@dataclass(frozen=True)
class Replanned:
    """The run planned again mid-way; ``entry`` says why (``{"why": ..., ...}``)."""

    entry: Mapping[str, object]


@dataclass(frozen=True)
class Recollected:
    """A carried target was lost and collected again (``{"robot", "target", "state",
    "collected_again"}``)."""

    entry: Mapping[str, object]


@dataclass(frozen=True)
class Skipped:
    """A target or robot left out, and why (``{"target" | "robot", "why"}``)."""

    entry: Mapping[str, object]


@dataclass(frozen=True)
class GivenUp:
    """``task`` taken out of the run mid-way, for ``why``: its target is not delivered."""

    task: SwapTask
    why: str


@dataclass(frozen=True)
class NotDelivered:
    """A target that did not reach its goal, explained (``{"target", "robot", "goal",
    "seen_at", "error_um", "why"}``); ``counted``: also one of the run's undelivered
    targets (a target already given up is explained without being counted twice)."""

    detail: Mapping[str, object]
    counted: bool = False


@dataclass(frozen=True)
class TripPlanned:
    """A harvest trip of several targets (capacity > 1): robot ``robot`` collects
    ``targets`` in this order and releases them together at ``drop`` (µm) near depot
    ``depot``; ``trip`` counts the run's trips from 1."""

    trip: int
    robot: int
    targets: tuple[int, ...]
    drop: Point
    depot: int


@dataclass(frozen=True)
class RoundsDone:
    """A harvest ran ``rounds`` rounds."""

    rounds: int


@dataclass(frozen=True)
class ClosingLook:
    """The look after the run: for each task's target, where it was seen near its drop."""

    detected_final: Mapping[int, Point]


@dataclass(frozen=True)
class Scored:
    """The verdict: every target delivered (``ok``), else ``error`` says which were not."""

    ok: bool
    error: str | None = None


@dataclass(frozen=True)
class Ended:
    """The run ended early on ``error``; ``aborted``: an operator's abort ended it."""

    error: str
    aborted: bool = False


Record: TypeAlias = (
    Calibrated
    | Looked
    | Planned
    | StageRan
    | Replanned
    | Recollected
    | Skipped
    | GivenUp
    | NotDelivered
    | TripPlanned
    | RoundsDone
    | ClosingLook
    | Scored
    | Ended
)


@dataclass
class RunLog:
    """The records of one run, in the order they happened."""

    records: list[Record] = field(default_factory=list)

    def add(self, record: Record) -> Record:
        """Book ``record``; returns it."""
        self.records.append(record)
        return record

    def extend(self, records: Iterable[Record]) -> None:
        for r in records:
            self.add(r)

    def so_far(self, run_id: str = "") -> RunReport:
        """The report the records booked so far would give (for steps that read back)."""
        return build_report(run_id, self)


@dataclass(frozen=True)
class RunReport:
    """What a run did: tasks, timings (s) and, per target, where it ended (sample µm).
    Built once, by :func:`build_report`, when the run ends."""

    run_id: str
    ok: bool
    error: str | None = None
    calibration_rms_px: float | None = None
    detect_s: float | None = None
    plan_s: float | None = None
    durations_s: dict[str, float] = field(default_factory=dict)
    tasks: list[SwapTask] = field(default_factory=list)
    #: target id -> where it lay when the run chose it (µm); a task's pick moves when the
    #: target is collected again, this does not
    first_picks: dict[int, Point] = field(default_factory=dict)
    detected_final: dict[int, Point] = field(default_factory=dict)
    scheduler: dict = field(default_factory=dict)
    max_lag_um: dict[int, float] = field(default_factory=dict)
    replans: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)  # targets left where they are, and why
    given_up: list[SwapTask] = field(default_factory=list)  # tasks taken out mid-run (in ``skipped`` too)
    undelivered: list[int] = field(default_factory=list)  # targets lost on the way, given up
    rounds: int = 0
    #: a harvest's trips of several targets: {"trip", "robot", "targets" (in collect order), "drop", "depot"}
    trips: list[dict] = field(default_factory=list)
    recollects: list[dict] = field(default_factory=list)  # a carried target lost and collected again
    #: each target not delivered: {"target", "robot", "goal", "seen_at" (µm or None), "error_um", "why"}
    undelivered_detail: list[dict] = field(default_factory=list)
    aborted: bool = False  # an operator's abort ended it

    @property
    def outcome(self) -> Outcome:
        """How the run ended (an abort, every target delivered, or not)."""
        return Outcome.ABORTED if self.aborted else Outcome.OK if self.ok else Outcome.FAILED


def build_report(
    run_id: str,
    log: RunLog,
    tasks: Iterable[SwapTask] = (),
    scheduler: Mapping | None = None,
    max_lag_um: Mapping[int, float] | None = None,
) -> RunReport:
    """Fold ``log`` into the run's report. ``tasks``: the tasks as the run left them;
    ``scheduler`` and ``max_lag_um``: the pattern scheduler's figures, if it ran."""
    ok, error, aborted = False, None, False
    calibration = detect_s = plan_s = None
    durations: dict[str, float] = {}
    first_picks: dict[int, Point] = {}
    detected_final: dict[int, Point] = {}
    replans: list[dict] = []
    recollects: list[dict] = []
    skipped: list[dict] = []
    given_up: list[SwapTask] = []
    undelivered: list[int] = []
    detail: list[dict] = []
    rounds = 0
    trips: list[dict] = []
    for r in log.records:
        match r:
            case Calibrated(rms_px=rms):
                calibration = float(rms)
            case Looked(seconds=s):
                detect_s = float(s)
            case Planned(seconds=s, first_picks=picks):
                plan_s = round((plan_s or 0.0) + s, 3)
                if picks is not None:  # a target chosen again (a harvest's retry) keeps its first pick
                    first_picks = {**dict(picks), **first_picks}
            case StageRan(stage=name, seconds=s):
                durations[name] = round(durations.get(name, 0.0) + s, 3)
            case Replanned(entry=e):
                replans.append(dict(e))
            case Recollected(entry=e):
                recollects.append(dict(e))
            case Skipped(entry=e):
                skipped.append(dict(e))
            case GivenUp(task=t, why=why):
                given_up.append(t)
                undelivered.append(t.target)
                skipped.append({"robot": t.robot, "target": t.target, "why": why})
            case NotDelivered(detail=d, counted=counted):
                detail.append(dict(d))
                target = d.get("target")
                if counted and isinstance(target, int):
                    undelivered.append(target)
            case TripPlanned(trip=n, robot=k, targets=ts, drop=drop, depot=depot):
                trips.append(
                    {"trip": n, "robot": k, "targets": list(ts), "drop": [round(v, 1) for v in drop], "depot": depot}
                )
            case RoundsDone(rounds=n):
                rounds = n
            case ClosingLook(detected_final=final):
                detected_final = dict(final)
            case Scored(ok=good, error=why):
                ok, error = good, why
            case Ended(error=why, aborted=by_abort):
                ok, error, aborted = False, why, by_abort
    return RunReport(
        run_id,
        ok=ok,
        error=error,
        calibration_rms_px=calibration,
        detect_s=detect_s,
        plan_s=plan_s,
        durations_s=durations,
        tasks=list(tasks),
        first_picks=first_picks,
        detected_final=detected_final,
        scheduler=dict(scheduler or {}),
        max_lag_um=dict(max_lag_um or {}),
        replans=replans,
        skipped=skipped,
        given_up=given_up,
        undelivered=undelivered,
        rounds=rounds,
        trips=trips,
        recollects=recollects,
        undelivered_detail=detail,
        aborted=aborted,
    )
