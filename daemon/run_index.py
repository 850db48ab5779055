"""The run index: one SQLite file (WAL) under the state directory listing every run.

A row is written when a run begins (outcome ``running``, with the writing process's identity:
pid, its start time and the boot id) and updated when it ends. Each write is its own committed
transaction with ``synchronous=FULL``, so a crash loses nothing already written; at the next
start :meth:`RunIndex.recover` marks every ``running`` row whose process no longer exists as
``interrupted``.

A full disk does not take the index down with it: beside the database a reserve file
(``runs.sqlite.reserve``, 4 MiB by default) is kept; a write refused for lack of space
frees the reserve and is tried once more, so the end of the run that filled the disk is
still recorded (:attr:`RunIndex.reserve_used` says it happened; the reserve is made again
at the next start). Only a write that fails after that raises :class:`RunIndexFull`.

    index = RunIndex(state_directory() / "runs.sqlite")
    index.recover()                                   # at service start
    index.begin("r17", {"config_digest": digest, "seed": 3, "recording": "/var/lib/oetdm/r17.rrd",
                        "robots": 4})                 # unknown keys go to ``extra``
    index.finish("r17", "ok", spheres_done=8)         # outcome and extra fields
    index.runs()                                      # [RunRecord, ...], oldest first
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from oetdm.daemon.outcomes import Outcome

RUNNING = Outcome.RUNNING.value
#: Outcomes a finished run may have.
OUTCOMES = tuple(o.value for o in Outcome if o is not Outcome.RUNNING)
_META_COLUMNS = ("config_digest", "seed", "recording")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id        TEXT PRIMARY KEY,
    started_at    REAL NOT NULL,      -- wall clock, Unix seconds
    config_digest TEXT,
    seed          INTEGER,
    recording     TEXT,
    outcome       TEXT NOT NULL,
    ended_at      REAL,               -- wall clock, Unix seconds; NULL while running or interrupted
    pid           INTEGER NOT NULL,
    proc_start    INTEGER,            -- the writer's start time (clock ticks after boot)
    boot_id       TEXT,
    extra         TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS runs_outcome ON runs(outcome);
"""


class RunIndexError(ValueError):
    """A run index operation that makes no sense (unknown run, duplicate id, bad outcome)."""


class RunIndexFull(OSError):
    """The index could not be written: no space even after its reserve was freed."""


DEFAULT_RESERVE_BYTES = 4 * 2**20


@dataclass(frozen=True)
class RunRecord:
    """One run as the index holds it; times are wall-clock Unix seconds."""

    run_id: str
    started_at: float
    outcome: str
    config_digest: str | None = None
    seed: int | None = None
    recording: str | None = None
    ended_at: float | None = None
    pid: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.outcome != RUNNING

    def to_json(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "started_at": self.started_at,
            "outcome": self.outcome,
            "config_digest": self.config_digest,
            "seed": self.seed,
            "recording": self.recording,
            "ended_at": self.ended_at,
            "pid": self.pid,
            "extra": self.extra,
        }


# ------------------------------------------------------------------ helpers
def state_directory() -> Path:
    """``$STATE_DIRECTORY`` (set by systemd's ``StateDirectory=``), else ``~/.local/state/oetdm``."""
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":", 1)[0])
    return Path.home() / ".local" / "state" / "oetdm"


def config_digest(source: bytes | str | Path) -> str:
    """``sha256:<hex>`` of a config file's bytes (a path) or of the given bytes/text."""
    data = (
        Path(source).read_bytes()
        if isinstance(source, Path)
        else (source.encode() if isinstance(source, str) else source)
    )
    return "sha256:" + hashlib.sha256(data).hexdigest()


def boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def process_start_ticks(pid: int) -> int | None:
    """Field 22 of ``/proc/PID/stat``: when the process started (tells a reused pid apart)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def process_alive(pid: int, start_ticks: int | None, boot: str | None) -> bool:
    """Whether the process that wrote a row still runs (same boot, same pid, same start)."""
    if boot is not None and boot != boot_id():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, another user's
    if start_ticks is not None:
        now = process_start_ticks(pid)
        return now is None or now == start_ticks
    return True


# ------------------------------------------------------------------ the index
class RunIndex:
    """The run index at ``path`` (created with its folder). Safe to use from several threads
    and processes; every method commits before it returns."""

    def __init__(self, path: str | Path, reserve_bytes: int = DEFAULT_RESERVE_BYTES) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.reserve_path = self.path.with_name(self.path.name + ".reserve")
        #: True once a write needed the reserve (the disk filled up).
        self.reserve_used = False
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self.reserve_ok = make_reserve(self.reserve_path, reserve_bytes)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> RunIndex:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- writing
    def begin(self, run_id: str, meta: Mapping[str, Any] | None = None) -> RunRecord:
        """Record that ``run_id`` starts now. ``meta``: ``config_digest``, ``seed``,
        ``recording``, ``started_at`` (default now); other keys are kept in ``extra``."""
        if not isinstance(run_id, str) or not run_id:
            raise RunIndexError(f"run_id: expected a non-empty string, got {run_id!r}")
        meta = dict(meta or {})
        started = float(meta.pop("started_at", time.time()))
        columns = {k: meta.pop(k, None) for k in _META_COLUMNS}
        if columns["seed"] is not None and (isinstance(columns["seed"], bool) or not isinstance(columns["seed"], int)):
            raise RunIndexError(f"seed: expected an integer, got {columns['seed']!r}")
        if columns["recording"] is not None:
            columns["recording"] = str(columns["recording"])
        pid = os.getpid()
        row = (
            run_id,
            started,
            columns["config_digest"],
            columns["seed"],
            columns["recording"],
            RUNNING,
            pid,
            process_start_ticks(pid),
            boot_id(),
            _dumps(meta),
        )
        try:
            self._write(
                lambda db: db.execute(
                    "INSERT INTO runs (run_id, started_at, config_digest, seed, recording, outcome,"
                    " pid, proc_start, boot_id, extra) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    row,
                )
            )
        except sqlite3.IntegrityError:
            raise RunIndexError(f"run {run_id!r} is already in the index") from None
        return self._require(run_id)

    def finish(self, run_id: str, outcome: Outcome | str, **extra: Any) -> RunRecord:
        """Record the end of a running run: ``outcome`` (an :class:`Outcome` other than
        ``running``, or its value), the end time (now, or ``ended_at=``) and extra fields
        merged into ``extra``."""
        if outcome not in OUTCOMES:
            raise RunIndexError(f"outcome: expected one of {', '.join(OUTCOMES)}, got {outcome!r}")
        outcome = Outcome(outcome).value
        ended = float(extra.pop("ended_at", time.time()))

        def update(db: sqlite3.Connection) -> None:
            row = db.execute("SELECT outcome, extra FROM runs WHERE run_id = ?", (run_id,)).fetchone()
            if row is None:
                raise RunIndexError(f"run {run_id!r} is not in the index")
            if row["outcome"] != RUNNING:
                raise RunIndexError(f"run {run_id!r} already finished ({row['outcome']})")
            merged = {**json.loads(row["extra"]), **extra}
            db.execute(
                "UPDATE runs SET outcome = ?, ended_at = ?, extra = ? WHERE run_id = ?",
                (outcome, ended, _dumps(merged), run_id),
            )

        self._write(update)
        return self._require(run_id)

    def recover(self) -> list[RunRecord]:
        """Mark every ``running`` run whose writing process is gone as ``interrupted``
        (``extra.recovered_at``: when this was noticed); returns those runs."""
        now = time.time()
        marked: list[str] = []

        def mark(db: sqlite3.Connection) -> None:
            marked.clear()
            rows = db.execute(
                "SELECT run_id, pid, proc_start, boot_id, extra FROM runs WHERE outcome = ?", (RUNNING,)
            ).fetchall()
            for row in rows:
                if process_alive(row["pid"], row["proc_start"], row["boot_id"]):
                    continue
                extra = {
                    **json.loads(row["extra"]),
                    "recovered_at": now,
                    "detail": f"process {row['pid']} ended before the run finished",
                }
                db.execute(
                    "UPDATE runs SET outcome = ?, extra = ? WHERE run_id = ?",
                    (Outcome.INTERRUPTED.value, _dumps(extra), row["run_id"]),
                )
                marked.append(row["run_id"])

        self._write(mark)
        return [self._require(r) for r in marked]

    # ---- reading
    def runs(self, outcome: str | None = None) -> list[RunRecord]:
        """Every run (or those with ``outcome``), oldest first."""
        sql = "SELECT * FROM runs"
        args: tuple[str, ...] = ()
        if outcome is not None:
            sql, args = sql + " WHERE outcome = ?", (outcome,)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY started_at, run_id", args).fetchall()
        return [_record(r) for r in rows]

    def get(self, run_id: str) -> RunRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        return None if row is None else _record(row)

    # ---- internals
    def _require(self, run_id: str) -> RunRecord:
        record = self.get(run_id)
        if record is None:
            raise RunIndexError(f"run {run_id!r} is not in the index")
        return record

    def _transaction(self) -> _Transaction:
        return _Transaction(self._db, self._lock)

    def _write(self, fn: Callable[[sqlite3.Connection], Any]) -> Any:
        """Run ``fn(db)`` in a transaction; out of space: free the reserve, try once more."""
        try:
            with self._transaction() as db:
                return fn(db)
        except sqlite3.OperationalError as exc:
            if not _is_full(exc):
                raise
            if not self._release_reserve():
                raise RunIndexFull(f"run index {self.path}: {exc} (no reserve left)") from None
        try:
            with self._transaction() as db:
                return fn(db)
        except sqlite3.OperationalError as exc:
            if not _is_full(exc):
                raise
            raise RunIndexFull(f"run index {self.path}: {exc}, even with its reserve freed") from None

    def _release_reserve(self) -> bool:
        try:
            self.reserve_path.unlink()
        except FileNotFoundError:
            return False
        self.reserve_used = True
        return True


class _Transaction:
    """``BEGIN IMMEDIATE`` … ``COMMIT`` (``ROLLBACK`` on error) under the index's lock."""

    def __init__(self, db: sqlite3.Connection, lock: threading.Lock) -> None:
        self._db, self._lock = db, lock

    def __enter__(self) -> sqlite3.Connection:
        self._lock.acquire()
        try:
            self._db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self._lock.release()
            raise
        return self._db

    def __exit__(self, exc_type: Any, *rest: Any) -> None:
        try:
            self._db.execute("ROLLBACK" if exc_type else "COMMIT")
        finally:
            self._lock.release()


def make_reserve(path: Path, size: int) -> bool:
    """Write ``size`` bytes of zeros at ``path`` (real blocks, not a sparse file) unless it
    is already there at that size; False (and no file) when the disk has no room."""
    try:
        if path.exists() and path.stat().st_size >= size:
            return True
        with open(path, "wb") as f:
            chunk = bytes(min(size, 2**20))
            left = size
            while left > 0:
                left -= f.write(chunk[: min(left, len(chunk))])
            f.flush()
            os.fsync(f.fileno())
        return True
    except OSError:
        path.unlink(missing_ok=True)
        return False


def _is_full(exc: sqlite3.OperationalError) -> bool:
    """True for SQLite's "database or disk is full" (its primary code, extended codes aside)."""
    return (exc.sqlite_errorcode & 0xFF) == sqlite3.SQLITE_FULL


def _dumps(data: Mapping[str, Any]) -> str:
    try:
        return json.dumps(data, default=str, separators=(",", ":"), allow_nan=False)
    except ValueError as exc:
        raise RunIndexError(f"extra fields must be JSON without NaN or Infinity: {exc}") from None


def _record(row: sqlite3.Row) -> RunRecord:
    return RunRecord(
        run_id=row["run_id"],
        started_at=row["started_at"],
        outcome=row["outcome"],
        config_digest=row["config_digest"],
        seed=row["seed"],
        recording=row["recording"],
        ended_at=row["ended_at"],
        pid=row["pid"],
        extra=json.loads(row["extra"]),
    )
