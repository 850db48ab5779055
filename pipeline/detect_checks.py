"""Saying when unsure: checks of a frame and of a detected scene before anyone acts on it.

* :func:`frame_warnings` — a frame that looks unlike what the detector handles: exposure
  saturated or dark, too few grey levels, no robot where the rig has some, robots or
  spheres whose scores are low across the frame.
* :func:`scene_problems` — the reasons a planner must not plan on a scene: fewer robots
  than the rig has, or robots found with low confidence. An empty list means go.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from oetdm.pipeline.scene import Scene


@dataclass(frozen=True)
class CheckParams:
    """Limits of the checks (fractions of pixels; scores in [0, 1])."""

    saturated_fraction: float = 0.01  # pixels at the top code above this: saturated
    dark_fraction_of_range: float = 0.05  # median below this share of the full scale: dark
    min_grey_levels: int = 24  # distinct levels in the middle 98 % of the frame
    low_robot_score: float = 0.4  # a robot below this is low-confidence
    low_target_score: float = 0.3


def _full_scale(frame: np.ndarray) -> float:
    if frame.dtype == np.uint8:
        return 255.0
    if frame.dtype == np.uint16:
        top = int(frame.max())
        # a 12- or 14-bit camera in a 16-bit container
        for bits in (10, 12, 14, 16):
            if top <= 2**bits - 1:
                return float(2**bits - 1)
    return float(max(frame.max(), 1e-9))


def frame_warnings(
    frame: np.ndarray, scene: Scene, expected_robots: int | None = None, p: CheckParams = CheckParams()
) -> list[str]:
    """Plain-language warnings about a frame and its detection (empty: nothing odd)."""
    out: list[str] = []
    f = np.asarray(frame)
    full = _full_scale(f)
    if np.issubdtype(f.dtype, np.integer):
        sat = float(np.count_nonzero(f >= int(full))) / f.size
        if sat > p.saturated_fraction:
            out.append(f"exposure saturated: {100 * sat:.1f} % of pixels at the top code {int(full)}")
    sub = f[::4, ::4]
    med = float(np.median(sub))
    if med < p.dark_fraction_of_range * full:
        out.append(f"frame is dark: median {med:.0f} of a full scale of {full:.0f}")
    lo, hi = np.percentile(sub, [1, 99])
    levels = len(np.unique(sub[(sub >= lo) & (sub <= hi)]))
    if levels < p.min_grey_levels:
        out.append(f"only {levels} grey levels in the frame's middle 98 %: contrast too low to detect reliably")
    n = len(scene.robots)
    if expected_robots is not None and n < expected_robots:
        out.append(f"found {n} robot(s) where the rig has {expected_robots}")
    scored = [r.score for r in scene.robots if r.score is not None]
    low = [s for s in scored if s < p.low_robot_score]
    if low:
        out.append(
            f"{len(low)} of {n} robot(s) with a low score (below {p.low_robot_score:.2f}: "
            + ", ".join(f"{s:.2f}" for s in low)
            + ")"
        )
    ts = [t.score for t in scene.targets if t.score is not None]
    if len(ts) >= 5 and float(np.median(ts)) < p.low_target_score:
        out.append(f"sphere scores low across the frame (median {float(np.median(ts)):.2f})")
    return out


def scene_problems(scene: Scene, expected_robots: int, min_score: float = 0.4) -> list[str]:
    """Reasons not to plan on ``scene`` (empty list: plan). ``expected_robots``: how many
    robots the rig has; robots cut by the border count as found (their pose is an
    estimate, which the planner already avoids)."""
    if expected_robots < 0:
        raise ValueError(f"expected_robots must be >= 0, got {expected_robots}")
    if not 0.0 <= min_score <= 1.0:
        raise ValueError(f"min_score must be in [0, 1], got {min_score}")
    out: list[str] = []
    n = len(scene.robots)
    if n < expected_robots:
        out.append(f"found {n} robot(s) but the rig has {expected_robots}: not planning on a partial scene")
    for r in scene.robots:
        if r.score is not None and r.score < min_score:
            out.append(
                f"robot {r.id} at ({r.x:.0f}, {r.y:.0f}) px has a low detection score "
                f"{r.score:.2f} (< {min_score:.2f}): not planning on a guess"
            )
    return out


__all__ = ["CheckParams", "frame_warnings", "scene_problems"]
