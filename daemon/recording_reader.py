"""Read a Rerun recording back: which entities it holds, how many rows, its properties.

Uses ``rerun.chunk.RrdReader`` (rerun-sdk 0.41; ``rr.dataframe`` is gone). It also opens
files cut short by a crash (no footer): ``complete`` is then False.
"""

from __future__ import annotations

import collections
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr

PROPERTIES = "__properties"


@dataclass(frozen=True)
class RecordingSummary:
    """What one ``.rrd`` holds. Entity paths are without the leading ``/``; ``rows`` counts
    temporal rows, ``static_rows`` static ones (properties excluded from both)."""

    path: Path
    application_id: str
    recording_id: str
    recording_name: str | None
    rows: dict[str, int]
    static_rows: dict[str, int]
    properties: dict[str, dict[str, Any]] = field(default_factory=dict)
    blueprints: int = 0
    complete: bool = True

    @property
    def entity_paths(self) -> set[str]:
        return set(self.rows) | set(self.static_rows)

    def count(self, prefix: str) -> int:
        """Temporal rows of every entity at or under ``prefix``."""
        return sum(n for p, n in self.rows.items() if p == prefix or p.startswith(prefix + "/"))


def _chunks(path: Path) -> tuple[rr.chunk.RrdReader, list, bool]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = rr.chunk.RrdReader(path)
    complete = not any("no footer" in str(w.message) for w in caught)
    return reader, list(reader.stream()), complete


def _first(value: Any) -> Any:
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def read_recording(path: str | Path) -> RecordingSummary:
    """Summarise the first recording store of ``path``."""
    path = Path(path)
    reader, chunks, complete = _chunks(path)
    recordings = reader.recordings()
    if not recordings:
        raise ValueError(f"{path}: no recording store in the file")
    rows: dict[str, int] = collections.Counter()
    static: dict[str, int] = collections.Counter()
    props: dict[str, dict[str, Any]] = collections.defaultdict(dict)
    name = None
    for chunk in chunks:
        entity = chunk.entity_path.lstrip("/")
        if entity == PROPERTIES or entity.startswith(PROPERTIES + "/"):
            prop = entity[len(PROPERTIES) + 1 :] or "recording"
            for row in chunk.to_record_batch().to_pylist():
                for key, value in row.items():
                    if key == "rerun.controls.RowId":
                        continue
                    if key == "RecordingInfo:name":
                        name = _first(value)
                    props[prop][key] = _first(value)
            continue
        (static if chunk.is_static else rows)[entity] += chunk.num_rows
    first = recordings[0]
    return RecordingSummary(
        path=path,
        application_id=first.application_id,
        recording_id=first.recording_id,
        recording_name=name,
        rows=dict(rows),
        static_rows=dict(static),
        properties=dict(props),
        blueprints=len(reader.blueprints()),
        complete=complete,
    )


def column_values(path: str | Path, entity: str, column: str) -> list[Any]:
    """Every value of one component column (e.g. ``"Scalars:scalars"``) of ``entity``, in
    file order; single-element lists are unwrapped."""
    _, chunks, _ = _chunks(Path(path))
    want = "/" + entity.lstrip("/")
    out: list[Any] = []
    for chunk in chunks:
        if chunk.entity_path != want:
            continue
        batch = chunk.to_record_batch()
        if column in batch.schema.names:
            out.extend(_first(v) for v in batch.column(column).to_pylist())
    return out
