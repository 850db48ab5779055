"""The rig configuration: a TOML file naming each device and its settings, validated.

Sections ``[rig]``, ``[camera]``, ``[projector]``, ``[stage]``, (optional) ``[field]``,
(optional) ``[harvest]`` (how the ``harvest`` verb runs on this rig: :class:`HarvestSettings`)
and (optional) ``[detection]``; each key of the first five is a field of the driver's settings
dataclass (:class:`MMCameraSettings`, :class:`ProjectorSettings`, :class:`ProScanSettings`,
:class:`U2761ASettings`); ``[detection]`` is the detector's section for this rig, as
``oetdm detect tune`` writes it (:mod:`oetdm.pipeline.detect_config`). The file's
shape is the pydantic model :class:`RigFile` (strict types, unknown keys refused, bounds
in ``Field``; its JSON Schema is ``oetdm schema config``): unknown keys, wrong types and
out-of-range values are all reported at once, each naming its ``section.key``.
``[rig] sim = true`` (or ``load_rig_config(path, sim=True)``, the ``--sim`` flag) swaps
every device for its simulated twin.

Checked as well: the rig name (one Zenoh key chunk: letters, digits, ``_ . -``), the seed
range, orderings (``stage.travel_um`` as x0 < x1, y0 < y1), the field generator's limits.
:func:`reference_problems` checks what the config names on this machine (the camera's
``.cfg``, the Micro-Manager folder, the stage's serial port) without opening anything;
``oetdm run`` calls it before any device is opened.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from oetdm.devices.camera.mm_camera import MMCameraSettings
from oetdm.devices.field.u2761a import U2761ASettings, check_field
from oetdm.devices.projector.window import ProjectorSettings
from oetdm.devices.stage.proscan import ProScanSettings
from oetdm.pipeline.detect_config import KEYS as DETECTION_KEYS
from oetdm.pipeline.detect_config import DetectionConfigError, DetectionSection, parse_detection
from oetdm.pipeline.schema_paths import interval, loc_path, schema_at
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import ErrorDetails, PydanticCustomError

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


# ------------------------------------------------------------------ the file's shape
def _default(cls: type, name: str) -> Any:
    """The settings dataclass's default for ``name`` (the models document it, the dataclass applies it)."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default


class Section(BaseModel):
    """Base of the sections: TOML types as written (no "9600" for 9600), no unknown keys."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class RigSection(Section):
    """[rig]: the rig's name, sim mode, the simulated world's seed, the GL choice for the
    simulated projector (``auto``: EGL if it works, else ``$DISPLAY``, else direct hand-over)
    and the simulated stage's link."""

    name: str = Field(
        default="rig0", pattern=f"^{RIG_NAME.pattern}$", description="a chunk of the Zenoh key oetdm/{rig}"
    )
    sim: bool = Field(default=False, description="every device is its simulated twin")
    seed: int = Field(default=0, ge=0, le=2**32 - 1, description="seed of the simulated world")
    gl: Literal["auto", "egl", "display", "none"] = "auto"
    stage_transport: Literal["pty", "tcp"] = "pty"


class CameraSection(Section):
    """[camera]: the Micro-Manager camera (times in s, exposure in ms)."""

    config_file: str | None = Field(default=None, description="the rig's Micro-Manager .cfg (required unless sim)")
    camera_label: str | None = None
    mm_path: str | None = Field(default=None, description="the Micro-Manager folder with the device adapters")
    exposure_ms: float = Field(default=_default(MMCameraSettings, "exposure_ms"), gt=0, le=10_000)
    binning: int = Field(default=_default(MMCameraSettings, "binning"), ge=1, le=16)
    call_timeout_s: float = Field(default=_default(MMCameraSettings, "call_timeout_s"), gt=0, le=60)
    frame_timeout_s: float = Field(default=_default(MMCameraSettings, "frame_timeout_s"), gt=0, le=60)
    buffer_mb: int = Field(default=_default(MMCameraSettings, "buffer_mb"), ge=16, le=65_536)
    max_frame_pixels: int = Field(default=_default(MMCameraSettings, "max_frame_pixels"), ge=1, le=2**31 - 1)


PatternSide = Annotated[int, Field(ge=1, le=8192)]
WindowSide = Annotated[int, Field(ge=1, le=16_384)]


class ProjectorSection(Section):
    """[projector]: the DMD projector driven as a display (pixels, Hz, s)."""

    pattern_shape: list[PatternSide] = Field(
        default=list(_default(ProjectorSettings, "pattern_shape")),
        min_length=2,
        max_length=2,
        description="[rows, cols]",
    )
    screen: int = Field(default=_default(ProjectorSettings, "screen"), ge=0, le=16)
    fullscreen: bool = _default(ProjectorSettings, "fullscreen")
    window_size: list[WindowSide] | None = Field(
        default=None, min_length=2, max_length=2, description="[width, height] when not fullscreen"
    )
    headless: bool = _default(ProjectorSettings, "headless")
    rate_hz: float = Field(default=_default(ProjectorSettings, "rate_hz"), ge=0, le=1000, description="0: unpaced")
    reopen_interval_s: float = Field(default=_default(ProjectorSettings, "reopen_interval_s"), gt=0, le=60)
    open_timeout_s: float = Field(default=_default(ProjectorSettings, "open_timeout_s"), gt=0, le=120)
    realtime_priority: int | None = Field(default=None, ge=0, le=99, description="SCHED_FIFO priority (Linux)")


TravelBound = Annotated[float, Field(ge=-1e6, le=1e6)]


class StageSection(Section):
    """[stage]: the Prior ProScan stage controller (µm, µm/s, µm/s², s)."""

    url: str | None = Field(default=None, description="the ProScan's serial port (required unless sim)")
    baud: Literal[9600, 19200, 38400, 57600, 115200] = _default(ProScanSettings, "baud")
    steps_per_um: float = Field(default=_default(ProScanSettings, "steps_per_um"), gt=0, le=1000)
    full_speed_um_s: float = Field(default=_default(ProScanSettings, "full_speed_um_s"), gt=0, le=1e6)
    full_accel_um_s2: float = Field(default=_default(ProScanSettings, "full_accel_um_s2"), gt=0, le=1e8)
    speed_percent: int = Field(default=_default(ProScanSettings, "speed_percent"), ge=1, le=100)
    accel_percent: int = Field(default=_default(ProScanSettings, "accel_percent"), ge=1, le=100)
    travel_um: list[TravelBound] = Field(
        default=list(_default(ProScanSettings, "travel_um")), min_length=4, max_length=4, description="[x0, y0, x1, y1]"
    )
    reply_timeout_s: float = Field(default=_default(ProScanSettings, "reply_timeout_s"), gt=0, le=60)
    move_timeout_factor: float = Field(default=_default(ProScanSettings, "move_timeout_factor"), ge=1, le=10)
    move_timeout_margin_s: float = Field(default=_default(ProScanSettings, "move_timeout_margin_s"), ge=0, le=60)

    @field_validator("travel_um")
    @classmethod
    def _ordered(cls, v: list[float]) -> list[float]:
        if not (v[0] < v[2] and v[1] < v[3]):
            raise PydanticCustomError("travel_order", "must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1")
        return v


class FieldSection(Section):
    """[field]: the Agilent U2761A field generator (Hz, V peak-to-peak, ms); enabled = false
    keeps the section but opens no generator."""

    enabled: bool = True
    resource: str = _default(U2761ASettings, "resource")
    visa_library: str = _default(U2761ASettings, "visa_library")
    timeout_ms: int = Field(default=_default(U2761ASettings, "timeout_ms"), ge=1, le=60_000)
    frequency_hz: float = Field(default=_default(U2761ASettings, "frequency_hz"), gt=0, le=20e6)
    amplitude_vpp: float = Field(default=_default(U2761ASettings, "amplitude_vpp"), gt=0, le=100)
    max_amplitude_vpp: float = Field(default=_default(U2761ASettings, "max_amplitude_vpp"), gt=0, le=100)
    max_frequency_hz: float = Field(default=_default(U2761ASettings, "max_frequency_hz"), gt=0, le=20e6)

    @model_validator(mode="after")
    def _within_the_rigs_limits(self) -> FieldSection:
        try:
            check_field(self.frequency_hz, self.amplitude_vpp, self.max_frequency_hz, self.max_amplitude_vpp)
        except ValueError as exc:
            raise PydanticCustomError("field_limits", str(exc)) from None
        return self


#: the most targets one robot's chamber holds (DESIGN §3: Q = 8 microspheres)
MAX_CAPACITY = 8


class HarvestSection(Section):
    """[harvest]: how the ``harvest`` verb runs on this rig unless its request says."""

    capacity: int = Field(
        default=1,
        ge=1,
        le=MAX_CAPACITY,
        description="targets one robot collects in a trip before it carries them to the depot "
        "together (1: one target per robot per round)",
    )


class RigFile(Section):
    """An oetdm rig configuration (TOML): the devices and their settings."""

    model_config = ConfigDict(title="oetdm rig config")

    rig: RigSection = Field(default_factory=RigSection)
    camera: CameraSection = Field(default_factory=CameraSection)
    projector: ProjectorSection = Field(default_factory=ProjectorSection)
    stage: StageSection = Field(default_factory=StageSection)
    field: FieldSection | None = None
    harvest: HarvestSection = Field(default_factory=HarvestSection)
    detection: dict[str, Any] | None = Field(
        default=None,
        description="the detector fitted to this rig (`oetdm detect tune` writes it); keys: "
        + ", ".join(DETECTION_KEYS),
    )


def rig_config_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a rig config file."""
    return RigFile.model_json_schema()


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
class HarvestSettings:
    """``[harvest]``: ``capacity``, the targets one robot collects per trip by default (a
    request's ``capacity`` overrides it; 1 keeps one target per robot per round)."""

    capacity: int = 1


@dataclass(frozen=True)
class RigConfig:
    rig: RigSettings
    camera: MMCameraSettings
    projector: ProjectorSettings
    stage: ProScanSettings
    field: U2761ASettings | None = None  # None: no [field] section, or enabled = false
    harvest: HarvestSettings = dataclasses.field(default_factory=HarvestSettings)
    #: the detector's parameters for this rig and how many robots it has (0: not said)
    detection: DetectionSection = dataclasses.field(default_factory=lambda: parse_detection({}))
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
    "harvest": HarvestSettings,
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
    """Validate a decoded rig config; raises :class:`RigConfigError` listing every problem."""
    problems: list[str] = []
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    rig_table = data.setdefault("rig", {})
    if sim is not None and isinstance(rig_table, dict):
        rig_table["sim"] = sim
    # sim as written, even when another [rig] key is wrong (no false "required" errors)
    is_sim = isinstance(rig_table, dict) and rig_table.get("sim") is True
    stage_table, camera_table = data.setdefault("stage", {}), data.setdefault("camera", {})
    if isinstance(stage_table, dict) and "url" not in stage_table:
        if not is_sim:
            problems.append("stage.url is required (the ProScan's serial port, e.g. /dev/ttyUSB0)")
        stage_table["url"] = SIM_STAGE_URL
    if isinstance(camera_table, dict):
        if not is_sim and "config_file" not in camera_table:
            problems.append("camera.config_file is required (the rig's Micro-Manager .cfg)")
        if is_sim:
            # the twin renders each 2048² frame on the CPU it shares with the daemon: on a busy
            # 2-core machine a snap took over 2 s, and a slow frame is not an unplugged camera
            camera_table.setdefault("call_timeout_s", SIM_CAMERA_CALL_TIMEOUT_S)
    detection = parse_detection({})
    table = data.get("detection", {})
    if isinstance(table, dict):  # not a table: the model says so
        try:
            detection = parse_detection(table)
        except DetectionConfigError as exc:
            problems += str(exc).split("; ")
    try:
        model = RigFile.model_validate(data)
    except ValidationError as exc:
        schema = rig_config_schema()
        found = list(dict.fromkeys(_message(schema, e) for e in exc.errors()))
        raise RigConfigError(source, found + problems) from None
    if problems:
        raise RigConfigError(source, problems)
    built = {name: _build(cls, name, getattr(model, name), problems) for name, cls in SECTIONS.items()}
    if problems:
        raise RigConfigError(source, problems)
    return RigConfig(source=source, detection=detection, **built)


def _build(cls: type, name: str, section: Section | None, problems: list[str]) -> Any:
    """The settings dataclass from a validated section (keys not written keep its defaults)."""
    if section is None:
        return None
    values = section.model_dump(exclude_unset=True)
    if name == "field" and not values.pop("enabled", True):
        return None
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        problems.append(f"[{name}] {e}")
        return None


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


# ------------------------------------------------------------------ messages
def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "list", dict: "table"}.get(
        type(v), type(v).__name__
    )


_MUST_BE = {
    "int_type": "an integer",
    "float_type": "a number",
    "bool_type": "a boolean (true/false)",
    "string_type": "a string",
    "list_type": "a list",
}


def _message(schema: dict[str, Any], err: ErrorDetails) -> str:
    """One problem in this module's words: ``section.key`` and what is wrong."""
    loc = tuple(err["loc"])
    kind, value = err["type"], err.get("input")
    key = loc_path(loc)
    node = schema_at(schema, loc)
    if kind == "extra_forbidden":
        known = ", ".join(schema_at(schema, loc[:-1]).get("properties", {}))
        if len(loc) == 1:
            return f"unknown section [{loc[0]}] (known: {known})"
        return f"unknown key {key} (known: {known})"
    if len(loc) == 1 and kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"[{loc[0]}] must be a table"
    if kind in _MUST_BE:
        return f"{key} must be {_MUST_BE[kind]}, got {_type_name(value)}"
    if kind == "literal_error":
        options = node.get("enum", [node.get("const")])
        if all(isinstance(o, int) for o in options) and (isinstance(value, bool) or not isinstance(value, int)):
            return f"{key} must be an integer, got {_type_name(value)}"
        return f"{key} = {value!r} is not one of {', '.join(map(repr, options))}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        shown = float(value) if node.get("type") == "number" else value
        return f"{key} = {shown!r} is out of range {interval(node, lambda b: f'{b:.10g}')}"
    if kind == "finite_number":
        return f"{key} must be a finite number, got {value!r}"
    if kind in ("too_short", "too_long") and isinstance(value, list):
        lo, hi = node.get("minItems"), node.get("maxItems")
        n = f"{lo}" if lo == hi else (f"at least {lo}" if kind == "too_short" else f"at most {hi}")
        return f"{key} must have {n} elements, got {len(value)}"
    if kind == "string_pattern_mismatch" and loc == ("rig", "name"):
        return (
            f"rig.name = {str(value)[:80]!r} must be 1-64 letters, digits, '_', '.' or '-' "
            f"(it is a chunk of the Zenoh key oetdm/{{rig}}), not starting with '.' or '-'"
        )
    if len(loc) == 1:
        return f"[{loc[0]}] {err['msg']}"
    if kind in ("travel_order",):
        return f"{key} = {value} {err['msg']}"
    return f"{key}: {err['msg']}"


def _resolve_paths(cfg: RigConfig, base: Path) -> RigConfig:
    """Relative camera config paths are relative to the rig file."""
    cf = cfg.camera.config_file
    if cf is not None and not Path(cf).is_absolute():
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, config_file=str(base / cf)))
    return cfg


__all__ = [
    "RigConfig",
    "RigConfigError",
    "RigFile",
    "RigSettings",
    "check_references",
    "load_rig_config",
    "parse_rig_config",
    "reference_problems",
    "rig_config_schema",
    "RIG_NAME",
    "SIM_STAGE_URL",
]
