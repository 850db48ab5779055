"""Tracking update: refresh known robot poses from a new frame, in small windows only.

Each robot is looked for in a window around its last pose: the window is divided by its
own background level (the median of its outer ring), then the heading is found by the
polar correlation and the centre by the template match of :mod:`pipeline.detect_robots`.
A robot whose best template score is too low, or that would have moved farther than the
search allows, is reported lost (its last pose is kept in ``lost``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from oetdm.pipeline.detect_prep import window
from oetdm.pipeline.detect_robots import RobotDetectionParams, refine_centre, refine_heading, robot_template
from oetdm.pipeline.scene import Robot


@dataclass(frozen=True)
class TrackingParams:
    """Search half-width (camera px) around the last centre, score to keep a robot."""

    search_px: int = 12
    min_score: float = 0.35
    robots: RobotDetectionParams = field(default_factory=RobotDetectionParams)


@dataclass(frozen=True)
class TrackResult:
    """Updated robots (same ids, camera px), the ids lost, and each robot's score."""

    robots: tuple[Robot, ...]
    lost: tuple[int, ...]
    scores: dict[int, float]


def _normalised_window(frame: np.ndarray, x: float, y: float, half: int) -> tuple[np.ndarray, int, int]:
    """A float32 window divided by the median of its outer ring (background)."""
    win, x0, y0 = window(frame, x, y, half, fill=0)
    win = win.astype(np.float32)
    ring = np.concatenate([win[:4].ravel(), win[-4:].ravel(), win[:, :4].ravel(), win[:, -4:].ravel()])
    ring = ring[ring > 0]
    level = float(np.median(ring)) if len(ring) else float(np.median(win[win > 0])) if (win > 0).any() else 1.0
    win /= max(level, 1e-6)
    win[win == 0] = 1.0
    return win, x0, y0


def track_robots(
    frame: np.ndarray, robots: list[Robot] | tuple[Robot, ...], params: TrackingParams = TrackingParams()
) -> TrackResult:
    """New poses of ``robots`` in ``frame`` (camera px), each searched within
    ``params.search_px`` of its last centre."""
    p = params.robots
    tpl = robot_template(p.shape, p.pixel_size_um, p.angle_step_deg)
    s = params.search_px
    half = tpl.half + s + 4
    h, w = frame.shape[:2]
    out, lost, scores = [], [], {}
    for r in robots:
        win, x0, y0 = _normalised_window(frame, r.x, r.y, half)
        lx, ly = r.x - x0, r.y - y0
        th = refine_heading(win, lx, ly, tpl)
        lx, ly, score = refine_centre(win, lx, ly, th, tpl, s)
        th = refine_heading(win, lx, ly, tpl)
        lx, ly, score = refine_centre(win, lx, ly, th, tpl, 2)
        scores[r.id] = score
        x, y = lx + x0, ly + y0
        if score < params.min_score or math.hypot(x - r.x, y - r.y) > s * 1.5:
            lost.append(r.id)
            out.append(r)
            continue
        cut = x - r.radius < -0.5 or y - r.radius < -0.5 or x + r.radius > w - 0.5 or y + r.radius > h - 0.5
        out.append(replace(r, x=float(x), y=float(y), theta=float(th), cut_by_border=cut))
    return TrackResult(tuple(out), tuple(lost), scores)
