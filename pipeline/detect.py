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
SCALE_RANGE = (0.8, 1.2)  # the frame's scale (true px per nominal px) is clamped to this


@dataclass(frozen=True)
class DetectionParams:
    """All detection parameters; ``scale`` is the downsampling of the robot search.

    ``robot_sources``: ``"paper"`` — the seed paper's intensity and edge modes with the
    template refinement (:mod:`pipeline.detect_robots`, tuned on a body brighter than the
    substrate); ``"edges"`` — the sign-agnostic contour match
    (:mod:`pipeline.detect_robots_edges`); ``"both"`` (default) — the paper's robots, and
    every contour match the paper's modes missed.

    ``sphere_scale``: the sphere and debris detectors work at the frame's scale (objects'
    true px per nominal px, measured on the robots: :func:`frame_scale`) when it is more
    than ``scale_tolerance`` off 1 (a rig whose pixel size differs from the nominal one);
    otherwise, or with no robot matched whole, at the nominal size.
    """

    scale: int = 4
    robot_sources: str = "both"
    edges: EdgeRobotParams = field(default_factory=EdgeRobotParams)
    flat_field: FlatFieldParams = field(default_factory=FlatFieldParams)
    robots: RobotDetectionParams = field(default_factory=RobotDetectionParams)
    spheres: SphereDetectionParams = field(default_factory=SphereDetectionParams)
    debris: DebrisDetectionParams = field(default_factory=DebrisDetectionParams)
    sphere_scale: bool = True
    scale_tolerance: float = 0.03


def detect(frame: np.ndarray, params: DetectionParams = DetectionParams(), keep_masks: bool = False) -> Scene:
    """Robots, targets and debris in one brightfield frame (camera px).

    ``scene.extras`` holds ``seconds`` (wall time), ``scale`` (the frame's measured scale,
    true px per nominal px, or None with no robot matched whole; see :func:`frame_scale`),
    ``sphere_scale`` (the scale the spheres and debris were detected at) and, with
    ``keep_masks``, the debris mask (``"debris_mask"``, uint8) for occupancy maps.
    Raises :class:`FrameError` for frames that cannot be analysed.
    """
    t0 = time.perf_counter()
    if params.robot_sources not in ROBOT_SOURCES:
        raise ValueError(f"robot_sources must be one of {', '.join(ROBOT_SOURCES)}, got {params.robot_sources!r}")
    frame = validate_frame(frame)
    prep = prepare_frame(frame, params.scale, params.flat_field)
    robots = detect_robots(prep, params.robots) if params.robot_sources != "edges" else []
    rp = params.robots
    fits: list[EdgeFit] = []
    if params.robot_sources != "paper":
        fits = find_robots_by_edges(
            prep.norm, prep.small, prep.scale, rp.shape, rp.pixel_size_um, params.edges, prep.half
        )
        robots = merge_edge_fits(robots, fits, rp, params.edges, prep.norm.shape)
    scale = frame_scale(fits, rp, params.edges, prep.norm.shape)
    k = scale if params.sphere_scale and scale is not None and abs(scale - 1) > params.scale_tolerance else 1.0
    chamber_px = k * rp.shape.chamber_radius / rp.pixel_size_um
    targets, masks = detect_spheres(prep, params.spheres.at_scale(k), robots, chamber_px)
    targets = [t for t in targets if not _under_robot_body(t, robots)]
    debris, debris_mask = detect_debris(
        masks.low, masks.smoothed, robots, targets, params.debris.at_scale(k, params.spheres.radius_px), masks.spread
    )
    extras: dict = {"seconds": time.perf_counter() - t0, "scale": scale, "sphere_scale": k}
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


def frame_scale(
    fits: list[EdgeFit], rp: RobotDetectionParams, ep: EdgeRobotParams, shape: tuple[int, int]
) -> float | None:
    """The frame's scale (objects' true px per nominal px: the rig config's pixel size
    over the true one) from the contour matches: the median apparent size of the robots
    matched whole (not cut by the border, score >= ``ep.min_score``; of fits within a
    robot radius of a better one only the best), clamped to :data:`SCALE_RANGE`; None
    when no robot was matched whole. The apparent size is the robot's fitted radius over
    the nominal one (``rp.radius_px``)."""
    kept: list[EdgeFit] = []
    for f in sorted(fits, key=lambda f: -f.score):
        r = rp.radius_px * f.size
        if f.score < ep.min_score or _is_cut(f.x, f.y, r, shape):
            continue
        if any(math.hypot(o.x - f.x, o.y - f.y) < r for o in kept):
            continue
        kept.append(f)
    if not kept:
        return None
    return float(np.clip(np.median([f.size for f in kept]), *SCALE_RANGE))


def _under_robot_body(t, robots) -> bool:
    """A ring found on a robot's SU-8 body but outside its chamber is not a sphere."""
    for r in robots:
        d = float(np.hypot(t.x - r.x, t.y - r.y))
        if 0.5 * r.radius < d < r.radius:
            return True
    return False


__all__ = [
    "DetectionParams",
    "FrameError",
    "ROBOT_SOURCES",
    "SCALE_RANGE",
    "detect",
    "frame_scale",
    "merge_edge_fits",
    "validate_frame",
]
