"""The ``[detection]`` section of a rig's TOML: the detector parameters fitted to that rig
(``oetdm detect tune`` writes it). Keys and meaning:

``robot_sources`` ("both" | "paper" | "edges"), ``pixel_size_um`` (the true camera pixel
size in the sample, µm: fixes the robot's and the spheres' size in px),
``robot_min_score`` / ``robot_border_score`` (contour-match NCC of a whole / cut robot),
``apparent_size_range`` ([lo, hi], apparent size over the one ``pixel_size_um`` gives),
``sphere_contrast_scale`` (multiplies the sphere contrast thresholds),
``debris_dark_level`` (smoothed transmission below which a pixel is structure),
``expected_robots`` (how many robots the rig has; 0: unknown).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from oetdm.pipeline.detect import ROBOT_SOURCES, DetectionParams


@dataclass(frozen=True)
class DetectionSection:
    """A parsed ``[detection]`` section: the parameters and the rig's robot count."""

    params: DetectionParams
    expected_robots: int = 0


KEYS = (
    "robot_sources",
    "pixel_size_um",
    "robot_min_score",
    "robot_border_score",
    "apparent_size_range",
    "sphere_contrast_scale",
    "debris_dark_level",
    "expected_robots",
)


class DetectionConfigError(ValueError):
    """A ``[detection]`` section with unknown keys or values out of range."""


def _num(table: dict, key: str, lo: float, hi: float, problems: list[str]) -> float | None:
    if key not in table:
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= float(v) <= hi:
        problems.append(f"detection.{key} must be a number in [{lo:g}, {hi:g}], got {v!r}")
        return None
    return float(v)


def parse_detection(table: dict[str, Any], base: DetectionParams = DetectionParams()) -> DetectionSection:
    """``base`` with the section's values applied; :class:`DetectionConfigError` listing
    every problem (nothing is applied then)."""
    if not isinstance(table, dict):
        raise DetectionConfigError("[detection] must be a table")
    problems = [f"unknown key detection.{k} (known: {', '.join(KEYS)})" for k in table if k not in KEYS]
    p = base
    src = table.get("robot_sources", p.robot_sources)
    if src not in ROBOT_SOURCES:
        problems.append(f"detection.robot_sources must be one of {', '.join(ROBOT_SOURCES)}, got {src!r}")
    px = _num(table, "pixel_size_um", 0.05, 50.0, problems)
    ms = _num(table, "robot_min_score", 0.0, 1.0, problems)
    bs = _num(table, "robot_border_score", 0.0, 1.0, problems)
    cs = _num(table, "sphere_contrast_scale", 0.05, 3.0, problems)
    dl = _num(table, "debris_dark_level", 0.5, 1.0, problems)
    er = _num(table, "expected_robots", 0, 1000, problems)
    rng = table.get("apparent_size_range")
    if rng is not None and not (
        isinstance(rng, list)
        and len(rng) == 2
        and all(isinstance(v, (int, float)) for v in rng)
        and 0.3 <= rng[0] <= rng[1] <= 3.0
    ):
        problems.append(f"detection.apparent_size_range must be [lo, hi] with 0.3 <= lo <= hi <= 3, got {rng!r}")
        rng = None
    if problems:
        raise DetectionConfigError("; ".join(problems))
    robots, edges, spheres, debris = p.robots, p.edges, p.spheres, p.debris
    if px is not None:
        robots = replace(robots, pixel_size_um=px)
        spheres = replace(spheres, pixel_size_um=px)
    if ms is not None:
        edges = replace(edges, min_score=ms)
    if bs is not None:
        edges = replace(edges, border_score=bs)
    if rng is not None:
        lo, hi = float(rng[0]), float(rng[1])
        mid = 0.5 * (lo + hi)
        edges = replace(edges, size_range=(lo, hi), sizes=(lo, mid, hi) if hi - lo > 0.1 else (mid,))
    if cs is not None:
        spheres = replace(spheres, contrast_scale=cs)
    if dl is not None:
        debris = replace(debris, dark_level=dl)
    params = replace(p, robot_sources=src, robots=robots, edges=edges, spheres=spheres, debris=debris)
    return DetectionSection(params, int(er or 0))


def load_detection(path: str | Path, base: DetectionParams = DetectionParams()) -> DetectionSection:
    """The ``[detection]`` section of a TOML file (a rig config or a tuning output);
    defaults when the file has none."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise DetectionConfigError(f"{p}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise DetectionConfigError(f"{p}: not valid TOML: {e}") from None
    return parse_detection(data.get("detection", {}), base)


def to_toml(section: dict[str, Any], comment: str = "") -> str:
    """A ``[detection]`` section as TOML text (keys of :data:`KEYS`)."""
    lines = [f"# {c}" for c in comment.splitlines()] + ["[detection]"]
    for k in KEYS:
        if k not in section:
            continue
        v = section[k]
        if isinstance(v, str):
            lines.append(f'{k} = "{v}"')
        elif isinstance(v, (list, tuple)):
            lines.append(f"{k} = [{', '.join(f'{float(x):.4g}' for x in v)}]")
        elif isinstance(v, int) and not isinstance(v, bool):
            lines.append(f"{k} = {v}")
        else:
            lines.append(f"{k} = {float(v):.4g}")
    return "\n".join(lines) + "\n"


__all__ = ["DetectionConfigError", "DetectionSection", "KEYS", "load_detection", "parse_detection", "to_toml"]
