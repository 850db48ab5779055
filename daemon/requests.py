"""Validation of command payloads: raw bytes -> one small frozen dataclass per verb.

:func:`parse_command` checks size, JSON, object-ness, the verb, unknown fields, types and
ranges, and raises :class:`RequestError` with a message naming the field, what was
expected and what was got. Parsing never touches the rig: state permissions are checked
afterwards by :meth:`daemon.state.StateMachine.check_command`.

Units: positions in µm (sample frame), speeds in µm/s, rates in Hz.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from oetdm.pipeline.jsonlimits import JSONDepthError, loads_limited

MAX_PAYLOAD_BYTES = 64 * 1024
#: No command nests deeper than 4 levels.
MAX_JSON_DEPTH = 16


class RequestError(ValueError):
    """A malformed command; the message says what is wrong."""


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


# ---------------------------------------------------------------- field checks
def _reject_constant(name: str) -> float:
    raise RequestError(f"payload: {name} is not valid JSON (numbers must be finite)")


def _show(value: Any, width: int = 40) -> str:
    """A short repr for error messages."""
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _typename(value: Any) -> str:
    return (
        "null"
        if value is None
        else {dict: "object", list: "array", str: "string", bool: "boolean"}.get(type(value), type(value).__name__)
    )


def _int_value(value: Any, where: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RequestError(f"{where}: expected an integer in [{low}, {high}], got {_typename(value)} {_show(value)}")
    if not low <= value <= high:
        raise RequestError(f"{where}: expected an integer in [{low}, {high}], got {_show(value)}")
    return value


def _int(data: Mapping, key: str, low: int, high: int) -> int | None:
    value = data.get(key)
    return None if value is None else _int_value(value, key, low, high)


def _number(value: Any, where: str, low: float | None = None, high: float | None = None) -> float:
    rng = f" in [{low}, {high}]" if low is not None and high is not None else ""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RequestError(f"{where}: expected a number{rng}, got {_typename(value)} {_show(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise RequestError(f"{where}: expected a finite number, got {value!r}")
    if (low is not None and v < low) or (high is not None and v > high):
        raise RequestError(f"{where}: expected a number{rng}, got {v:g}")
    return v


def _speed(data: Mapping, limits: Limits) -> float | None:
    if data.get("speed_um_s") is None:
        return None
    v = _number(data["speed_um_s"], "speed_um_s", 0.0, limits.max_speed_um_s)
    if v <= 0:
        raise RequestError(f"speed_um_s: expected a number in (0, {limits.max_speed_um_s}], got {v:g}")
    return v


def _point(value: Any, where: str, limits: Limits) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise RequestError(f"{where}: expected [x, y] in µm, got {_typename(value)} {_show(value)}")
    x = _number(value[0], f"{where}[0]")
    y = _number(value[1], f"{where}[1]")
    if limits.area_um is not None:
        x0, y0, x1, y1 = limits.area_um
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise RequestError(f"{where}: expected a point inside {list(limits.area_um)} µm, got [{x:g}, {y:g}]")
    return (x, y)


def _text(value: str, where: str) -> str:
    """``value`` if it is valid Unicode text: JSON's ``\\ud800`` escapes decode to lone
    surrogates, which no file, log or recording can hold (the reason went missing)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise RequestError(
            f"{where}: expected valid Unicode text, got a lone surrogate (an unpaired \\ud800-\\udfff escape)"
        ) from None
    return value


def _only_fields(verb: str, data: Mapping, allowed: tuple[str, ...]) -> None:
    extra = sorted(set(data) - set(allowed))
    if extra:
        expected = ", ".join(allowed) if allowed else "no fields"
        raise RequestError(f"{verb}: unknown field {extra[0]!r} (expected: {expected})")


# ---------------------------------------------------------------- requests
@dataclass(frozen=True)
class Request:
    """Base of all requests. ``mutating`` is False for read-only forms."""

    verb: ClassVar[str] = ""
    fields: ClassVar[tuple[str, ...]] = ()

    @property
    def mutating(self) -> bool:
        return True

    @classmethod
    def parse(cls, data: Mapping[str, Any], limits: Limits = Limits()) -> Request:
        _only_fields(cls.verb, data, cls.fields)
        return cls()


@dataclass(frozen=True)
class SwapRequest(Request):
    """Start the microsphere swap demo run."""

    verb: ClassVar[str] = "swap"
    fields: ClassVar[tuple[str, ...]] = ("robots", "seed", "speed_um_s")
    robots: int | None = None
    seed: int | None = None
    speed_um_s: float | None = None

    @classmethod
    def parse(cls, data: Mapping[str, Any], limits: Limits = Limits()) -> SwapRequest:
        _only_fields(cls.verb, data, cls.fields)
        return cls(
            robots=_int(data, "robots", 1, limits.max_robots),
            seed=_int(data, "seed", 0, 2**32 - 1),
            speed_um_s=_speed(data, limits),
        )


@dataclass(frozen=True)
class HarvestRequest(Request):
    """Harvest targets to depots: ``depots`` [[x, y], ...] µm; which targets, either
    ``targets`` (ids as the run's own detection numbers them) or ``near`` [[x, y], ...] µm
    (the target nearest each point, sample frame, as ``detect`` gives them under
    ``sample``); neither: every target in view."""

    verb: ClassVar[str] = "harvest"
    fields: ClassVar[tuple[str, ...]] = ("depots", "targets", "near", "speed_um_s")
    depots: tuple[tuple[float, float], ...] = ()
    targets: tuple[int, ...] | None = None
    near: tuple[tuple[float, float], ...] | None = None
    speed_um_s: float | None = None

    @classmethod
    def parse(cls, data: Mapping[str, Any], limits: Limits = Limits()) -> HarvestRequest:
        _only_fields(cls.verb, data, cls.fields)
        depots = data.get("depots")
        if not isinstance(depots, list) or not depots:
            raise RequestError(
                f"depots: expected a non-empty array of [x, y] µm, got "
                f"{_typename(depots)}" + (" (empty)" if depots == [] else "")
            )
        if len(depots) > limits.max_depots:
            raise RequestError(f"depots: expected at most {limits.max_depots}, got {len(depots)}")
        points = tuple(_point(p, f"depots[{i}]", limits) for i, p in enumerate(depots))
        if data.get("targets") is not None and data.get("near") is not None:
            raise RequestError(
                "targets and near: give one of them (ids, or points to pick the nearest target at), not both"
            )
        return cls(
            depots=points,
            targets=_target_ids(data.get("targets"), limits),
            near=_near_points(data.get("near"), limits),
            speed_um_s=_speed(data, limits),
        )


def _target_ids(targets: Any, limits: Limits) -> tuple[int, ...] | None:
    if targets is None:
        return None
    if not isinstance(targets, list):
        raise RequestError(f"targets: expected an array of target ids, got {_typename(targets)}")
    if len(targets) > limits.max_targets:
        raise RequestError(f"targets: expected at most {limits.max_targets} ids, got {len(targets)}")
    ids = tuple(_int_value(t, f"targets[{i}]", 0, 2**31 - 1) for i, t in enumerate(targets))
    if len(set(ids)) != len(ids):
        raise RequestError("targets: expected distinct ids, got duplicates")
    return ids


def _near_points(near: Any, limits: Limits) -> tuple[tuple[float, float], ...] | None:
    if near is None:
        return None
    if not isinstance(near, list) or not near:
        raise RequestError(
            f"near: expected a non-empty array of [x, y] µm, got {_typename(near)}" + (" (empty)" if near == [] else "")
        )
    if len(near) > limits.max_targets:
        raise RequestError(f"near: expected at most {limits.max_targets} points, got {len(near)}")
    return tuple(_point(p, f"near[{i}]", limits) for i, p in enumerate(near))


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
    fields: ClassVar[tuple[str, ...]] = ("reason",)
    reason: str = ""

    @classmethod
    def parse(cls, data: Mapping[str, Any], limits: Limits = Limits()) -> AbortRequest:
        _only_fields(cls.verb, data, cls.fields)
        reason = data.get("reason", "")
        if not isinstance(reason, str) or len(reason) > 200:
            raise RequestError(f"reason: expected a string of at most 200 characters, got {_typename(reason)}")
        return cls(reason=_text(reason, "reason"))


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
    fields: ClassVar[tuple[str, ...]] = ("set",)
    set: Mapping[str, float | bool] = field(default_factory=dict)

    @property
    def mutating(self) -> bool:
        return bool(self.set)

    @classmethod
    def parse(
        cls, data: Mapping[str, Any], limits: Limits = Limits(), keys: Mapping[str, ConfigKey] | None = None
    ) -> ConfigRequest:
        _only_fields(cls.verb, data, cls.fields)
        changes = data.get("set", {})
        if not isinstance(changes, dict):
            raise RequestError(f"set: expected an object of key: value, got {_typename(changes)}")
        keys = keys if keys is not None else default_config_keys(limits)
        out: dict[str, float | bool] = {}
        for name, value in changes.items():
            spec = keys.get(name)
            if spec is None:
                raise RequestError(f"set: unknown key {name!r} (expected: {', '.join(sorted(keys))})")
            if spec.type is bool:
                if not isinstance(value, bool):
                    raise RequestError(f"set.{name}: expected a boolean, got {_typename(value)}")
                out[name] = value
            else:
                out[name] = _number(value, f"set.{name}", spec.low, spec.high)
        return cls(set=out)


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


def parse_command(
    verb: str,
    payload: bytes | str | None,
    limits: Limits = Limits(),
    config_keys: Mapping[str, ConfigKey] | None = None,
) -> Request:
    """Validate one command; raises :class:`RequestError`."""
    cls = REQUEST_TYPES.get(verb)
    if cls is None:
        raise RequestError(f"verb: unknown command {verb[:40]!r} (expected: {', '.join(VERBS)})")
    data = decode_payload(payload, limits)
    if cls is ConfigRequest:
        return ConfigRequest.parse(data, limits, config_keys)
    return cls.parse(data, limits)
