"""The ``oetdm plan`` scenario file (DESIGN §5): its JSON shape as a pydantic model.

Scenario JSON (sample frame, µm, s)::

    {"map": {"resolution_um": 5.0, "occupancy": "grid.npy" | "grid.png", "disks": [[x, y, r], ...]},
     "robots": [{"id": "r0", "start": [x, y], "goal": [x, y], "radius": 100.0}, ...],
     "speed_um_s": 65.0, "working_area": [x0, y0, x1, y1]}

:class:`ScenarioFile` checks the shape (strict types, unknown fields refused, bounds in
``Field``; its JSON Schema is ``oetdm schema scenario``) and reports every problem at once,
each with its path (``robots[1].start``); :func:`pipeline.scenario.build_scenario` then
reads the occupancy (relative to the scenario file) and checks the geometry. Both raise
:class:`~pipeline.scenario.ScenarioError`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

from oetdm.pipeline.checker import RobotTask
from oetdm.pipeline.jsonlimits import JSONDepthError, loads_limited
from oetdm.pipeline.scenario import Scenario, ScenarioError, build_scenario
from oetdm.pipeline.schema_paths import interval, loc_path, schema_at
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError
from pydantic_core import ErrorDetails, PydanticCustomError


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


def _positive_radius(disk: list[float]) -> list[float]:
    if not disk[2] > 0:
        raise PydanticCustomError("disk_radius", "must be [x, y, r] with r > 0, got {disk}", {"disk": disk})
    return disk


def _ordered(rect: list[float]) -> list[float]:
    if not (rect[2] > rect[0] and rect[3] > rect[1]):
        raise PydanticCustomError("rect_order", "must have x1 > x0 and y1 > y0, got {rect}", {"rect": rect})
    return rect


Point = Annotated[list[float], Field(min_length=2, max_length=2, description="[x, y] µm")]
Disk = Annotated[
    list[float], Field(min_length=3, max_length=3, description="[x, y, r] µm, r > 0"), AfterValidator(_positive_radius)
]
Rect = Annotated[
    list[float], Field(min_length=4, max_length=4, description="[x0, y0, x1, y1] µm"), AfterValidator(_ordered)
]


class MapSpec(_Strict):
    """The obstacles: an occupancy grid and disks rasterised into it."""

    resolution_um: float = Field(gt=0, description="side of one occupancy cell, µm")
    occupancy: str = Field(
        min_length=1, description="FILE.npy or FILE.png relative to the scenario; row = y, non-zero = blocked"
    )
    disks: list[Disk] = Field(default=[], description="disk obstacles [[x, y, r], ...] µm")


class RobotSpec(_Strict):
    """One robot's task (sample frame, µm)."""

    id: str | int | None = Field(default=None, description="default: its index in robots")
    start: Point
    goal: Point
    radius: float = Field(gt=0, description="µm")


def _distinct_ids(robots: list[RobotSpec]) -> list[RobotSpec]:
    seen: set[str] = set()
    for k, r in enumerate(robots):
        rid = _robot_id(r, k)
        if rid in seen:
            raise PydanticCustomError("duplicate_id", "robot id {rid!r} appears twice", {"rid": rid})
        seen.add(rid)
    return robots


class ScenarioFile(_Strict):
    """An oetdm plan scenario: the map, the robots, their speed (sample frame, µm, s)."""

    model_config = ConfigDict(title="oetdm plan scenario")

    map: MapSpec
    robots: Annotated[list[RobotSpec], AfterValidator(_distinct_ids)] = Field(min_length=1)
    speed_um_s: float = Field(gt=0, description="robot speed, µm/s")
    working_area: Rect | None = Field(default=None, description="default: the whole map")


def scenario_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a scenario file."""
    return ScenarioFile.model_json_schema()


def _robot_id(r: RobotSpec, k: int) -> str:
    return str(k if r.id is None else r.id)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises :class:`ScenarioError`."""
    path = Path(path)
    try:
        data = loads_limited(path.read_text())
    except JSONDepthError as exc:
        raise ScenarioError(f"scenario {path} is not a usable JSON document: {exc}") from None
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"scenario {path} is not valid JSON: {exc}") from None
    return parse_scenario(data, path.parent)


def parse_scenario(data: object, base_dir: Path) -> Scenario:
    """Validate a decoded scenario whose files are relative to ``base_dir``."""
    try:
        spec = ScenarioFile.model_validate(data)
    except ValidationError as exc:
        schema = scenario_schema()
        problems = list(dict.fromkeys(_message(schema, e) for e in exc.errors()))
        raise ScenarioError("scenario refused:\n  " + "\n  ".join(problems)) from None
    robots = tuple(
        RobotTask(_robot_id(r, k), (r.start[0], r.start[1]), (r.goal[0], r.goal[1]), r.radius)
        for k, r in enumerate(spec.robots)
    )
    area = spec.working_area
    return build_scenario(
        base_dir / spec.map.occupancy,
        spec.map.resolution_um,
        robots,
        spec.speed_um_s,
        disks=tuple((x, y, r) for x, y, r in spec.map.disks),
        working_area=None if area is None else (area[0], area[1], area[2], area[3]),
    )


# ---------------------------------------------------------------- messages
#: What each place holds, where the schema alone would say it less plainly.
_EXPECTED = {
    "": "a JSON object",
    "map": "an object with resolution_um and occupancy",
    "map.occupancy": "a file name (.npy or .png)",
    "map.disks": "a list of [x, y, r]",
    "map.disks[]": "[x, y, r] with r > 0",
    "robots": "a non-empty list",
    "robots[]": "an object with start, goal and radius",
    "robots[].id": "a string or integer",
    "robots[].start": "[x, y] in µm",
    "robots[].goal": "[x, y] in µm",
    "working_area": "[x0, y0, x1, y1] in µm",
}


def _pattern(loc: tuple[str | int, ...]) -> str:
    return "".join("[]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(loc))


def _expected(schema: Mapping[str, Any], loc: tuple[str | int, ...]) -> str:
    if _pattern(loc) in _EXPECTED:
        return _EXPECTED[_pattern(loc)]
    node = schema_at(schema, loc)
    rng = interval(node)
    if node.get("type") in ("number", "integer"):
        if rng is not None and rng.startswith("(0,"):
            return "a positive number"
        return ("an integer" if node["type"] == "integer" else "a number") + (f" in {rng}" if rng else "")
    return {"string": "a string", "boolean": "a boolean", "array": "a list"}.get(str(node.get("type")), "a value")


def _message(schema: Mapping[str, Any], err: ErrorDetails) -> str:
    loc = tuple(err["loc"])
    # a failed union reports each branch (robots[0].id.str, ...int): name the field once
    loc = tuple(p for p in loc if p not in ("str", "int"))
    where, kind, value = loc_path(loc) or "scenario", err["type"], err.get("input")
    if kind == "extra_forbidden":
        known = ", ".join(schema_at(schema, loc[:-1]).get("properties", {}))
        return f"{loc_path(loc[:-1]) or 'scenario'}: unknown field {loc[-1]!r} (expected: {known})"
    if kind == "missing":
        return f"{where} is required ({_expected(schema, loc)})"
    if kind in ("disk_radius", "rect_order"):
        return f"{where} {err['msg']}"
    if kind == "duplicate_id":
        return str(err["msg"])
    if kind == "finite_number":
        return f"{where} must be a finite number, got {value!r}"
    shown = repr(value)
    return f"{where} must be {_expected(schema, loc)}, got {shown if len(shown) <= 60 else shown[:57] + '...'}"
