"""Whole-frame detection: robots, microspheres (targets) and debris in camera pixels."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from oetdm.pipeline.detect_debris import DebrisDetectionParams, detect_debris
from oetdm.pipeline.detect_prep import FlatFieldParams, FrameError, prepare_frame, validate_frame
from oetdm.pipeline.detect_robots import RobotDetectionParams, _is_cut, detect_robots
from oetdm.pipeline.detect_robots_edges import EdgeFit, EdgeRobotParams, find_robots_by_edges
from oetdm.pipeline.detect_spheres import SphereDetectionParams, detect_spheres
from oetdm.pipeline.scene import Robot, Scene

ROBOT_SOURCES = ("both", "paper", "edges")


@dataclass(frozen=True)
class DetectionParams:
    """All detection parameters; ``scale`` is the downsampling of the robot search.

    ``robot_sources``: ``"paper"`` — the seed paper's intensity and edge modes with the
    template refinement (:mod:`pipeline.detect_robots`, tuned on a body brighter than the
    substrate); ``"edges"`` — the sign-agnostic contour match
    (:mod:`pipeline.detect_robots_edges`); ``"both"`` (default) — the paper's robots, and
    every contour match the paper's modes missed.
    """

    scale: int = 4
    robot_sources: str = "both"
    edges: EdgeRobotParams = field(default_factory=EdgeRobotParams)
    flat_field: FlatFieldParams = field(default_factory=FlatFieldParams)
    robots: RobotDetectionParams = field(default_factory=RobotDetectionParams)
    spheres: SphereDetectionParams = field(default_factory=SphereDetectionParams)
    debris: DebrisDetectionParams = field(default_factory=DebrisDetectionParams)


def detect(frame: np.ndarray, params: DetectionParams = DetectionParams(), keep_masks: bool = False) -> Scene:
    """Robots, targets and debris in one brightfield frame (camera px).

    ``scene.extras`` holds ``seconds`` (wall time) and, with ``keep_masks``, the debris
    mask (``"debris_mask"``, uint8) for occupancy maps. Raises :class:`FrameError` for
    frames that cannot be analysed.
    """
    t0 = time.perf_counter()
    if params.robot_sources not in ROBOT_SOURCES:
        raise ValueError(f"robot_sources must be one of {', '.join(ROBOT_SOURCES)}, got {params.robot_sources!r}")
    frame = validate_frame(frame)
    prep = prepare_frame(frame, params.scale, params.flat_field)
    robots = detect_robots(prep, params.robots) if params.robot_sources != "edges" else []
    if params.robot_sources != "paper":
        rp = params.robots
        fits = find_robots_by_edges(prep.norm, prep.small, prep.scale, rp.shape, rp.pixel_size_um, params.edges)
        robots = merge_edge_fits(robots, fits, rp, params.edges, prep.norm.shape)
    chamber_px = params.robots.shape.chamber_radius / params.robots.pixel_size_um
    targets, masks = detect_spheres(prep, params.spheres, robots, chamber_px)
    targets = [t for t in targets if not _under_robot_body(t, robots)]
    debris, debris_mask = detect_debris(masks.low, masks.smoothed, robots, targets, params.debris, masks.spread)
    extras: dict = {"seconds": time.perf_counter() - t0}
    if keep_masks:
        extras["debris_mask"] = debris_mask
    return Scene(
        robots=tuple(robots), targets=tuple(t for t in targets), debris=tuple(debris), frame="camera", extras=extras
    )


def merge_edge_fits(
    robots: list[Robot], fits: list[EdgeFit], rp: RobotDetectionParams, ep: EdgeRobotParams, shape: tuple[int, int]
) -> list[Robot]:
    """The paper's robots plus the contour matches that pass their score and lie on no
    robot already found; a paper robot that a contour match confirms takes the larger
    score and, when the match measured an apparent size more than 8 % off the nominal one
    (beyond the size estimate's own scatter), its radius. Ids are
    renumbered."""
    out = list(robots)
    r_nom = rp.radius_px
    for f in fits:
        r = r_nom * f.size
        cut = _is_cut(f.x, f.y, r, shape)
        need = ep.min_score if not cut else ep.border_score if f.visible >= 1 / 3 else ep.small_visible_score
        if f.score < need:
            continue
        near = [k for k, o in enumerate(out) if math.hypot(o.x - f.x, o.y - f.y) < rp.merge_distance_ratio * r]
        if near:
            k = near[0]
            o = out[k]
            radius = r if abs(f.size - 1) > 0.08 else o.radius
            out[k] = replace(o, score=max(o.score or 0.0, f.score), radius=float(radius))
            continue
        out.append(Robot(f.x, f.y, float(r), f.theta, cut_by_border=cut, score=f.score))
    return [replace(o, id=i) for i, o in enumerate(out)]


def _under_robot_body(t, robots) -> bool:
    """A ring found on a robot's SU-8 body but outside its chamber is not a sphere."""
    for r in robots:
        d = float(np.hypot(t.x - r.x, t.y - r.y))
        if 0.5 * r.radius < d < r.radius:
            return True
    return False


__all__ = ["DetectionParams", "FrameError", "ROBOT_SOURCES", "detect", "merge_edge_fits", "validate_frame"]
