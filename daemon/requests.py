"""Validation of command payloads: raw bytes -> one small frozen dataclass per verb.

Each verb's payload is a pydantic model (:func:`payload_models`): strict types (no ``"3"``
for 3, no ``true`` for 1), unknown fields refused, bounds in ``Field`` taken from the rig's
:class:`Limits`. :func:`parse_command` checks size and JSON first, then the model, and
raises :class:`RequestError` listing every problem at once, each naming its field, what was
expected and what was got. :func:`command_schemas` gives the JSON Schema of each verb's
payload (``oetdm schema commands``). Parsing never touches the rig: state permissions are
checked afterwards by :meth:`daemon.state.StateMachine.check_command`.

Units: positions in µm (sample frame), speeds in µm/s, rates in Hz.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar

from oetdm.pipeline.jsonlimits import JSONDepthError, loads_limited
from oetdm.pipeline.schema_paths import interval, loc_path, schema_at
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator
from pydantic_core import ErrorDetails, PydanticCustomError

MAX_PAYLOAD_BYTES = 64 * 1024
#: No command nests deeper than 4 levels.
MAX_JSON_DEPTH = 16
MAX_SEED = 2**32 - 1
MAX_TARGET_ID = 2**31 - 1
MAX_REASON_CHARS = 200
#: the most targets one robot's chamber holds (DESIGN §3: Q = 8 microspheres)
MAX_CAPACITY = 8


class RequestError(ValueError):
    """A malformed command; ``problems`` lists each thing wrong, naming its field."""

    def __init__(self, problems: str | list[str]):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("; ".join(self.problems))


@dataclass(frozen=True)
class Limits:
    """Bounds the validation enforces (from the rig config)."""

    max_speed_um_s: float = 100.0
    max_robots: int = 16
    max_depots: int = 64
    max_targets: int = 10_000
    #: ``(x0, y0, x1, y1)`` µm every depot must lie in; None: only finite coordinates.
    area_um: tuple[float, float, float, float] | None = None
    max_payload_bytes: int = MAX_PAYLOAD_BYTES


@dataclass(frozen=True)
class ConfigKey:
    """A run-time settable config key: its type and inclusive range."""

    type: type
    low: float | None = None
    high: float | None = None
    doc: str = ""


def default_config_keys(limits: Limits) -> dict[str, ConfigKey]:
    """The whitelist of keys ``config`` may set."""
    return {
        "speed_um_s": ConfigKey(float, 1.0, limits.max_speed_um_s, "pattern speed, µm/s"),
        "preview_hz": ConfigKey(float, 0.0, 30.0, "preview frame rate on the bus, Hz"),
        "record_full_frame_s": ConfigKey(float, 0.0, 3600.0, "period of full frames in the recording, s (0: never)"),
        "closed_loop": ConfigKey(bool, doc="correct patterns from tracking"),
        "hold_annuli": ConfigKey(bool, doc="annuli hold targets in collect/release"),
        "annulus_radius_um": ConfigKey(float, 5.0, 100.0, "annulus inner radius, µm"),
    }


# ---------------------------------------------------------------- requests (what handlers get)
@dataclass(frozen=True)
class Request:
    """Base of all requests. ``mutating`` is False for read-only forms."""

    verb: ClassVar[str] = ""

    @property
    def mutating(self) -> bool:
        return True


@dataclass(frozen=True)
class SwapRequest(Request):
    """Start the microsphere swap demo run."""

    verb: ClassVar[str] = "swap"
    robots: int | None = None
    seed: int | None = None
    speed_um_s: float | None = None


@dataclass(frozen=True)
class HarvestRequest(Request):
    """Harvest targets to depots: ``depots`` [[x, y], ...] µm; which targets, either
    ``targets`` (ids as the run's own detection numbers them) or ``near`` [[x, y], ...] µm
    (the target nearest each point, sample frame, as ``detect`` gives them under
    ``sample``); neither: every target in view."""

    verb: ClassVar[str] = "harvest"
    depots: tuple[tuple[float, float], ...] = ()
    targets: tuple[int, ...] | None = None
    near: tuple[tuple[float, float], ...] | None = None
    speed_um_s: float | None = None
    #: targets one robot collects per trip (1-8); None: the rig config's ``[harvest] capacity``
    capacity: int | None = None


@dataclass(frozen=True)
class DetectRequest(Request):
    verb: ClassVar[str] = "detect"


@dataclass(frozen=True)
class CalibrateRequest(Request):
    verb: ClassVar[str] = "calibrate"


@dataclass(frozen=True)
class PauseRequest(Request):
    verb: ClassVar[str] = "pause"


@dataclass(frozen=True)
class ResumeRequest(Request):
    verb: ClassVar[str] = "resume"


@dataclass(frozen=True)
class AbortRequest(Request):
    verb: ClassVar[str] = "abort"
    reason: str = ""


@dataclass(frozen=True)
class StatusRequest(Request):
    verb: ClassVar[str] = "status"

    @property
    def mutating(self) -> bool:
        return False


@dataclass(frozen=True)
class ConfigRequest(Request):
    """``{}`` gets the config; ``{"set": {key: value}}`` sets whitelisted keys."""

    verb: ClassVar[str] = "config"
    set: Mapping[str, float | bool] = field(default_factory=dict)

    @property
    def mutating(self) -> bool:
        return bool(self.set)


REQUEST_TYPES: Mapping[str, type[Request]] = {
    r.verb: r
    for r in (
        SwapRequest,
        HarvestRequest,
        DetectRequest,
        CalibrateRequest,
        PauseRequest,
        ResumeRequest,
        AbortRequest,
        StatusRequest,
        ConfigRequest,
    )
}
VERBS = tuple(REQUEST_TYPES)


# ---------------------------------------------------------------- payload models (the wire format)
class Payload(BaseModel):
    """Base of the payload models: strict JSON types, no unknown fields, finite numbers."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)


def _inside(area: tuple[float, float, float, float] | None, point: list[float]) -> list[float]:
    if area is not None:
        x0, y0, x1, y1 = area
        if not (x0 <= point[0] <= x1 and y0 <= point[1] <= y1):
            raise PydanticCustomError(
                "outside_area",
                "expected a point inside {area} µm, got [{x:g}, {y:g}]",
                {"area": str(list(area)), "x": point[0], "y": point[1]},
            )
    return point


def _distinct(ids: list[int] | None) -> list[int] | None:
    if ids is not None and len(set(ids)) != len(ids):
        raise PydanticCustomError("distinct", "expected distinct ids, got duplicates")
    return ids


class _OneSelection(Payload):
    @model_validator(mode="after")
    def _one_of_targets_and_near(self) -> _OneSelection:
        if getattr(self, "targets", None) is not None and getattr(self, "near", None) is not None:
            raise PydanticCustomError(
                "targets_and_near",
                "targets and near: give one of them (ids, or points to pick the nearest target at), not both",
            )
        return self


def _set_model(keys: Mapping[str, ConfigKey]) -> type[Payload]:
    fields: dict[str, Any] = {}
    for name, spec in keys.items():
        if spec.type is bool:
            fields[name] = (bool | None, Field(None, description=spec.doc))
        else:
            fields[name] = (float | None, Field(None, ge=spec.low, le=spec.high, description=spec.doc))
    return create_model("ConfigSet", __base__=Payload, __doc__="Run-time settable keys.", **fields)


@functools.cache
def payload_models(limits: Limits = Limits()) -> Mapping[str, type[Payload]]:
    """One model per verb, its bounds from ``limits`` (cached per ``limits``)."""
    return _payload_models(limits, default_config_keys(limits))


def _payload_models(limits: Limits, keys: Mapping[str, ConfigKey]) -> dict[str, type[Payload]]:
    point = Annotated[
        list[float], Field(min_length=2, max_length=2), AfterValidator(functools.partial(_inside, limits.area_um))
    ]
    where = f" inside {list(limits.area_um)}" if limits.area_um is not None else ""

    def speed() -> Any:
        return Field(None, gt=0, le=limits.max_speed_um_s, description="pattern speed, µm/s (default: the rig's)")

    settable = _set_model(keys)

    def plain(verb: str, doc: str) -> type[Payload]:
        return create_model(verb.capitalize(), __base__=Payload, __doc__=doc)

    return {
        "swap": create_model(
            "Swap",
            __base__=Payload,
            __doc__="Start the microsphere swap demo run.",
            robots=(int | None, Field(None, ge=1, le=limits.max_robots, description="robots to use")),
            seed=(int | None, Field(None, ge=0, le=MAX_SEED, description="seed of the simulated layout")),
            speed_um_s=(float | None, speed()),
        ),
        "harvest": create_model(
            "Harvest",
            __base__=_OneSelection,
            __doc__="Harvest targets to depots: which targets, either `targets` or `near` (not both); "
            "neither: every target in view.",
            depots=(
                list[point],
                Field(min_length=1, max_length=limits.max_depots, description=f"depots [[x, y], ...] µm{where}"),
            ),
            targets=(
                Annotated[list[Annotated[int, Field(ge=0, le=MAX_TARGET_ID)]] | None, AfterValidator(_distinct)],
                Field(
                    None,
                    max_length=limits.max_targets,
                    description="target ids, as the run's own detection numbers them",
                ),
            ),
            near=(
                list[point] | None,
                Field(
                    None,
                    min_length=1,
                    max_length=limits.max_targets,
                    description=f"points [[x, y], ...] µm{where}: the target nearest each is harvested",
                ),
            ),
            speed_um_s=(float | None, speed()),
            capacity=(
                int | None,
                Field(
                    None,
                    ge=1,
                    le=MAX_CAPACITY,
                    description="targets one robot collects in a trip, carried to the depot together "
                    "(default: the rig config's [harvest] capacity)",
                ),
            ),
        ),
        "detect": plain("detect", "Detect robots, targets and debris in the current frame."),
        "calibrate": plain("calibrate", "Calibrate the camera to projector mapping."),
        "pause": plain("pause", "Pause the run (every trap stays where it is)."),
        "resume": plain("resume", "Resume a paused run."),
        "abort": create_model(
            "Abort",
            __base__=Payload,
            __doc__="Abort the run into a safe hold.",
            reason=(
                str,
                Field("", max_length=MAX_REASON_CHARS, description="why, for the run's record"),
            ),
        ),
        "status": plain("status", "The rig's state (read-only)."),
        "config": create_model(
            "Config",
            __base__=Payload,
            __doc__='`{}` gets the config; `{"set": {key: value}}` sets whitelisted keys.',
            set=(settable, Field(default_factory=settable, description="keys to set")),
        ),
    }


def command_schemas(limits: Limits = Limits()) -> dict[str, dict[str, Any]]:
    """The JSON Schema (draft 2020-12) of each verb's payload."""
    return {verb: model.model_json_schema() for verb, model in payload_models(limits).items()}


# ---------------------------------------------------------------- messages
#: What is expected where the schema alone would say it less plainly.
_EXPECTED = {
    "depots": "a non-empty array of [x, y] µm",
    "near": "a non-empty array of [x, y] µm",
    "depots[]": "[x, y] in µm",
    "near[]": "[x, y] in µm",
    "targets": "an array of target ids",
    "set": "an object of key: value",
}


def _typename(value: Any) -> str:
    return (
        "null"
        if value is None
        else {dict: "object", list: "array", str: "string", bool: "boolean"}.get(type(value), type(value).__name__)
    )


def _show(value: Any, width: int = 40) -> str:
    """A short repr for error messages."""
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _expected(schema: Mapping[str, Any], loc: tuple[str | int, ...]) -> str:
    pattern = "".join("[]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(loc))
    if pattern in _EXPECTED:
        return _EXPECTED[pattern]
    node = schema_at(schema, loc)
    kind = node.get("type")
    rng = interval(node)
    if kind == "integer":
        return "an integer" + (f" in {rng}" if rng else "")
    if kind == "number":
        return "a number" + (f" in {rng}" if rng else "")
    if kind == "boolean":
        return "a boolean"
    if kind == "string":
        return "a string" + (f" of at most {node['maxLength']} characters" if "maxLength" in node else "")
    if kind == "object":
        return "a JSON object"
    return "a value"


def _message(verb: str, schema: Mapping[str, Any], err: ErrorDetails) -> str:
    loc = tuple(err["loc"])
    where, kind, value = loc_path(loc), err["type"], err.get("input")
    if kind == "extra_forbidden":
        parent = schema_at(schema, loc[:-1])
        known = ", ".join(parent.get("properties", {})) or "no fields"
        if len(loc) == 1:
            return f"{verb}: unknown field {_show(loc[-1])} (expected: {known})"
        return f"{loc_path(loc[:-1])}: unknown key {_show(loc[-1])} (expected: {known})"
    if not loc:
        return str(err["msg"])
    expected = _expected(schema, loc)
    if kind == "missing":
        return f"{where}: expected {expected}, got null (missing)"
    if kind == "string_unicode":  # JSON's \ud800 escapes decode to lone surrogates, which no file or log can hold
        return f"{where}: expected valid Unicode text, got a lone surrogate (an unpaired \\ud800-\\udfff escape)"
    if kind == "finite_number":
        return f"{where}: expected a finite number, got {value!r}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        return f"{where}: expected {expected}, got {value:g}"
    if kind in ("too_short", "too_long") and isinstance(value, list):
        if expected.startswith("[x, y]") or not value:
            return f"{where}: expected {expected}, got array " + (_show(value) if value else "(empty)")
        limit = err.get("ctx", {}).get("max_length", "?")
        return f"{where}: expected at most {limit} items, got {len(value)}"
    if kind in ("string_too_short", "string_too_long") and isinstance(value, str):
        return f"{where}: expected {expected}, got {len(value)} characters"
    if kind.endswith("_type") or kind in ("literal_error",):
        return f"{where}: expected {expected}, got {_typename(value)} {_show(value)}".rstrip()
    return f"{where}: {err['msg']}"


# ---------------------------------------------------------------- parsing
def _reject_constant(name: str) -> float:
    raise RequestError(f"payload: {name} is not valid JSON (numbers must be finite)")


def decode_payload(payload: bytes | str | None, limits: Limits = Limits()) -> dict[str, Any]:
    """Bytes -> JSON object; empty or missing payload is ``{}``."""
    if payload is None:
        return {}
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > limits.max_payload_bytes:
        raise RequestError(f"payload: expected at most {limits.max_payload_bytes} bytes, got {len(raw)}")
    if not raw.strip():
        return {}
    try:
        data = loads_limited(raw, MAX_JSON_DEPTH, parse_constant=_reject_constant)
    except JSONDepthError as exc:
        raise RequestError(f"payload: expected a JSON object, got too deeply nested JSON ({exc})") from None
    except RequestError:
        raise
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, huge integers
        raise RequestError(f"payload: expected a JSON object, got invalid JSON ({exc})") from None
    except RecursionError:
        raise RequestError("payload: expected a JSON object, got too deeply nested JSON") from None
    if not isinstance(data, dict):
        raise RequestError(f"payload: expected a JSON object, got {_typename(data)}")
    return data


def _points(points: list[list[float]] | None) -> tuple[tuple[float, float], ...] | None:
    return None if points is None else tuple((float(x), float(y)) for x, y in points)


def _request(verb: str, values: Mapping[str, Any]) -> Request:
    """The handler's record from a validated payload."""
    if verb == "swap":
        return SwapRequest(**values)
    if verb == "harvest":
        targets = values["targets"]
        return HarvestRequest(
            depots=_points(values["depots"]) or (),
            targets=None if targets is None else tuple(targets),
            near=_points(values["near"]),
            speed_um_s=values["speed_um_s"],
            capacity=values["capacity"],
        )
    if verb == "config":
        return ConfigRequest(set=values["set"].model_dump(exclude_none=True))
    return REQUEST_TYPES[verb](**values)


def parse_command(
    verb: str,
    payload: bytes | str | None,
    limits: Limits = Limits(),
    config_keys: Mapping[str, ConfigKey] | None = None,
) -> Request:
    """Validate one command; raises :class:`RequestError` naming every problem."""
    if verb not in REQUEST_TYPES:
        raise RequestError(f"verb: unknown command {verb[:40]!r} (expected: {', '.join(VERBS)})")
    data = decode_payload(payload, limits)
    models = payload_models(limits) if config_keys is None else _payload_models(limits, config_keys)
    model = models[verb]
    try:
        values = model.model_validate(data)
    except ValidationError as exc:
        schema = model.model_json_schema()
        raise RequestError(list(dict.fromkeys(_message(verb, schema, e) for e in exc.errors()))) from None
    return _request(verb, {name: getattr(values, name) for name in type(values).model_fields})
