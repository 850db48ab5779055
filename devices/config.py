"""The rig configuration: a TOML file naming each device and its settings, validated.

Sections ``[rig]``, ``[camera]``, ``[projector]``, ``[stage]`` and (optional) ``[field]``;
each key is a field of the driver's settings dataclass (:class:`MMCameraSettings`,
:class:`ProjectorSettings`, :class:`ProScanSettings`, :class:`U2761ASettings`). Unknown
keys, wrong types and out-of-range values are all reported at once, each naming its
``section.key``. ``[rig] sim = true`` (or ``load_rig_config(path, sim=True)``, the
``--sim`` flag) swaps every device for its simulated twin.

Checked as well: the rig name (one Zenoh key chunk: letters, digits, ``_ . -``), the seed
range, orderings (``stage.travel_um`` as x0 < x1, y0 < y1). :func:`reference_problems`
checks what the config names on this machine (the camera's ``.cfg``, the Micro-Manager
folder, the stage's serial port) without opening anything; ``oetdm run`` calls it before
any device is opened.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from oetdm.devices.camera.mm_camera import MMCameraSettings
from oetdm.devices.field.u2761a import U2761ASettings
from oetdm.devices.projector.window import ProjectorSettings
from oetdm.devices.stage.proscan import ProScanSettings

SIM_STAGE_URL = "sim://proscan"
#: Seconds a simulated camera call may take (the twin renders on the CPU), unless set.
SIM_CAMERA_CALL_TIMEOUT_S = 10.0
#: A rig name is one plain key chunk of ``oetdm/{rig}`` (and a file-name-safe word).
RIG_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")


class RigConfigError(ValueError):
    """A rig configuration that cannot be used; ``problems`` lists each, naming its key."""

    def __init__(self, source: str, problems: list[str]):
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(problems))


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    lo_open: bool = False

    def __contains__(self, v: float) -> bool:
        return (self.lo < v if self.lo_open else self.lo <= v) and v <= self.hi

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:.10g}, {self.hi:.10g}]"


POSITIVE = Range(0, math.inf, lo_open=True)

#: Allowed values, by ``section.key`` (tuples apply to every element).
RANGES: dict[str, Range | tuple[Any, ...]] = {
    "rig.gl": ("auto", "egl", "display", "none"),
    "rig.stage_transport": ("pty", "tcp"),
    "rig.seed": Range(0, 2**32 - 1),
    "camera.exposure_ms": Range(0, 10_000, lo_open=True),
    "camera.binning": Range(1, 16),
    "camera.call_timeout_s": Range(0, 60, lo_open=True),
    "camera.frame_timeout_s": Range(0, 60, lo_open=True),
    "camera.buffer_mb": Range(16, 65_536),
    "camera.max_frame_pixels": Range(1, 2**31 - 1),
    "projector.pattern_shape": Range(1, 8192),
    "projector.window_size": Range(1, 16_384),
    "projector.screen": Range(0, 16),
    "projector.rate_hz": Range(0, 1000),
    "projector.reopen_interval_s": Range(0, 60, lo_open=True),
    "projector.open_timeout_s": Range(0, 120, lo_open=True),
    "projector.realtime_priority": Range(0, 99),
    "stage.baud": (9600, 19200, 38400, 57600, 115200),
    "stage.steps_per_um": Range(0, 1000, lo_open=True),
    "stage.full_speed_um_s": Range(0, 1e6, lo_open=True),
    "stage.full_accel_um_s2": Range(0, 1e8, lo_open=True),
    "stage.speed_percent": Range(1, 100),
    "stage.accel_percent": Range(1, 100),
    "stage.travel_um": Range(-1e6, 1e6),
    "stage.reply_timeout_s": Range(0, 60, lo_open=True),
    "stage.move_timeout_factor": Range(1, 10),
    "stage.move_timeout_margin_s": Range(0, 60),
    "field.timeout_ms": Range(1, 60_000),
    "field.frequency_hz": Range(0, 20e6, lo_open=True),
    "field.amplitude_vpp": Range(0, 100, lo_open=True),
    "field.max_amplitude_vpp": Range(0, 100, lo_open=True),
    "field.max_frequency_hz": Range(0, 20e6, lo_open=True),
}


@dataclass(frozen=True)
class RigSettings:
    """``[rig]``: its name, sim mode, the simulated world's seed, the GL choice for the
    simulated projector (``auto``: EGL if it works, else ``$DISPLAY``, else direct
    hand-over) and the simulated stage's link."""

    name: str = "rig0"
    sim: bool = False
    seed: int = 0
    gl: str = "auto"
    stage_transport: str = "pty"


@dataclass(frozen=True)
class RigConfig:
    rig: RigSettings
    camera: MMCameraSettings
    projector: ProjectorSettings
    stage: ProScanSettings
    field: U2761ASettings | None = None  # None: no [field] section, or enabled = false
    source: str = "<config>"

    @property
    def sim(self) -> bool:
        return self.rig.sim


SECTIONS: dict[str, type] = {
    "rig": RigSettings,
    "camera": MMCameraSettings,
    "projector": ProjectorSettings,
    "stage": ProScanSettings,
    "field": U2761ASettings,
}


def load_rig_config(path: str | Path, sim: bool | None = None) -> RigConfig:
    """Read and validate a rig TOML file; ``sim`` overrides ``[rig] sim``."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise RigConfigError(str(p), ["file not found"]) from None
    except tomllib.TOMLDecodeError as e:
        raise RigConfigError(str(p), [f"not valid TOML: {e}"]) from None
    cfg = parse_rig_config(data, source=str(p), sim=sim)
    return _resolve_paths(cfg, p.parent)


def parse_rig_config(data: dict[str, Any], source: str = "<config>", sim: bool | None = None) -> RigConfig:
    problems: list[str] = []
    for name in data:
        if name not in SECTIONS:
            problems.append(f"unknown section [{name}] (known: {', '.join(SECTIONS)})")
    rig_table = dict(data.get("rig", {})) if isinstance(data.get("rig", {}), dict) else data["rig"]
    if sim is not None and isinstance(rig_table, dict):
        rig_table["sim"] = sim
    rig = _build(RigSettings, "rig", rig_table, problems)
    # sim as written, even when another [rig] key is wrong (no false "required" errors)
    is_sim = isinstance(rig_table, dict) and rig_table.get("sim") is True
    stage_table = dict(data.get("stage", {}))
    if "url" not in stage_table:
        if is_sim:
            stage_table["url"] = SIM_STAGE_URL
        else:
            problems.append("stage.url is required (the ProScan's serial port, e.g. /dev/ttyUSB0)")
            stage_table["url"] = SIM_STAGE_URL
    camera_table = dict(data.get("camera", {}))
    if not is_sim and "config_file" not in camera_table:
        problems.append("camera.config_file is required (the rig's Micro-Manager .cfg)")
    if is_sim:
        # the twin renders each 2048² frame on the CPU it shares with the daemon: on a busy
        # 2-core machine a snap took over 2 s, and a slow frame is not an unplugged camera
        camera_table.setdefault("call_timeout_s", SIM_CAMERA_CALL_TIMEOUT_S)
    field_table = dict(data.get("field", {}))
    field_enabled = field_table.pop("enabled", "field" in data)
    if not isinstance(field_enabled, bool):
        problems.append(f"field.enabled must be a boolean, got {type(field_enabled).__name__}")
    built = {
        "camera": _build(MMCameraSettings, "camera", camera_table, problems),
        "projector": _build(ProjectorSettings, "projector", dict(data.get("projector", {})), problems),
        "stage": _build(ProScanSettings, "stage", stage_table, problems),
        "field": _build(U2761ASettings, "field", field_table, problems) if field_enabled is True else None,
    }
    problems += _order_problems(rig, built["stage"])
    if problems:
        raise RigConfigError(source, problems)
    return RigConfig(rig=rig, source=source, **built)


def _order_problems(rig: RigSettings | None, stage: ProScanSettings | None) -> list[str]:
    """Checks that involve more than one value, or a pattern: the name, orderings."""
    problems = []
    if rig is not None and not RIG_NAME.fullmatch(rig.name):
        problems.append(
            f"rig.name = {rig.name[:80]!r} must be 1-64 letters, digits, '_', '.' or '-' "
            f"(it is a chunk of the Zenoh key oetdm/{{rig}}), not starting with '.' or '-'"
        )
    if stage is not None:
        x0, y0, x1, y1 = stage.travel_um
        if not (x0 < x1 and y0 < y1):
            problems.append(
                f"stage.travel_um = {list(stage.travel_um)} must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1"
            )
    return problems


def reference_problems(cfg: RigConfig) -> list[str]:
    """What the config names on this machine that is not there (nothing is opened): the
    camera's Micro-Manager ``.cfg`` and folder, the stage's serial port. The simulated rig
    names nothing."""
    if cfg.sim:
        return []
    problems = []
    cf, mm = cfg.camera.config_file, cfg.camera.mm_path
    if cf is not None and not Path(cf).is_file():
        problems.append(f"camera.config_file = {cf!r}: no such file")
    elif cf is not None and not os.access(cf, os.R_OK):
        problems.append(f"camera.config_file = {cf!r}: not readable by this user")
    if mm is not None and not Path(mm).is_dir():
        problems.append(f"camera.mm_path = {mm!r}: no such folder")
    url = cfg.stage.url
    if url.startswith("sim://"):
        problems.append(f"stage.url = {url!r} is the simulated stage: use --sim, or name the ProScan's serial port")
    elif "://" not in url and not Path(url).exists():
        problems.append(
            f"stage.url = {url!r}: no such serial port (is the ProScan plugged in? see deploy/99-oetdm-stage.rules)"
        )
    return problems


def check_references(cfg: RigConfig) -> RigConfig:
    """Raise :class:`RigConfigError` listing :func:`reference_problems`; else ``cfg``."""
    problems = reference_problems(cfg)
    if problems:
        raise RigConfigError(cfg.source, problems)
    return cfg


# ------------------------------------------------------------------ checking
def _build(cls: type, section: str, table: Any, problems: list[str]) -> Any:
    if not isinstance(table, dict):
        problems.append(f"[{section}] must be a table")
        return None
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    n_before = len(problems)
    for key, raw in table.items():
        if key not in fields:
            problems.append(f"unknown key {section}.{key} (known: {', '.join(fields)})")
            continue
        try:
            values[key] = _coerce(raw, hints[key], f"{section}.{key}")
            _check_range(values[key], f"{section}.{key}")
        except ValueError as e:
            problems.append(str(e))
    if len(problems) > n_before:
        return None
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        problems.append(f"[{section}] {e}")
        return None


def _coerce(v: Any, hint: Any, key: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        errors = []
        for a in options:
            try:
                return _coerce(v, a, key)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0])
    if origin is tuple:
        if not isinstance(v, list):
            raise ValueError(f"{key} must be a list, got {_type_name(v)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(x, args[0], key) for x in v)
        if len(v) != len(args):
            raise ValueError(f"{key} must have {len(args)} elements, got {len(v)}")
        return tuple(_coerce(x, a, key) for x, a in zip(v, args))
    if hint is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{key} must be a boolean (true/false), got {_type_name(v)}")
        return v
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{key} must be an integer, got {_type_name(v)}")
        return v
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{key} must be a number, got {_type_name(v)}")
        return float(v)
    if hint is str:
        if not isinstance(v, str):
            raise ValueError(f"{key} must be a string, got {_type_name(v)}")
        return v
    raise ValueError(f"{key}: unsupported setting type {hint}")


def _check_range(v: Any, key: str) -> None:
    rule = RANGES.get(key)
    if rule is None:
        return
    for x in v if isinstance(v, tuple) else (v,):
        if isinstance(rule, Range):
            if not (isinstance(x, (int, float)) and x in rule):
                raise ValueError(f"{key} = {x!r} is out of range {rule}")
        elif x not in rule:
            raise ValueError(f"{key} = {x!r} is not one of {', '.join(map(repr, rule))}")


def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "list", dict: "table"}.get(
        type(v), type(v).__name__
    )


def _resolve_paths(cfg: RigConfig, base: Path) -> RigConfig:
    """Relative camera config paths are relative to the rig file."""
    cf = cfg.camera.config_file
    if cf is not None and not Path(cf).is_absolute():
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, config_file=str(base / cf)))
    return cfg


__all__ = [
    "RigConfig",
    "RigConfigError",
    "RigSettings",
    "check_references",
    "load_rig_config",
    "parse_rig_config",
    "reference_problems",
    "RIG_NAME",
    "SIM_STAGE_URL",
]
