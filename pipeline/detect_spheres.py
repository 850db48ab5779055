"""Microsphere detection (seed paper II.C.2): size, roundness, contour intensity, ring shape.

Whole frame: Gaussian smoothing, Scharr gradient magnitude, (optional CLAHE), two
hysteresis thresholds — the higher keeps sphere-like structures, the lower keeps all
structures (returned for debris detection). The high mask is closed, filled, opened,
size-filtered, and components whose skeleton is too long for a round object are dropped.
Components holding several bright cores (touching spheres) are split at the cores.

Per candidate (a small window about its core): slight Gaussian smoothing, inverse Otsu
binarisation, fill, invert -> outer area; Otsu of the filled part -> bright centre and
dark ring. The ring's skeleton must be one 8-connected component with two contours
(inner and outer) and no branch end points, and the ring must be darker than both the
centre and the surround (also sector by sector, so a touching neighbour or debris on one
side cannot pass for a surround). A vectorised pre-screen (the sector condition alone,
with slack) skips the candidates that cannot pass.

Then the population search (:mod:`pipeline.detect_spheres_population`): every sphere
alike to the frame's own sphere population, whatever its look; and, only when both
found fewer than 3 spheres, the matched-profile search
(:mod:`pipeline.detect_spheres_profile`) as a last resort.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from oetdm.pipeline.detect_prep import PreparedFrame, window
from oetdm.pipeline.detect_spheres_population import PopulationSphereParams, find_population_spheres
from oetdm.pipeline.detect_spheres_profile import ProfileSphereParams, find_profile_spheres
from oetdm.pipeline.frames import DEFAULT_PIXEL_SIZE_UM
from oetdm.pipeline.masks import component_stats, dark_sectors, fill_holes, hysteresis
from oetdm.pipeline.median import median
from oetdm.pipeline.otsu import threshold_otsu
from oetdm.pipeline.scene import Robot, Target
from skimage.morphology import skeletonize


@dataclass(frozen=True)
class SphereDetectionParams:
    """Thresholds of microsphere detection (gradient in relative transmission per px,
    lengths camera px unless marked)."""

    radius_um: float = 5.0
    pixel_size_um: float = DEFAULT_PIXEL_SIZE_UM
    gauss_sigma: float = 0.8
    clahe_clip: float = 0.0  # 0: off (the flat field already equalises)
    high_low: float = 0.05  # hysteresis for sphere structures
    high_high: float = 0.09
    low_low: float = 0.018  # hysteresis for all structures (debris)
    low_high: float = 0.035
    min_area: int = 12  # filled high-mask component, px²
    max_area: int = 400
    max_skeleton_px: int = 14
    # The seed level. Every local maximum of the smoothed frame above ``core_floor`` (relative
    # to the flat-fielded substrate, not scaled) seeds a candidate; a ring-test sphere is
    # kept when its core is above the frame's level: ``core_level`` (scaled) or, when at
    # least ``core_min_population`` spheres passed, the lower min(core_level, median core
    # of the passers - max(core_mad_factor x 1.48 MAD, core_margin)). A fixed level
    # assumed a look: a blurred or index-matched sphere's core is no brighter than the
    # substrate (random draw 8042: 0.92-0.95, the level 0.952).
    core_level: float = 0.97
    core_floor: float = 0.5
    core_min_population: int = 3
    core_mad_factor: float = 4.0
    core_margin: float = 0.05
    window_half: int = 6
    ring_max_radius: float = 5.0  # px: ring test inside this disc
    min_ring_contrast: float = 0.06  # ring darker than centre and surround by this
    min_sectors: int = 6  # of 8 sectors with a ring darker than the surround
    min_filled_area: int = 10
    max_filled_area: int = 90
    min_roundness: float = 0.55  # 4πA/P² of the filled disc
    # Multiplies every contrast threshold above (gradient hysteresis, ring contrast, the
    # core's brightness above 1 - 0.03): weak rings (defocus, index matching, faint
    # illumination) need less than the paper's strong in-focus lensing. Fitted per rig
    # by ``oetdm detect tune``.
    contrast_scale: float = 0.6
    noise_factor_low: float = 2.5  # structure threshold >= this x the frame's median gradient
    noise_factor_high: float = 4.0  # sphere threshold >= this x the frame's median gradient
    # second search: every sphere alike to the frame's sphere population (any look)
    population: PopulationSphereParams = field(default_factory=PopulationSphereParams)
    # last resort, only when the two searches above found fewer than
    # ``profile.min_population`` spheres: the matched-profile search with its
    # disc-and-halo mode (a defocused frame whose spheres the debris specks outnumber)
    profile: ProfileSphereParams = field(default_factory=ProfileSphereParams)
    # sphere radius of the population and profile searches, px (None: ``radius_px``);
    # :meth:`at_scale` keeps it nominal for spheres smaller than nominal
    search_radius: float | None = None

    def scaled(self) -> SphereDetectionParams:
        """The thresholds with ``contrast_scale`` applied (and the scale reset to 1)."""
        k = self.contrast_scale
        if k == 1.0:
            return self
        return replace(
            self,
            high_low=self.high_low * k,
            high_high=self.high_high * k,
            min_ring_contrast=self.min_ring_contrast * k,
            core_level=1 - (1 - self.core_level) * k - (0.03 if k < 1 else 0.0),
            contrast_scale=1.0,
        )

    @property
    def radius_px(self) -> float:
        return self.radius_um / self.pixel_size_um

    @property
    def search_radius_px(self) -> float:
        """The sphere radius of the population and profile searches, px."""
        return self.radius_px if self.search_radius is None else self.search_radius

    def at_scale(self, scale: float) -> SphereDetectionParams:
        """These parameters for a frame whose objects appear ``scale`` x their nominal
        size in px (true px per nominal px: the nominal pixel size over the true one):
        the sphere radius and every size in px of the ring test (window, ring disc,
        component and filled areas, skeleton length) scaled. The population and profile
        searches (their lengths in sphere radii) take the scaled radius only when it is
        larger than nominal: a blurred sphere's disc does not shrink with the sphere (the
        PSF in px is the camera's), and on the tuning draws blurred populations smaller
        than nominal were lost at the scaled radius (random 8043, 8050, 8064)."""
        if scale == 1.0:
            return self
        a = scale * scale
        return replace(
            self,
            search_radius=None if scale > 1.0 else self.search_radius_px,
            pixel_size_um=self.pixel_size_um / scale,
            window_half=max(int(round(self.window_half * scale)), 4),
            ring_max_radius=self.ring_max_radius * scale,
            min_area=int(round(self.min_area * a)),
            max_area=int(round(self.max_area * a)),
            max_skeleton_px=int(round(self.max_skeleton_px * scale)),
            min_filled_area=int(round(self.min_filled_area * a)),
            max_filled_area=int(round(self.max_filled_area * a)),
        )


@dataclass
class SphereMasks:
    """Intermediate masks kept for debris detection (uint8, full frame)."""

    low: np.ndarray
    smoothed: np.ndarray
    spread: float = 0.0  # robust spread (1.48 MAD) of ``smoothed``: the frame's own noise and texture


def gradient_magnitude(norm: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed image and its Scharr gradient magnitude (per px), float32."""
    g = cv2.GaussianBlur(norm, (0, 0), sigma)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0, scale=1 / 32)
    gy = cv2.Scharr(g, cv2.CV_32F, 0, 1, scale=1 / 32)
    return g, cv2.magnitude(gx, gy)


def _apply_clahe(mag: np.ndarray, clip: float) -> np.ndarray:
    top = 0.5
    u8 = cv2.convertScaleAbs(mag, alpha=255 / top)
    eq = cv2.createCLAHE(clipLimit=clip, tileGridSize=(16, 16)).apply(u8)
    return eq.astype(np.float32) * (top / 255)


def sphere_candidate_points(g: np.ndarray, high: np.ndarray, p: SphereDetectionParams) -> list[tuple[float, float]]:
    """Core positions ``(x, y)`` of round high-mask components (split at bright cores)."""
    k3 = np.ones((3, 3), np.uint8)
    m = cv2.morphologyEx(high, cv2.MORPH_CLOSE, k3)
    n, labels, stats, _ = component_stats(m)
    out: list[tuple[float, float]] = []
    h, w = m.shape
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        x0, y0, x1, y1 = max(x - 1, 0), max(y - 1, 0), min(x + bw + 1, w), min(y + bh + 1, h)
        if area > 4 * p.max_area or bw > 40 or bh > 40:
            out += _ringed_peaks(g[y0:y1, x0:x1], labels[y0:y1, x0:x1] == k, x0, y0, p)
            continue
        comp = fill_holes(labels[y0:y1, x0:x1] == k)
        comp = cv2.morphologyEx(comp, cv2.MORPH_OPEN, k3)
        a = int(np.count_nonzero(comp))
        if a < p.min_area:
            continue
        gw = g[y0:y1, x0:x1]
        # bright cores: local maxima of the smoothed image inside the component
        dil = cv2.dilate(gw, k3)
        peaks = (gw >= dil) & (gw > p.core_floor) & (comp > 0)
        py, px = np.nonzero(peaks)
        if len(px) == 0:
            continue
        if a > p.max_area * len(px):
            continue
        if len(px) == 1 and np.count_nonzero(skeletonize(comp.astype(bool))) > p.max_skeleton_px:
            continue
        for yy, xx in zip(py, px):
            out.append((float(x0 + xx), float(y0 + yy)))
    return out


def _ringed_peaks(
    gw: np.ndarray, comp: np.ndarray, x0: int, y0: int, p: SphereDetectionParams
) -> list[tuple[float, float]]:
    """Bright cores with a darker ring round them inside a large component (a sphere
    touching debris or a robot), ``(x, y)``."""
    k3 = np.ones((3, 3), np.uint8)
    k7 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    peaks = (gw >= cv2.dilate(gw, k3)) & (gw > p.core_floor) & comp
    peaks &= gw - cv2.erode(gw, k7) > 2 * p.min_ring_contrast + 0.1
    py, px = np.nonzero(peaks)
    return [(float(x0 + a), float(y0 + b)) for a, b in zip(px, py)]


def _subpixel_centre(win: np.ndarray, ring: np.ndarray, c: int) -> tuple[float, float]:
    """Centre of the dark ring (intensity-weighted centroid of its darkness), window px."""
    wts = np.where(ring > 0, np.maximum(1.0 - win, 0.0), 0.0)
    s = float(wts.sum())
    if s <= 0:
        return float(c), float(c)
    ys, xs = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    return float((wts * xs).sum() / s), float((wts * ys).sum() / s)


@dataclass(frozen=True)
class _RingGeometry:
    """The fixed masks of :func:`ring_test`'s window (offsets ``-c..c`` px)."""

    yy: np.ndarray
    xx: np.ndarray
    rr: np.ndarray
    disc: np.ndarray  # within the ring's largest radius
    sectors: tuple[tuple[np.ndarray, np.ndarray], ...]  # (ring, surround) of each non-empty sector
    ins: np.ndarray  # the sectors' ring masks stacked, uint8 (for :func:`dark_sectors`)
    out: np.ndarray  # ... and their surround masks


@functools.lru_cache(maxsize=16)
def _ring_geometry(c: int, ring_max_radius: float, radius_px: float) -> _RingGeometry:
    """:class:`_RingGeometry` for a window half-width ``c`` (cached: a tracked chamber
    tests some thirty candidates a frame, and the masks took a good part of each test)."""
    yy, xx = np.mgrid[-c : c + 1, -c : c + 1]
    rr = np.hypot(xx, yy)
    sector = ((np.arctan2(yy, xx) + math.pi) / (2 * math.pi) * 8).astype(int) % 8
    sectors = []
    for s in range(8):
        ins = (sector == s) & (rr >= 1.2) & (rr <= radius_px + 0.3)
        out = (sector == s) & (rr > radius_px + 1.2) & (rr <= c)
        if ins.any() and out.any():
            sectors.append((ins, out))
    ins = np.array([a for a, _ in sectors], np.uint8).reshape(-1, 2 * c + 1, 2 * c + 1)
    out = np.array([b for _, b in sectors], np.uint8).reshape(-1, 2 * c + 1, 2 * c + 1)
    geo = _RingGeometry(yy, xx, rr, rr <= ring_max_radius, tuple(sectors), ins, out)
    for a in (geo.yy, geo.xx, geo.rr, geo.disc, geo.ins, geo.out, *(m for pair in sectors for m in pair)):
        a.setflags(write=False)
    return geo


def ring_test(
    norm: np.ndarray, x: float, y: float, p: SphereDetectionParams, neighbour: tuple[float, float] | None = None
) -> tuple[bool, float, float]:
    """The paper's per-candidate ring-shape and contour-intensity tests about ``(x, y)``;
    returns ``(ok, x, y)`` with a sub-pixel centre. With ``neighbour`` (the core of a
    touching sphere), the pixels nearer to that core than to ``(x, y)`` are replaced by
    clear substrate first, so the neighbour's ring does not merge with this one."""
    c = p.window_half
    win, x0, y0 = window(norm, x, y, c)
    win = cv2.GaussianBlur(win, (0, 0), 0.5)
    geo = _ring_geometry(c, float(p.ring_max_radius), float(p.radius_px))
    yy, xx, rr, disc = geo.yy, geo.xx, geo.rr, geo.disc
    if neighbour is not None:
        nx, ny = neighbour[0] - (x0 + c), neighbour[1] - (y0 + c)
        cx0, cy0 = x - (x0 + c), y - (y0 + c)
        nearer = np.hypot(xx - nx, yy - ny) < np.hypot(xx - cx0, yy - cy0) - 0.25
        win = np.where(nearer, np.float32(1.0), win).astype(np.float32)
    vals = win[disc]
    try:
        t = threshold_otsu(vals)
    except ValueError:
        return False, x, y
    dark = ((win < t) & disc).astype(np.uint8)
    filled = fill_holes(dark)
    if not filled[c, c]:
        return False, x, y
    n, lab = cv2.connectedComponents(filled, connectivity=8)
    filled = (lab == lab[c, c]).astype(np.uint8)
    area = int(filled.sum())
    if not p.min_filled_area <= area <= p.max_filled_area:
        return False, x, y
    cnts, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perim = cv2.arcLength(cnts[0], True)
    if perim <= 0 or 4 * math.pi * area / perim**2 < p.min_roundness:
        return False, x, y
    inside = filled.astype(bool)
    ivals = win[inside]
    try:
        t2 = threshold_otsu(ivals)
    except ValueError:
        return False, x, y
    centre = inside & (win >= t2)
    ring = (inside & ~centre).astype(np.uint8)
    outer = ~inside & (rr <= c)
    if not centre[c - 1 : c + 2, c - 1 : c + 2].any() or not outer.any():
        return False, x, y
    # ring skeleton: one component, two contours (one hole), no branch end points
    n_r, _ = cv2.connectedComponents(ring, connectivity=8)
    if n_r != 2:
        return False, x, y
    cnts, hier = cv2.findContours(ring, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if len(cnts) != 2:
        return False, x, y
    skel = skeletonize(ring.astype(bool)).astype(np.uint8)
    nb = cv2.filter2D(skel, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT)
    if np.count_nonzero((skel == 1) & (nb <= 2)):
        return False, x, y
    ring_mean = float(win[ring > 0].mean())
    if not (
        ring_mean + p.min_ring_contrast < float(win[centre].mean())
        and ring_mean + p.min_ring_contrast < float(win[outer].mean())
    ):
        return False, x, y
    # contour intensity all round: ring minimum darker than the surround in each sector
    if dark_sectors(win, geo.ins, geo.out, np.float32(p.min_ring_contrast)) < p.min_sectors:
        return False, x, y
    cx, cy = _subpixel_centre(win, ring, c)
    return True, x0 + cx, y0 + cy


def sector_prescreen(
    norm: np.ndarray,
    points: np.ndarray,
    p: SphereDetectionParams,
    slack: float = 0.5,
    neighbours: np.ndarray | None = None,
    blurred: np.ndarray | None = None,
) -> np.ndarray:
    """A necessary condition of :func:`ring_test`, for all candidates at once: in at
    least ``min_sectors`` of 8 sectors the ring's darkest pixel is below the sector's
    surround median by ``slack`` x the ring contrast (the slack covers the window-edge
    blur of the exact test). ``points``: n x 2 ``(x, y)``; ``neighbours`` (n x 2): the
    touching neighbour of each test, whose side of the window is clear substrate there
    as in :func:`ring_test`; ``blurred``: ``norm`` smoothed by 0.5 px, if made already."""
    c = p.window_half
    if len(points) == 0:
        return np.zeros(0, bool)
    g = cv2.GaussianBlur(norm, (0, 0), 0.5) if blurred is None else blurred
    yy, xx = np.mgrid[-c : c + 1, -c : c + 1]
    rr = np.hypot(xx, yy)
    sector = ((np.arctan2(yy, xx) + math.pi) / (2 * math.pi) * 8).astype(int) % 8
    h, w = g.shape
    ix = np.round(points[:, 0]).astype(np.int64)
    iy = np.round(points[:, 1]).astype(np.int64)
    px, py = ix[:, None] + xx.ravel()[None], iy[:, None] + yy.ravel()[None]
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    # one gather: n x window, clear substrate (1.0) outside the frame
    win = np.where(inside, g[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)], np.float32(1.0))
    if neighbours is not None:
        nx, ny = neighbours[:, 0] - ix, neighbours[:, 1] - iy
        cx0, cy0 = points[:, 0] - ix, points[:, 1] - iy
        xf, yf = xx.ravel()[None], yy.ravel()[None]
        nearer = np.hypot(xf - nx[:, None], yf - ny[:, None]) < np.hypot(xf - cx0[:, None], yf - cy0[:, None]) - 0.25
        win = np.where(nearer, np.float32(1.0), win)
    good = np.zeros(len(points), np.int64)
    rad = p.radius_px
    for k in range(8):
        ins = ((sector == k) & (rr >= 1.2) & (rr <= rad + 0.3)).ravel()
        out = ((sector == k) & (rr > rad + 1.2) & (rr <= c)).ravel()
        if not ins.any() or not out.any():
            continue
        ring_min = win[:, ins].min(axis=1)
        sur = np.median(win[:, out], axis=1)
        good += ring_min + slack * p.min_ring_contrast < sur
    return good >= p.min_sectors


def touching_retries(pts: np.ndarray, radius_px: float) -> list[np.ndarray]:
    """Per candidate, the (at most two) nearest other candidates 1.4-2.8 radii away, in
    order: the touching neighbours :func:`detect_spheres` tries when the plain ring test
    fails."""
    out = []
    for x, y in pts:
        d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
        near = np.nonzero((d > 1.4 * radius_px) & (d < 2.8 * radius_px))[0]
        out.append(near[np.argsort(d[near])][:2])
    return out


def ring_score(g: np.ndarray, x: float, y: float, p: SphereDetectionParams) -> float:
    """Confidence in [0, 1] of a sphere that passed the ring test: the depth of its
    darkest ring pixel below the brighter of core and surround (smoothed frame), over
    0.3 (a strong in-focus ring)."""
    c = p.window_half
    win, x0, y0 = window(g, x, y, c)
    yy, xx = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    rr = np.hypot(xx - (x - x0), yy - (y - y0))
    ring = (rr >= 0.5 * p.radius_px) & (rr <= p.radius_px + 1)
    outside = rr > p.radius_px + 1.5
    core = rr < 1.0
    if not ring.any() or not outside.any():
        return 0.0
    top = max(float(np.median(win[outside])), float(win[core].max()) if core.any() else 0.0)
    return float(np.clip((top - float(win[ring].min())) / 0.3, 0.0, 1.0))


def chamber_candidate_points(
    g: np.ndarray, robots: list[Robot], p: SphereDetectionParams, chamber_radius_px: float
) -> list[tuple[float, float]]:
    """Bright local maxima inside robots' chambers (spheres being carried), ``(x, y)``."""
    out: list[tuple[float, float]] = []
    k3 = np.ones((3, 3), np.uint8)
    half = int(math.ceil(chamber_radius_px))
    for r in robots:
        win, x0, y0 = window(g, r.x, r.y, half)
        yy, xx = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
        inside = np.hypot(xx - (r.x - x0), yy - (r.y - y0)) < chamber_radius_px - p.radius_px
        level = float(np.median(win[inside])) if inside.any() else 1.0
        peaks = (win >= cv2.dilate(win, k3)) & inside & (win > level + 0.04)
        py, px = np.nonzero(peaks)
        out += [(float(x0 + a), float(y0 + b)) for a, b in zip(px, py)]
    return out


def frame_core_level(cores: list[float], p: SphereDetectionParams) -> float:
    """The frame's seed level (smoothed core brightness relative to the substrate) from
    the cores of its ring-test spheres: ``p.core_level`` with fewer than
    ``p.core_min_population`` of them, else min(core_level, median - max(core_mad_factor
    x 1.48 MAD, core_margin)). A look whose spheres all have bright cores keeps the fixed
    level (a darker-cored passer among them is atypical); a look whose cores are dim
    lowers it to them."""
    if len(cores) < p.core_min_population:
        return p.core_level
    c = np.asarray(cores, np.float64)
    med = float(np.median(c))
    mad = 1.4826 * float(np.median(np.abs(c - med)))
    return min(p.core_level, med - max(p.core_mad_factor * mad, p.core_margin))


@functools.lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's view of the loaded BLAS (scikit-learn's dependency), made once."""
    from threadpoolctl import ThreadpoolController  # type: ignore[import-untyped]  # no stubs

    return ThreadpoolController()


def detect_spheres(
    prep: PreparedFrame,
    params: SphereDetectionParams = SphereDetectionParams(),
    robots: list[Robot] | tuple[Robot, ...] = (),
    chamber_radius_px: float = 26.0,
) -> tuple[list[Target], SphereMasks]:
    """Microspheres (camera px) and the low-threshold structure mask for debris.
    ``robots`` (already detected) are searched for spheres in their chambers."""
    p = params.scaled()
    g, mag = gradient_magnitude(prep.norm, p.gauss_sigma)
    if p.clahe_clip > 0:
        mag = _apply_clahe(mag, p.clahe_clip)
    # thresholds from the frame's own statistics: never below a few times the typical
    # gradient of the frame (noise and substrate texture of a rig we have not seen)
    sub_mag = mag[::4, ::4]
    floor = float(median(sub_mag))
    high = hysteresis(
        mag > max(p.high_low, p.noise_factor_high * floor), mag > max(p.high_high, p.noise_factor_high * 1.6 * floor)
    )
    low = hysteresis(
        mag > max(p.low_low, p.noise_factor_low * floor), mag > max(p.low_high, p.noise_factor_low * 1.6 * floor)
    )
    sub_g = g[::4, ::4]
    spread = 1.4826 * float(median(np.abs(sub_g - median(sub_g))))
    targets: list[Target] = []
    seeded = sphere_candidate_points(g, high, p)
    points = seeded + chamber_candidate_points(g, list(robots), p, chamber_radius_px)
    pts = np.array(points, np.float64).reshape(-1, 2)
    # the smoothed core of each seeded candidate (local maxima at whole px); a chamber's
    # candidates are not held to the seed level
    cores = [float(g[int(y), int(x)]) for x, y in seeded] + [math.inf] * (len(points) - len(seeded))
    blurred = cv2.GaussianBlur(prep.norm, (0, 0), 0.5) if len(pts) else None
    maybe = sector_prescreen(prep.norm, pts, p, blurred=blurred)
    # touching pair: two bright cores about one diameter apart in one structure; each
    # such retry is prescreened too, with the neighbour's side cleared as the test does
    retries = touching_retries(pts, p.radius_px)
    pair_k = np.array([k for k, r in enumerate(retries) for _ in r], np.int64)
    pair_j = np.concatenate([*retries, np.zeros(0, np.int64)]).astype(np.int64)
    pair_ok = sector_prescreen(prep.norm, pts[pair_k], p, neighbours=pts[pair_j], blurred=blurred)
    maybe_pair = {(int(k), int(j)): bool(v) for k, j, v in zip(pair_k, pair_j, pair_ok)}
    passed: list[tuple[float, float, float]] = []  # (x, y, smoothed core) of ring-test spheres
    for k, (x, y) in enumerate(points):
        ok, sx, sy = ring_test(prep.norm, x, y, p) if maybe[k] else (False, x, y)
        if not ok:
            for j in retries[k]:
                if not maybe_pair[(k, int(j))]:
                    continue
                ok, sx, sy = ring_test(prep.norm, x, y, p, tuple(pts[j]))
                if ok:
                    break
        if ok:
            passed.append((sx, sy, cores[k]))
    level = frame_core_level([c for _, _, c in passed if c < math.inf], p)
    for sx, sy, core in passed:
        if core <= level:
            continue
        if any(math.hypot(sx - t.x, sy - t.y) < 1.2 * p.radius_px for t in targets):
            continue
        targets.append(Target(sx, sy, p.radius_px, id=len(targets), score=ring_score(g, sx, sy, p)))
    if p.population.enabled:
        seeds = [(t.x, t.y) for t in targets]
        bodies = [(r.x, r.y, 0.5 * r.radius, 1.1 * r.radius) for r in robots]
        discs = [(r.x, r.y, 1.1 * r.radius) for r in robots]
        # its matrix products are small: BLAS threads cost more than they give, and far
        # more on a shared machine (median 0.68 -> 0.52 s per frame at load 3.5)
        with _blas_controller().limit(limits=1, user_api="blas"):
            found = find_population_spheres(
                prep.norm, p.search_radius_px, p.population, seeds, bodies, discs, prep.half
            )
        for t in found:
            targets.append(replace(t, id=len(targets)))
    if p.profile.enabled and len(targets) < p.profile.min_population:
        known = [(t.x, t.y) for t in targets]
        with _blas_controller().limit(limits=1, user_api="blas"):
            found = find_profile_spheres(prep.norm, p.search_radius_px, p.profile, known)
        for t in found:
            targets.append(replace(t, id=len(targets)))
    return targets, SphereMasks(low=low, smoothed=g, spread=spread)
