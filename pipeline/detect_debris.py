"""Debris detection (seed paper II.C.2): everything structured that is not a robot or a
sphere. The low-threshold structure mask of sphere detection, united with clearly dark
pixels, is closed, filled and size-filtered; robots and spheres are subtracted."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from oetdm.pipeline.masks import component_stats, fill_holes
from oetdm.pipeline.scene import Debris, Robot, Target


@dataclass(frozen=True)
class DebrisDetectionParams:
    """Debris thresholds (relative transmission; px, px²)."""

    dark_level: float = 0.94  # smoothed transmission below this is structure
    close_radius: int = 1
    min_area: int = 4
    max_area: int = 400_000
    robot_margin_px: float = 4.0  # robots are cut out to radius + margin
    sphere_margin_px: float = 3.0
    noise_spreads: float = 4.0  # dark level at most 1 - this x the frame's robust spread

    def at_scale(self, scale: float, sphere_radius_px: float) -> DebrisDetectionParams:
        """These parameters for objects ``scale`` x their nominal size in px, with spheres
        of nominal radius ``sphere_radius_px`` (their records then carry ``scale`` x
        that): the discs cleared round robots and spheres grow with the scale but never
        shrink below the nominal ones (the blur and the lens halo round a sphere do not
        shrink with it: on the tuning draws a smaller disc left them as debris). The
        areas are the debris' own, not scaled."""
        if scale == 1.0:
            return self
        if scale > 1.0:
            return replace(
                self, robot_margin_px=self.robot_margin_px * scale, sphere_margin_px=self.sphere_margin_px * scale
            )
        return replace(self, sphere_margin_px=self.sphere_margin_px + (1 - scale) * sphere_radius_px)


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def structure_mask(low: np.ndarray, smoothed: np.ndarray, p: DebrisDetectionParams) -> np.ndarray:
    """Low-threshold structures, closed and filled (uint8)."""
    m = cv2.bitwise_or(low, (smoothed < p.dark_level).view(np.uint8))
    if p.close_radius > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(p.close_radius))
    return fill_holes(m)


def subtract_objects(
    mask: np.ndarray, robots: list[Robot], targets: list[Target], p: DebrisDetectionParams
) -> np.ndarray:
    """The mask with robot and sphere disks cleared, in place; returned."""
    for r in robots:
        cv2.circle(mask, (int(round(r.x)), int(round(r.y))), int(math.ceil(r.radius + p.robot_margin_px)), 0, -1)
    for t in targets:
        cv2.circle(mask, (int(round(t.x)), int(round(t.y))), int(math.ceil(t.radius + p.sphere_margin_px)), 0, -1)
    return mask


def debris_from_mask(mask: np.ndarray, p: DebrisDetectionParams) -> list[Debris]:
    """One :class:`Debris` per connected component within the size limits (camera px;
    bbox inclusive-exclusive)."""
    n, _, stats, cents = component_stats(mask)
    area = stats[:, cv2.CC_STAT_AREA]
    keep = np.nonzero((area >= p.min_area) & (area <= p.max_area))[0]
    out: list[Debris] = []
    for k in keep:
        if k == 0:
            continue
        x, y, w, h, a = stats[k]
        out.append(
            Debris(
                float(cents[k, 0]),
                float(cents[k, 1]),
                float(a),
                (float(x), float(y), float(x + w), float(y + h)),
                id=len(out),
            )
        )
    return out


def detect_debris(
    low: np.ndarray,
    smoothed: np.ndarray,
    robots: list[Robot],
    targets: list[Target],
    params: DebrisDetectionParams = DebrisDetectionParams(),
    spread: float = 0.0,
) -> tuple[list[Debris], np.ndarray]:
    """Debris records and the debris mask (uint8, camera px). ``spread``: the frame's
    robust brightness spread; a noisy or textured frame lowers the dark level below it."""
    if spread > 0:
        params = replace(params, dark_level=min(params.dark_level, 1 - params.noise_spreads * spread))
    mask = subtract_objects(structure_mask(low, smoothed, params), robots, targets, params)
    return debris_from_mask(mask, params), mask
