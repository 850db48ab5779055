"""Microrobot detection (seed paper II.C.1) with a final pose refinement.

Stage 1 (candidates, on the flat-fielded frame downsampled ``scale``x):

* intensity mode — (optional CLAHE), Gaussian, hysteresis threshold of the brighter
  SU-8 body (the chamber, brighter still, is cut off so the body stays a "C" open
  through the slot), opening and closing, size filter, fill, slight dilation;
* edge mode — CLAHE, Canny, closing, fill, removal of components touching the border;
* chamber seeds — the bright semi-enclosed chamber itself (enclosed by the body, so it
  survives contacts with debris, spheres and other robots).

Stage 2 (shape tests of the paper on each mode's components): aspect ratio
``a_M / a_m < T_ar``, solidity in ``(T_sl, T_sh)``, at least ``min_branches`` skeleton
branches, empty (bright, unmasked) centre. Centre and radius from the minimum enclosing
circle; heading from the longest branch of the skeleton of the inverse image inside that
circle after removal of the outer contour (the chamber-and-slot "keyhole").

Stage 3 (refinement, full resolution, ours): the heading is refined by circular
correlation of a polar profile of the robot with a synthetic cogwheel template, and the
centre by normalised cross-correlation with the template rotated to that heading. The
template score also confirms candidates: shape-test passers need ``min_score``; chamber
seeds whose shape tests failed (robots in contact, carrying spheres, cut by the border)
need ``seed_score``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from oetdm.pipeline.detect_prep import PreparedFrame, to_uint8, window
from oetdm.pipeline.frames import DEFAULT_PIXEL_SIZE_UM
from oetdm.pipeline.masks import component_stats
from oetdm.pipeline.masks import fill_holes as fill_holes  # re-exported: their old home
from oetdm.pipeline.masks import hysteresis as hysteresis
from oetdm.pipeline.scene import Robot
from oetdm.pipeline.shapes import CogwheelShape
from skimage.morphology import skeletonize


@dataclass(frozen=True)
class RobotDetectionParams:
    """Thresholds of robot detection. Intensities are relative transmission (1 = clear
    substrate); lengths are camera px unless marked ``_small`` (downsampled px)."""

    shape: CogwheelShape = field(default_factory=CogwheelShape)
    pixel_size_um: float = DEFAULT_PIXEL_SIZE_UM
    # intensity mode
    intensity_clahe_clip: float = 0.0  # 0: off (the flat field already equalises)
    gauss_sigma_small: float = 0.7
    body_low: float = 1.022  # hysteresis low threshold
    body_high: float = 1.04  # hysteresis high threshold
    chamber_level: float = 1.13  # above this: chamber, not body
    open_radius_small: int = 1
    close_radius_small: int = 1
    dilate_radius_small: int = 1
    min_area_ratio: float = 0.45  # component area / expected body area
    max_area_ratio: float = 1.9
    # edge mode
    clahe_clip: float = 2.0
    clahe_tiles: int = 8
    canny_low: float = 40.0
    canny_high: float = 90.0
    edge_close_radius_small: int = 1
    # shape tests (paper values)
    max_aspect_ratio: float = 1.30  # T_ar
    min_solidity: float = 0.45  # T_sl
    max_solidity: float = 0.75  # T_sh
    min_branches: int = 5
    # chamber seeds
    seed_min_area_ratio: float = 0.4  # of the chamber-and-slot area
    seed_max_area_ratio: float = 2.0
    # refinement
    min_score: float = 0.35  # template NCC for shape-test passers
    seed_score: float = 0.5  # template NCC for chamber seeds that failed the shape tests
    # an inner chamber seed whose own point matches this well is taken as it is; below it
    # six starts round it are refined too (tuning draws: a start that found the robot
    # scored >= 0.55, the best of the seven then moved it <= 0.08 px; a start pulled
    # onto a carried sphere's side scored ~0.25)
    seed_clear_score: float = 0.6
    border_score: float = 0.55  # visible-part NCC for robots found from a border chord
    border_small_score: float = 0.65  # ... when less than a third of the robot is visible
    border_max_outside: float = 0.5  # x radius: centre at most this far outside the image
    search_px: int = 6  # centre search half-width of the template match
    angle_step_deg: float = 0.5
    merge_distance_ratio: float = 0.6  # candidates closer than this x radius are one robot

    @property
    def radius_px(self) -> float:
        """Outer (tooth-tip) radius, camera px."""
        return self.shape.outer_radius / self.pixel_size_um


@dataclass(frozen=True)
class RobotCandidate:
    """A robot candidate in camera px: source mode, coarse pose, whether the paper's
    shape tests passed."""

    x: float
    y: float
    radius: float
    theta: float
    mode: str  # "intensity", "edges" or "seed"
    passed_tests: bool
    touches_border: bool = False
    inward: tuple[float, float] = (0.0, 0.0)  # border candidates: unit normal into the image


# ------------------------------------------------------------------ helpers
def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def clahe(image8: np.ndarray, clip: float, tiles: int) -> np.ndarray:
    """Contrast-limited adaptive histogram equalisation (uint8)."""
    return cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(image8)


def count_branches(mask: np.ndarray) -> int:
    """Number of skeleton branches, counted as skeleton end points (8-connectivity)."""
    skel = skeletonize(mask.astype(bool)).astype(np.uint8)
    nb = cv2.filter2D(skel, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT)
    return int(np.count_nonzero((skel == 1) & (nb == 2)))


def aspect_ratio(mask: np.ndarray) -> float:
    """Major over minor axis of the ellipse with the same second central moments."""
    m = cv2.moments(mask, binaryImage=True)
    if m["m00"] == 0:
        return math.inf
    mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    common = math.sqrt(4 * mu11**2 + (mu20 - mu02) ** 2)
    l1, l2 = (mu20 + mu02 + common) / 2, (mu20 + mu02 - common) / 2
    return math.sqrt(l1 / l2) if l2 > 1e-12 else math.inf


def solidity(mask: np.ndarray) -> float:
    """Area over convex-hull area."""
    pts = cv2.findNonZero(mask)
    if pts is None:
        return 0.0
    hull = cv2.contourArea(cv2.convexHull(pts)) + 0.5 * cv2.arcLength(cv2.convexHull(pts), True) + 1.0
    return float(np.count_nonzero(mask)) / hull


# ------------------------------------------------------------------ stage 1
def intensity_mode_mask(small: np.ndarray, p: RobotDetectionParams) -> np.ndarray:
    """Body components of the intensity mode (uint8, downsampled frame)."""
    img = small
    if p.intensity_clahe_clip > 0:
        lo, hi = 0.6, 1.4
        eq = clahe(to_uint8(small, lo, hi), p.intensity_clahe_clip, p.clahe_tiles)
        img = eq.astype(np.float32) * ((hi - lo) / 255.0) + lo
    g = cv2.GaussianBlur(img, (0, 0), p.gauss_sigma_small)
    band = g < p.chamber_level
    mask = hysteresis((g > p.body_low) & band, (g > p.body_high) & band)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(p.open_radius_small))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(p.close_radius_small))
    return mask


def edge_mode_mask(small: np.ndarray, p: RobotDetectionParams) -> np.ndarray:
    """Filled silhouettes of the edge mode, border-touching ones removed (uint8)."""
    eq = clahe(to_uint8(small, 0.6, 1.4), p.clahe_clip, p.clahe_tiles)
    edges = cv2.Canny(eq, p.canny_low, p.canny_high, L2gradient=True)
    edges = cv2.morphologyEx(edges, cv2.MORPH_CLOSE, _disk(p.edge_close_radius_small))
    filled = fill_holes(edges > 0)
    n, labels, stats, _ = component_stats(filled)
    h, w = filled.shape
    x, y, bw, bh = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3]
    border = (x == 0) | (y == 0) | (x + bw >= w) | (y + bh >= h)
    keep = (~border).astype(np.uint8)
    keep[0] = 0
    return keep[labels]


def chamber_seed_mask(small: np.ndarray, p: RobotDetectionParams) -> np.ndarray:
    """The bright chambers (uint8, downsampled frame)."""
    g = cv2.GaussianBlur(small, (0, 0), p.gauss_sigma_small)
    mask = hysteresis(g > 0.5 * (p.chamber_level + p.body_high), g > p.chamber_level + 0.03)
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(1))


def _expected_areas_small(p: RobotDetectionParams, scale: int) -> tuple[float, float]:
    """Body area and chamber-and-slot area, downsampled px²."""
    s = p.shape
    px = p.pixel_size_um * scale
    chamber = math.pi * s.chamber_radius**2 + 2 * s.slot_half_width * (s.outer_radius - s.chamber_radius) * 0.6
    body = s.area - math.pi * s.chamber_radius**2
    return body / px**2, chamber / px**2


def _keyhole_heading(
    comp: np.ndarray, cx: float, cy: float, radius: float, p: RobotDetectionParams, scale: int
) -> float:
    """Paper's heading: skeleton of the inverse image inside the enclosing circle, outer
    contour removed; the longest branch from the centre gives the direction (rad)."""
    h, w = comp.shape
    ys, xs = np.mgrid[0:h, 0:w]
    r = np.hypot(xs - cx, ys - cy)
    root_small = p.shape.root_radius / (p.pixel_size_um * scale)
    inverse = (comp == 0) & (r < min(radius, root_small) - 1.0)
    n, labels = cv2.connectedComponents(inverse.astype(np.uint8), connectivity=8)
    if n <= 1:
        return 0.0
    ic, jc = int(np.clip(round(cy), 0, h - 1)), int(np.clip(round(cx), 0, w - 1))
    lab = labels[ic, jc] if labels[ic, jc] else int(np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    skel = skeletonize(labels == lab)
    sy, sx = np.nonzero(skel)
    if len(sx) == 0:
        return 0.0
    d = np.hypot(sx - cx, sy - cy)
    far = int(np.argmax(d))
    ang = math.atan2(sy[far] - cy, sx[far] - cx)
    dirs = np.arctan2(sy - cy, sx - cx)
    on_branch = (np.abs(np.angle(np.exp(1j * (dirs - ang)))) < math.radians(30)) & (d > 0.3 * d[far])
    bx, by = sx[on_branch].astype(float), sy[on_branch].astype(float)
    if len(bx) >= 3:
        cov = np.cov(np.stack([bx, by]))
        ev, evec = np.linalg.eigh(cov)
        v = evec[:, 1]
        if v[0] * math.cos(ang) + v[1] * math.sin(ang) < 0:
            v = -v
        return math.atan2(v[1], v[0])
    return ang


def _components(mask: np.ndarray):
    n, labels, stats, _ = component_stats(mask)
    return n, labels, stats


def shape_test_candidates(
    mask: np.ndarray, small: np.ndarray, mode: str, p: RobotDetectionParams, scale: int, dilate: bool
) -> list[RobotCandidate]:
    """Size filter, fill, (dilate) and the paper's shape tests on each component."""
    body_area, _ = _expected_areas_small(p, scale)
    n, labels, stats = _components(mask)
    out = []
    h, w = mask.shape
    pad = 3
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if not p.min_area_ratio * body_area <= area <= p.max_area_ratio * body_area:
            continue
        x0, y0 = max(x - pad, 0), max(y - pad, 0)
        x1, y1 = min(x + bw + pad, w), min(y + bh + pad, h)
        comp = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
        comp = fill_holes(comp)
        if dilate and p.dilate_radius_small > 0:
            comp = cv2.dilate(comp, _disk(p.dilate_radius_small))
        border = x == 0 or y == 0 or x + bw >= w or y + bh >= h
        pts = cv2.findNonZero(comp)
        (cx, cy), rad = cv2.minEnclosingCircle(pts)
        ok = (
            aspect_ratio(comp) < p.max_aspect_ratio
            and p.min_solidity < solidity(comp) < p.max_solidity
            and count_branches(comp) >= p.min_branches
        )
        ic, jc = int(round(cy)), int(round(cx))
        centre_empty = (
            0 <= ic < comp.shape[0]
            and 0 <= jc < comp.shape[1]
            and comp[ic, jc] == 0
            and small[min(y0 + ic, h - 1), min(x0 + jc, w - 1)] > p.body_high
        )
        ok = ok and centre_empty
        if not ok and mode != "intensity":
            continue
        theta = _keyhole_heading(comp, cx, cy, rad, p, scale) if ok else 0.0
        out.append(
            RobotCandidate(
                (x0 + cx + 0.5) * scale - 0.5, (y0 + cy + 0.5) * scale - 0.5, rad * scale, theta, mode, ok, border
            )
        )
    return out


def chamber_seed_candidates(small: np.ndarray, p: RobotDetectionParams, scale: int) -> list[RobotCandidate]:
    """Candidates from bright chambers (no shape test; confirmed by the template)."""
    _, chamber_area = _expected_areas_small(p, scale)
    n, labels, stats = _components(chamber_seed_mask(small, p))
    out = []
    h, w = small.shape
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        border = x == 0 or y == 0 or x + bw >= w or y + bh >= h
        lo = p.seed_min_area_ratio * chamber_area * (0.3 if border else 1.0)
        if not lo <= area <= p.seed_max_area_ratio * chamber_area:
            continue
        comp = (labels[y : y + bh, x : x + bw] == k).astype(np.uint8)
        dist = cv2.distanceTransform(np.pad(comp, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        iy, ix = np.unravel_index(int(np.argmax(dist)), dist.shape)  # chamber centre
        m = cv2.moments(comp, binaryImage=True)
        mx, my = m["m10"] / m["m00"], m["m01"] / m["m00"]
        theta = math.atan2(my - iy, mx - ix)  # the slot pulls the centroid outwards
        out.append(
            RobotCandidate(
                (x + ix + 0.5) * scale - 0.5, (y + iy + 0.5) * scale - 0.5, p.radius_px, theta, "seed", False, border
            )
        )
    return out


def border_candidates(small: np.ndarray, p: RobotDetectionParams, scale: int) -> list[RobotCandidate]:
    """Candidates for robots whose centre may lie outside the image: structure (bright
    body or dark outlines) meeting an image border along a chord of robot size. The
    chord's midpoint gives the centre along the border, its length the distance of the
    centre outside (taken at the mean of root and tip radius); several distances are
    tried by the refinement."""
    g = cv2.GaussianBlur(small, (0, 0), p.gauss_sigma_small)
    r_small = p.radius_px / scale
    depth = int(math.ceil(r_small)) + 3
    r_mid = 0.5 * (p.shape.outer_radius + p.shape.root_radius) / (p.pixel_size_um * scale)
    h, w = small.shape
    out: list[RobotCandidate] = []
    # each border as a strip whose column 0 lies on the border: (strip, to_frame)
    strips = [
        (g[:, :depth], lambda u, v: (u, v), (1.0, 0.0)),
        (g[:, ::-1][:, :depth], lambda u, v: (w - 1 - u, v), (-1.0, 0.0)),
        (g[:depth, :].T, lambda u, v: (v, u), (0.0, 1.0)),
        (g[::-1, :][:depth, :].T, lambda u, v: (v, h - 1 - u), (0.0, -1.0)),
    ]
    for strip, to_frame, inward in strips:
        mask: np.ndarray = ((strip > p.body_low + 0.01) | (strip < 0.9)).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(2))
        n, labels = cv2.connectedComponents(mask, connectivity=8)
        if n <= 1:
            continue
        edge = labels[:, :2]
        for k in range(1, n):
            rows = np.nonzero((edge == k).any(axis=1))[0]
            if len(rows) == 0:
                continue
            chord = float(rows[-1] - rows[0] + 1)
            if not 0.9 * r_small <= chord <= 2.2 * r_small:
                continue
            cols = np.nonzero((labels == k).any(axis=0))[0]
            if cols[-1] >= depth - 1:  # deeper than a robot centred outside: found elsewhere
                continue
            v = 0.5 * (rows[0] + rows[-1])
            u = -math.sqrt(max(r_mid**2 - (0.5 * chord) ** 2, 0.0))
            fx, fy = to_frame(u, v)
            out.append(
                RobotCandidate(
                    (fx + 0.5) * scale - 0.5, (fy + 0.5) * scale - 0.5, p.radius_px, 0.0, "border", False, True, inward
                )
            )
    return out


# ------------------------------------------------------------------ stage 3
@dataclass(frozen=True)
class RobotTemplate:
    """Synthetic cogwheel appearance at heading 0 (camera px) and its polar profile."""

    image: np.ndarray  # (2K+1)^2 float32, centre at (K, K)
    half: int
    radii: np.ndarray  # px
    angles: np.ndarray  # rad, uniform over [0, 2π)
    polar: np.ndarray  # (len(radii), len(angles)), row means removed
    polar_fft_conj: np.ndarray


def _fill_poly(shape: tuple[int, int], pts: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], 1, cv2.LINE_AA, shift=4)
    return m


@lru_cache(maxsize=8)
def robot_template(shape: CogwheelShape, pixel_size_um: float, angle_step_deg: float = 0.5) -> RobotTemplate:
    """The template: bright chamber and slot, slightly bright body, dark outlines."""
    os_ = 4
    r_px = shape.outer_radius / pixel_size_um
    half = int(math.ceil(r_px + 8))
    n = (2 * half + 1) * os_
    c = (n - 1) / 2
    sc = os_ / pixel_size_um
    full = _fill_poly((n, n), shape.outline(1440) * sc + c).astype(np.float32)
    chamber = _fill_poly((n, n), shape.chamber_outline(360) * sc + c).astype(np.float32)
    body = np.clip(full - chamber, 0, 1)
    inside = np.clip(chamber * full, 0, 1)
    grad = cv2.morphologyEx(body, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    line: np.ndarray = cv2.GaussianBlur(grad, (0, 0), 1.2 * os_)
    line /= max(float(line.max()), 1e-6)
    t = 1 + 0.05 * body + 0.18 * inside - 0.45 * line
    t = cv2.resize(t, (2 * half + 1, 2 * half + 1), interpolation=cv2.INTER_AREA).astype(np.float32)
    radii = np.arange(shape.chamber_radius / pixel_size_um + 3, r_px + 4, 1.0)
    n_ang = int(round(360 / angle_step_deg))
    angles = np.arange(n_ang) * (2 * math.pi / n_ang)
    polar = polar_samples(t, half, half, radii, angles)
    polar -= polar.mean(axis=1, keepdims=True)
    return RobotTemplate(t, half, radii, angles, polar, np.conj(np.fft.rfft(polar, axis=1)))


@lru_cache(maxsize=64)
def polar_offsets(radii_key: tuple, n_ang: int) -> tuple[np.ndarray, np.ndarray]:
    """``(r cos a, r sin a)`` for every radius (rows) and ``n_ang`` even angles (columns), px,
    float32: the sampling grid of a polar profile (cached per radii and angle count)."""
    radii = np.asarray(radii_key)
    a = np.arange(n_ang) * (2 * math.pi / n_ang)
    return (
        (radii[:, None] * np.cos(a)[None]).astype(np.float32),
        (radii[:, None] * np.sin(a)[None]).astype(np.float32),
    )


def polar_samples(image: np.ndarray, cx: float, cy: float, radii: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Bilinear samples ``image(cx + r cos a, cy + r sin a)`` as (radii, angles), float32
    (outside the image: 1.0)."""
    ox, oy = polar_offsets(tuple(float(r) for r in radii), len(angles))
    return cv2.remap(
        image,
        ox + np.float32(cx),
        oy + np.float32(cy),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=1.0,
    )


def _subpixel_peak(res: np.ndarray, x0: float, y0: float) -> tuple[float, float, float]:
    """The best match of a correlation map, refined to a fraction of a pixel by a parabola
    through its neighbours in x and in y: ``(x0 + column, y0 + row, score)``."""
    _, score, _, (jx, jy) = cv2.minMaxLoc(res)
    dx = dy = 0.0
    if 0 < jx < res.shape[1] - 1:
        dx = _parabolic_peak(res[jy, jx - 1], res[jy, jx], res[jy, jx + 1])
    if 0 < jy < res.shape[0] - 1:
        dy = _parabolic_peak(res[jy - 1, jx], res[jy, jx], res[jy + 1, jx])
    return x0 + jx + dx, y0 + jy + dy, float(score)


def _parabolic_peak(ym: float, y0: float, yp: float) -> float:
    den = ym - 2 * y0 + yp
    return 0.0 if abs(den) < 1e-12 else float(np.clip(0.5 * (ym - yp) / den, -0.5, 0.5))


def refine_heading(norm: np.ndarray, x: float, y: float, tpl: RobotTemplate) -> float:
    """Heading (rad) from the circular correlation of the polar profile about ``(x, y)``
    with the template's (summed over the radii: one inverse transform of the summed
    cross-spectra)."""
    prof = polar_samples(norm, x, y, tpl.radii, tpl.angles)
    prof -= prof.mean(axis=1, keepdims=True)
    corr = np.fft.irfft((np.fft.rfft(prof, axis=1) * tpl.polar_fft_conj).sum(axis=0), n=prof.shape[1])
    k = int(np.argmax(corr))
    n = len(corr)
    dk = _parabolic_peak(corr[(k - 1) % n], corr[k], corr[(k + 1) % n])
    return float(np.angle(np.exp(1j * (k + dk) * 2 * math.pi / n)))


def rotated_template(tpl: RobotTemplate, theta: float) -> np.ndarray:
    """The template image rotated to heading ``theta`` (y down, so +θ is clockwise)."""
    c = float(tpl.half)
    m = cv2.getRotationMatrix2D((c, c), -math.degrees(theta), 1.0)
    return cv2.warpAffine(
        tpl.image, m, tpl.image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0
    )


def refine_centre(
    norm: np.ndarray, x: float, y: float, theta: float, tpl: RobotTemplate, search: int
) -> tuple[float, float, float]:
    """Centre ``(x, y)`` px and NCC score of the template at heading ``theta`` matched
    within ``±search`` px of ``(x, y)``."""
    t = rotated_template(tpl, theta)
    win, x0, y0 = window(norm, x, y, tpl.half + search)
    res = cv2.matchTemplate(win, t, cv2.TM_CCOEFF_NORMED)
    return _subpixel_peak(res, x0 + tpl.half, y0 + tpl.half)


def _corr(image: np.ndarray, t: np.ndarray) -> np.ndarray:
    return cv2.matchTemplate(image, t, cv2.TM_CCORR)


def refine_centre_visible(
    norm: np.ndarray, x: float, y: float, theta: float, tpl: RobotTemplate, search: int
) -> tuple[float, float, float]:
    """Like :func:`refine_centre`, but the normalised cross-correlation is taken over
    the template pixels that fall inside the image only (a robot cut by the border:
    the padding outside would otherwise bias the peak and dilute the score)."""
    t = rotated_template(tpl, theta).astype(np.float32)
    half = tpl.half + search
    win, x0, y0 = window(norm, x, y, half, fill=0.0)
    h, w = norm.shape
    m = np.zeros(win.shape, np.float32)
    m[max(-y0, 0) : min(h - y0, win.shape[0]), max(-x0, 0) : min(w - x0, win.shape[1])] = 1.0
    win = win.astype(np.float32) * m
    n = _corr(m, np.ones_like(t))
    st = _corr(m, t)
    stt = _corr(m, t * t)
    si = _corr(win, np.ones_like(t))
    sii = _corr(win * win, np.ones_like(t))
    sit = _corr(win, t)
    nn = np.maximum(n, 1.0)
    cov = sit - si * st / nn
    var = np.maximum(stt - st * st / nn, 1e-9) * np.maximum(sii - si * si / nn, 1e-9)
    res = (cov / np.sqrt(var)).astype(np.float32)
    res[n < 0.2 * t.size] = -1.0  # too little of the template inside the image
    return _subpixel_peak(res, x0 + tpl.half, y0 + tpl.half)


def refine_pose(
    norm: np.ndarray,
    x: float,
    y: float,
    theta: float | None,
    p: RobotDetectionParams,
    search: int | None = None,
    iterations: int = 2,
) -> tuple[float, float, float, float]:
    """Refined ``(x, y, theta, score)`` from a coarse pose (full-resolution frame)."""
    tpl = robot_template(p.shape, p.pixel_size_um, p.angle_step_deg)
    s = p.search_px if search is None else search
    score = 0.0
    step = s
    for i in range(iterations + 3):
        theta = refine_heading(norm, x, y, tpl)
        h, w = norm.shape
        half = tpl.half + step + 1
        if x - half < 0 or y - half < 0 or x + half >= w or y + half >= h:
            nx, ny, score = refine_centre_visible(norm, x, y, theta, tpl, step)
        else:
            nx, ny, score = refine_centre(norm, x, y, theta, tpl, step)
        moved = max(abs(nx - x), abs(ny - y))
        x, y = nx, ny
        # a peak on the edge of the search window (a coarse start far off, e.g. a chamber
        # seed pulled aside by carried spheres) is followed further; else narrow down
        if i >= iterations - 1 and moved < step - 0.75:
            break
        step = s if moved >= step - 0.75 else 2
    theta = refine_heading(norm, x, y, tpl)
    return x, y, theta, score


# ------------------------------------------------------------------ top level
def robot_candidates(prep: PreparedFrame, p: RobotDetectionParams) -> list[RobotCandidate]:
    """Stage 1 and 2: candidates from the three sources, shape-test passers first."""
    small = prep.small
    cands = shape_test_candidates(intensity_mode_mask(small, p), small, "intensity", p, prep.scale, True)
    cands += shape_test_candidates(edge_mode_mask(small, p), small, "edges", p, prep.scale, False)
    cands += chamber_seed_candidates(small, p, prep.scale)
    cands.sort(key=lambda c: (not c.passed_tests, c.mode == "seed"))
    return cands + border_candidates(small, p, prep.scale)


def _is_cut(x: float, y: float, r: float, shape: tuple[int, int]) -> bool:
    h, w = shape
    return x - r < -0.5 or y - r < -0.5 or x + r > w - 0.5 or y + r > h - 0.5


def visible_fraction(x: float, y: float, r: float, shape: tuple[int, int]) -> float:
    """Fraction of the disc of radius ``r`` at ``(x, y)`` inside the image (sampled)."""
    h, w = shape
    k = np.linspace(-1, 1, 21)
    u, v = np.meshgrid(k, k)
    disc = u**2 + v**2 <= 1
    px, py = x + r * u[disc], y + r * v[disc]
    inside = (px >= -0.5) & (px <= w - 0.5) & (py >= -0.5) & (py <= h - 0.5)
    return float(inside.mean())


def _border_robot(norm: np.ndarray, c: RobotCandidate, p: RobotDetectionParams) -> Robot | None:
    """Best pose of a border-chord candidate over a few starting distances of the centre
    from the border (outside to just inside), or None if the evidence is too weak."""
    r = p.radius_px
    h, w = norm.shape
    starts = [(c.x, c.y)]
    for u in (-0.35 * r, -0.15 * r, 0.05 * r):
        if c.inward[0]:
            starts.append((u if c.inward[0] > 0 else w - 1 - u, c.y))
        else:
            starts.append((c.x, u if c.inward[1] > 0 else h - 1 - u))
    best = None
    for sx, sy in starts:  # the seed's own point first; the others only if it matches poorly
        pose = refine_pose(norm, sx, sy, None, p)
        if best is None or pose[3] > best[3]:
            best = pose
        if best[3] > 0.7:  # clearly a robot: no need to try the other starts
            break
    assert best is not None  # there is a start
    x, y, th, score = best
    lim = p.border_max_outside * r
    if not (-lim <= x <= w - 1 + lim and -lim <= y <= h - 1 + lim):
        return None
    if not _is_cut(x, y, r, norm.shape):
        return None  # a whole robot is found by the other sources
    need = p.border_score if visible_fraction(x, y, r, norm.shape) >= 1 / 3 else p.border_small_score
    if score < need:
        return None
    return Robot(float(x), float(y), float(r), float(th), cut_by_border=True, score=float(score))


def _refine_candidate(norm: np.ndarray, c: RobotCandidate, p: RobotDetectionParams):
    """Refined pose and score. A chamber seed is only roughly at
    the centre (a carried sphere splits the bright chamber and pulls the seed aside), so
    seeds are refined from their own point and from points round it half a chamber
    radius away, keeping the best match."""
    if c.passed_tests or c.mode != "seed" or c.touches_border:
        return refine_pose(norm, c.x, c.y, c.theta if c.passed_tests else None, p)
    step = 0.5 * p.shape.chamber_radius / p.pixel_size_um
    starts = [(c.x, c.y)] + [(c.x + step * math.cos(a), c.y + step * math.sin(a)) for a in np.arange(6) * (math.pi / 3)]
    best = None
    for sx, sy in starts:  # the seed's own point first; the others only if it matches poorly
        pose = refine_pose(norm, sx, sy, None, p)
        if best is None or pose[3] > best[3]:
            best = pose
        if pose[3] >= p.seed_clear_score:  # a clear match: no need to look further
            break
    return best


def detect_robots(prep: PreparedFrame, params: RobotDetectionParams = RobotDetectionParams()) -> list[Robot]:
    """Robots in a prepared frame (camera px, heading rad through the chamber opening)."""
    p = params
    r = p.radius_px
    found: list[Robot] = []
    for c in robot_candidates(prep, p):
        if any(math.hypot(c.x - f.x, c.y - f.y) < p.merge_distance_ratio * r for f in found):
            continue
        if c.mode == "border":
            robot = _border_robot(prep.norm, c, p)
            if robot is not None and not any(
                math.hypot(robot.x - f.x, robot.y - f.y) < p.merge_distance_ratio * r for f in found
            ):
                found.append(
                    Robot(
                        robot.x,
                        robot.y,
                        robot.radius,
                        robot.theta,
                        id=len(found),
                        cut_by_border=True,
                        score=robot.score,
                    )
                )
            continue
        x, y, th, score = _refine_candidate(prep.norm, c, p)
        # The match may move a seed by up to a chamber radius (the seed can sit anywhere in
        # the chamber); other candidates only by the search window.
        inner_seed = c.mode == "seed" and not c.passed_tests and not c.touches_border
        reach = 2 * p.search_px + (p.shape.chamber_radius / p.pixel_size_um if inner_seed else 0.0)
        if math.hypot(x - c.x, y - c.y) > reach:
            continue
        need = p.min_score if c.passed_tests else p.seed_score
        cut = _is_cut(x, y, r, prep.norm.shape)
        if cut:
            need *= 0.6
        if score < need:
            continue
        if any(math.hypot(x - f.x, y - f.y) < p.merge_distance_ratio * r for f in found):
            continue
        found.append(
            Robot(float(x), float(y), float(r), float(th), id=len(found), cut_by_border=cut, score=float(score))
        )
    return found
