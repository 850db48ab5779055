"""Microspheres as one population: a radial template learned from the frame itself.

The spheres of one batch are identical silica lenses, so in one frame they share one
image — a radially symmetric profile (ring, disc or donut, of either sign, whatever the
focus, the optics or the camera make of it) of one size and one contrast. Debris specks
of sphere size are irregular and vary in size and contrast. So instead of assuming a look:

1. candidates: local maxima of the magnitude of two zero-mean difference-of-Gaussian
   responses at the sphere's apparent radius R (core against ring, ring against
   surround; at half resolution, the widest at quarter), above the frame's own robust
   level (median + ``k_mad`` x 1.48 MAD); robot bodies excluded;
2. each candidate's centre of point symmetry within 4 px (peak of the self-convolution
   of its windowed patch: the same for bright and dark, ring and disc), then its radial
   profile (bins in R about the sub-pixel centre, the outer bin 2.85-3.6 R subtracted;
   from 1.5 R out each bin the median over eight sectors, so a neighbour, debris or a
   robot's rim in the surround does not shift it), its departure from radial symmetry,
   and the frame's pixel noise (from differences of neighbouring pixels); screened:
   compact, symmetric, ``min_snr`` x the pixel noise deep or ``min_profile_snr`` above
   the noise of its profile (a faint blurred disc is both shallow and wide);
3. the template: the median profile of the spheres the ring test found (``seeds``) —
   when they are fewer than ``seeds_trusted``, only if the frame's own mode does not
   explain ``mode_over_seeds`` x as many candidates (a few lit spheres are not the
   population) — or else the median of the best mode of the candidates' profiles. A mode is ranked by
   its *close* members (profile within ``mode_chi2`` and gain within
   ``mode_gain_range``: identical beads match each other to the noise, a continuum of
   debris specks does not) in excess of its *side* members (the same shape, a gain just
   outside: the continuum), and must be sphere-like: of a sphere's size and either not
   point-like (a sub-resolution speck images as the point spread, peaked at its centre;
   a lens is not), or with a lens halo (the profile crosses the surround beyond 1.8 R:
   the lens sends outwards the light it takes from its centre), or *peaked* (nearly no
   side members: one batch, even when the blur makes its disc deepest at the centre);
   a halo mode with a comparable excess goes first; no mode is centred on a robot;
4. every candidate whose profile is the template times a gain (``gain_range``) within
   the noise expected from the pixel noise, ``model_error`` of the amplitude and a
   ``centre_error_px`` shift, *and* as close to it and as round as the mode's close
   members are (identical beads at a high signal-to-noise ratio match far better than
   the noise model allows, a debris speck that passes the noise model does not), is a
   sphere; the template is then re-learned from them once;
5. spheres under projected light (:func:`under_light`: the frame is transmission x
   illumination, so a lit sphere's profile over the population's is the light round it)
   and touching pairs (:func:`touching_pairs`, the neighbour's image divided out).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np
from oetdm.pipeline.median import median
from oetdm.pipeline.scene import Target

#: Radial bin edges in sphere radii R; the last bin (2.85-3.6 R) is the surround.
EDGES = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.8, 2.1, 2.45, 2.85, 3.6)
N_BINS = len(EDGES) - 1
SUBPIXEL = 4  # sub-pixel centre classes per axis of the profile matrices
SECTORS = 8  # angular sectors of the outer bins ...
ROBUST_FROM = 1.5  # ... from this radius (R) out, each bin the median over the sectors
SYM_HALF = 8  # px: half window of the point-symmetry centre
SYM_REACH = 4  # px: the symmetry centre is searched this far from the candidate
FFT_N = 32  # > 2 SYM_HALF + 2 SYM_REACH - (2 SYM_HALF + 1): no wrap-round in the search


@dataclass(frozen=True)
class PopulationSphereParams:
    """Thresholds of the population search (lengths in sphere radii R unless marked,
    contrasts in relative transmission, noise in the frame's pixel noise)."""

    enabled: bool = True
    k_mad: float = 6.0  # candidate response above median + k x 1.48 MAD
    min_snr: float = 8.0  # profile amplitude / pixel noise ...
    min_profile_snr: float = 20.0  # ... or the profile's own SNR inside 1.5 R (a faint blurred disc)
    max_asym: float = 0.3  # rms departure from radial symmetry (inside 1.8 R) / amplitude
    max_tail: float = 0.4  # |profile| beyond 2.1 R / amplitude (a compact object)
    min_population: int = 3
    size_range: tuple[float, float] = (0.4, 1.8)  # template's half-depth radius
    gain_range: tuple[float, float] = (0.8, 1.25)  # candidate = gain x template
    model_error: float = 0.03  # profile error allowed beyond the noise, x amplitude
    centre_error_px: float = 0.25  # centre uncertainty allowed for in the profile match
    max_chi2: float = 2.0  # mean squared normalised profile residual
    mode_chi2: float = 0.5  # a mode is ranked by its members this close (identical beads) ...
    mode_model_error: float = 0.03  # ... with this model error
    mode_gain_range: tuple[float, float] = (0.9, 1.11)  # ... and this gain (one batch, one contrast)
    mode_side_bands: tuple[float, float] = (0.81, 1.23)  # ... the side bands round it (the continuum)
    mode_peaked: float = 0.2  # a mode with at most this x its close members in the side bands ...
    peaked_min_members: int = 10  # ... and at least this many close members ...
    peaked_sigma: float = 3.0  # ... in excess of the side bands by this many sigma (counts) is one population ...
    peaked_point_peak: float = 1.35  # ... even if point-like, up to this centre / ring depth
    mode_halo_first: bool = True  # a lens-halo mode goes before a plain one ...
    halo_excess_share: float = 0.5  # ... when its excess is at least this share of the best mode's
    mode_tries: int = 40  # best modes tried for a sphere-like median
    core_chi2_factor: float = 4.0  # members' residual at most this x the core's 90th percentile
    min_chi2_limit: float = 0.3  # ... but this is always allowed
    core_gain_factor: float = 4.0  # members' gain within this x 1.48 MAD of the core's
    min_gain_tol: float = 0.1  # ... or within this
    asym_factor: float = 2.0  # departure from radial symmetry at most this x the population's median
    asym_slack: float = 0.01  # ... plus this (x amplitude)
    max_centre_shift: float = 3.5  # px: symmetry centre at most this far from the peak
    pair_range: tuple[float, float] = (1.6, 2.6)  # R: peaks of a touching pair this far apart
    pair_elongation: float = 2.0  # axis ratio of variances of one peak taken for a pair
    lit: bool = True  # also spheres under projected light (:func:`under_light`)
    lit_reach: float = 2.45  # R: the ratio grows out to here
    lit_tolerance: float = 0.02  # dips allowed beyond 2 sigma of the noise
    lit_min_level: float = 0.1  # ... or the light all over the sphere at least this
    lit_flatness: float = 0.03  # ... with the ratio flat within this (rms, of its level)
    lit_min_rise: float = 0.05  # the light beyond 1.8 R over the light at the sphere's rim
    median_of_close: bool = True  # a mode's template: the median of its close members (else all alike)
    seeds_trusted: int = 12  # ring-test spheres whose template is taken without a look at the frame's mode
    mode_over_seeds: float = 2.0  # ... else the mode wins when it has this x their template's members
    halo_min: float = 0.1  # a lens halo: beyond 1.8 R, this x the main lobe on the other side
    point_peak: float = 1.15  # centre / inner-annulus depth above which a dark template is a speck


@dataclass
class Profiles:
    """Candidates with their radial profiles: centres ``x``, ``y`` (camera px),
    ``prof`` (n x N_BINS, surround subtracted), ``asym`` (rms departure from radial
    symmetry), ``counts`` (pixels per bin), ``surround`` (the outer bin's mean, the level
    subtracted: flat-fielded, so 1 on clear substrate)."""

    x: np.ndarray
    y: np.ndarray
    prof: np.ndarray
    asym: np.ndarray
    counts: np.ndarray
    surround: np.ndarray

    def take(self, keep: np.ndarray) -> Profiles:
        return Profiles(self.x[keep], self.y[keep], self.prof[keep], self.asym[keep], self.counts, self.surround[keep])

    @property
    def amplitude(self) -> np.ndarray:
        return np.abs(self.prof).max(axis=1)


def pixel_noise(norm: np.ndarray) -> float:
    """Pixel noise of the frame (relative transmission): 1.48 MAD of differences of
    horizontal neighbours over sqrt(2) (structure is sparse, noise is everywhere)."""
    sub = norm[::8]
    d = (sub[:, 1::2] - sub[:, :-1:2]).ravel()
    return float(1.4826 * median(np.abs(d - median(d))) / math.sqrt(2))


def candidate_peaks(
    norm: np.ndarray, radius_px: float, p: PopulationSphereParams, half: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Integer ``(x, y)`` (camera px) of local maxima of the centre-surround response
    energy, computed at half resolution (the Gaussians are 0.45-1.8 R wide, smooth there;
    the symmetry centre refines each to sub-pixel at full resolution). ``half``: ``norm``
    downsampled 2x (area average), if made already."""
    h, w = norm.shape
    if half is None:
        half = cv2.resize(norm, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    quarter = cv2.resize(half, (w // 4, h // 4), interpolation=cv2.INTER_AREA)

    def blur(img: np.ndarray, sigma_full: float, factor: int) -> np.ndarray:
        # the area average of ``factor`` px already blurs by about (factor² - 1) / 12 px²
        s = math.sqrt(max(sigma_full**2 - (factor**2 - 1) / 12, 0.25)) / factor
        return cv2.GaussianBlur(img, (0, 0), s)

    b1 = blur(half, 0.45 * radius_px, 2)
    b2 = blur(half, 0.9 * radius_px, 2)
    b3 = cv2.resize(blur(quarter, 1.8 * radius_px, 4), (w // 2, h // 2), interpolation=cv2.INTER_LINEAR)
    energy = cv2.magnitude(b1 - b2, b2 - b3)
    sub = energy[::2, ::2]
    med = float(median(sub))
    level = med + p.k_mad * 1.4826 * float(median(np.abs(sub - med)))
    k = np.ones((2 * round(0.5 * radius_px) + 1,) * 2, np.uint8)
    peaks = ((energy >= cv2.dilate(energy, k)) & (energy > level)).astype(np.uint8)
    pts = cv2.findNonZero(peaks)
    if pts is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pts = pts.reshape(-1, 2).astype(np.int64)
    return np.minimum(2 * pts[:, 0], w - 1), np.minimum(2 * pts[:, 1], h - 1)


def _parabola(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Sub-sample offset of the vertex of the parabola through (-1, a), (0, b), (1, c)."""
    d = a - 2 * b + c
    safe = np.where(d < 0, d, -1.0)
    return np.clip(np.where(d < 0, 0.5 * (a - c) / safe, 0.0), -0.5, 0.5)


def symmetry_centres(
    norm: np.ndarray, xs: np.ndarray, ys: np.ndarray, radius_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Centres of point symmetry near ``(xs, ys)`` (camera px): a patch ``D`` symmetric
    about ``c`` has its self-convolution ``D * D`` peak at ``2 c``, whatever its sign."""
    h = SYM_HALF
    oy, ox = np.mgrid[-h : h + 1, -h : h + 1]
    patches = norm[ys[:, None, None] + oy[None], xs[:, None, None] + ox[None]]
    edge = np.hypot(ox, oy) > h - 1.5
    sur = patches[:, edge].mean(axis=1)
    win = np.exp(-0.5 * (np.hypot(ox, oy) / (1.6 * radius_px)) ** 2).astype(np.float32)
    d = (patches - sur[:, None, None].astype(np.float32)) * win
    f = np.fft.rfft2(d, s=(FFT_N, FFT_N))
    q = 2 * SYM_REACH
    conv = np.fft.irfft2(f * f, s=(FFT_N, FFT_N))[:, 2 * h - q : 2 * h + q + 1, 2 * h - q : 2 * h + q + 1]
    n = len(xs)
    py, px = np.divmod(conv.reshape(n, -1).argmax(axis=1), 2 * q + 1)
    py, px = np.clip(py, 1, 2 * q - 1), np.clip(px, 1, 2 * q - 1)
    i = np.arange(n)
    fy = _parabola(conv[i, py - 1, px], conv[i, py, px], conv[i, py + 1, px])
    fx = _parabola(conv[i, py, px - 1], conv[i, py, px], conv[i, py, px + 1])
    return xs + (px + fx - q) / 2.0, ys + (py + fy - q) / 2.0


@lru_cache(maxsize=8)
def _bin_matrices(radius_px: float, half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sub-pixel class ``(SUBPIXEL², N_BINS, P)`` averaging matrices over the
    ``(2 half + 1)²`` patch, the bin index of each pixel ``(SUBPIXEL², P)`` and the
    pixels per bin ``(SUBPIXEL², N_BINS)``."""
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    edges = np.array(EDGES)
    q = SUBPIXEL
    mats = np.zeros((q * q, N_BINS, yy.size), np.float32)
    bins = np.zeros((q * q, yy.size), np.int64)
    counts = np.zeros((q * q, N_BINS))
    for k in range(q * q):
        dy, dx = (k // q + 0.5) / q - 0.5, (k % q + 0.5) / q - 0.5
        rr = np.hypot(xx - dx, yy - dy).ravel() / radius_px
        b = np.clip(np.searchsorted(edges, rr, side="right") - 1, 0, N_BINS - 1)
        b[rr >= edges[-1]] = N_BINS  # outside every bin
        bins[k] = b
        for j in range(N_BINS):
            m = b == j
            counts[k, j] = m.sum()
            mats[k, j, m] = 1.0 / max(m.sum(), 1)
    return mats, bins, counts


@lru_cache(maxsize=8)
def _sector_matrices(radius_px: float, half: int) -> np.ndarray:
    """Per sub-pixel class ``(SUBPIXEL², SECTORS x n, P)`` averaging matrices of the outer
    bins (from ``ROBUST_FROM`` R, n of them) in ``SECTORS`` angular sectors, sector-major."""
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    _, bins, _ = _bin_matrices(radius_px, half)
    q = SUBPIXEL
    j0 = int(np.searchsorted(EDGES, ROBUST_FROM))
    nb = N_BINS - j0
    mats = np.zeros((q * q, SECTORS * nb, yy.size), np.float32)
    for k in range(q * q):
        dy, dx = (k // q + 0.5) / q - 0.5, (k % q + 0.5) / q - 0.5
        sec = ((np.arctan2(yy - dy, xx - dx).ravel() + math.pi) / (2 * math.pi) * SECTORS).astype(int) % SECTORS
        for a in range(SECTORS):
            for j in range(nb):
                m = (bins[k] == j0 + j) & (sec == a)
                mats[k, a * nb + j, m] = 1.0 / max(m.sum(), 1)
    return mats


def radial_profiles(norm: np.ndarray, x: np.ndarray, y: np.ndarray, radius_px: float) -> Profiles:
    """Radial profiles about sub-pixel centres (candidates too near the border dropped)."""
    half = int(math.ceil(EDGES[-1] * radius_px))
    h, w = norm.shape
    ix, iy = np.round(x).astype(np.int64), np.round(y).astype(np.int64)
    ok = (ix >= half) & (iy >= half) & (ix < w - half) & (iy < h - half)
    x, y, ix, iy = x[ok], y[ok], ix[ok], iy[ok]
    oy, ox = np.mgrid[-half : half + 1, -half : half + 1]
    patches = norm[iy[:, None] + oy.ravel()[None], ix[:, None] + ox.ravel()[None]]
    return _patch_profiles(patches, x, y, radius_px, half)


def _patch_profiles(patches: np.ndarray, x: np.ndarray, y: np.ndarray, radius_px: float, half: int) -> Profiles:
    """Profiles of ``(2 half + 1)²`` patches (n x P) centred on the pixels nearest ``(x, y)``."""
    ix, iy = np.round(x).astype(np.int64), np.round(y).astype(np.int64)
    q = SUBPIXEL
    cls = np.clip(((y - iy + 0.5) * q).astype(int), 0, q - 1) * q + np.clip(((x - ix + 0.5) * q).astype(int), 0, q - 1)
    mats, bins, counts = _bin_matrices(float(radius_px), half)
    prof = np.empty((len(x), N_BINS), np.float32)
    smats = _sector_matrices(float(radius_px), half)
    j0 = N_BINS - smats.shape[1] // SECTORS
    robust = np.empty((len(x), N_BINS - j0), np.float32)
    for k in np.unique(cls):  # one matrix product per sub-pixel class
        sel = cls == k
        prof[sel] = patches[sel] @ mats[k].T
        # the outer bins robustly: a neighbour, debris or a robot's rim in one or two
        # sectors does not move the median of eight
        robust[sel] = np.median((patches[sel] @ smats[k].T).reshape(-1, SECTORS, N_BINS - j0), axis=1)
    inner_bin = int(np.searchsorted(EDGES, 1.8) - 1)
    b = bins[cls]
    model = np.take_along_axis(np.pad(prof, ((0, 0), (0, 1))), b, axis=1)
    inner = b < inner_bin
    asym = np.sqrt(((patches - model) ** 2 * inner).sum(axis=1) / np.maximum(inner.sum(axis=1), 1))
    prof[:, j0:] = robust
    surround = prof[:, -1].copy()
    prof = prof - prof[:, -1:]
    return Profiles(x, y, prof[:, :-1], asym, counts.mean(axis=0)[:-1], surround)


def neighbour_free_profiles(
    norm: np.ndarray, x: np.ndarray, y: np.ndarray, nx: np.ndarray, ny: np.ndarray, tpl: np.ndarray, radius_px: float
) -> Profiles:
    """Radial profiles about ``(x, y)`` of spheres touching a neighbour at ``(nx, ny)``
    (px): the neighbour's image — the population template ``tpl`` about its centre — is
    subtracted from the patch first, so its ring does not enter the profile."""
    half = int(math.ceil(EDGES[-1] * radius_px))
    h, w = norm.shape
    ix, iy = np.round(x).astype(np.int64), np.round(y).astype(np.int64)
    ok = (ix >= half) & (iy >= half) & (ix < w - half) & (iy < h - half)
    x, y, ix, iy, nx, ny = x[ok], y[ok], ix[ok], iy[ok], nx[ok], ny[ok]
    oy, ox = np.mgrid[-half : half + 1, -half : half + 1]
    px = ix[:, None] + ox.ravel()[None]
    py = iy[:, None] + oy.ravel()[None]
    dx = (ix - nx).astype(np.float32)[:, None] + ox.ravel().astype(np.float32)[None]
    dy = (iy - ny).astype(np.float32)[:, None] + oy.ravel().astype(np.float32)[None]
    r = np.sqrt(dx * dx + dy * dy) / np.float32(radius_px)
    neighbour = np.interp(r, BIN_CENTRES, tpl, right=0.0).astype(np.float32)
    return _patch_profiles(norm[py, px] / np.maximum(1.0 + neighbour, 0.05), x, y, radius_px, half)


def touching_pairs(
    norm: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    radius_px: float,
    p: PopulationSphereParams,
) -> tuple[np.ndarray, ...]:
    """Sphere centres of touching pairs among candidate peaks ``(xs, ys)`` with symmetry
    centres ``(sx, sy)``. A pair is point-symmetric about its midpoint, so a symmetry
    centre may sit there: two peaks ``pair_range`` R apart, or one peak whose contrast
    about its symmetry centre is elongated (second moments within 2.5 R, axis ratio of
    variances above ``pair_elongation``: two touching discs give 5, one gives 1), is a
    pair hypothesis with the spheres one R either side of the midpoint along the peaks'
    line or the long axis. Returns ``x, y, ux, uy, gap`` (towards the neighbour, centre
    distance, px), two entries per hypothesis."""
    from scipy.spatial import cKDTree

    out: list[list[float]] = []

    def add(mid: np.ndarray, u: np.ndarray) -> None:
        a, b = mid - radius_px * u, mid + radius_px * u
        out.append([a[0], a[1], u[0], u[1], 2 * radius_px])
        out.append([b[0], b[1], -u[0], -u[1], 2 * radius_px])

    pts = np.stack([xs, ys], 1).astype(np.float64)
    single = np.ones(len(xs), bool)
    if len(xs) >= 2:
        pairs = cKDTree(pts).query_pairs(p.pair_range[1] * radius_px, output_type="ndarray")
        d = np.hypot(*(pts[pairs[:, 1]] - pts[pairs[:, 0]]).T) if len(pairs) else np.zeros(0)
        sel = pairs[d >= p.pair_range[0] * radius_px]
        if len(sel):
            i, j = sel[:, 0], sel[:, 1]
            u = pts[j] - pts[i]
            u /= np.hypot(u[:, 0], u[:, 1])[:, None]
            ci, cj = np.stack([sx[i], sy[i]], 1), np.stack([sx[j], sy[j]], 1)
            same = np.hypot(*(cj - ci).T) < radius_px  # both symmetry centres on the midpoint
            mid = np.where(same[:, None], 0.5 * (ci + cj), 0.5 * (pts[i] + pts[j]))
            a, b = mid - radius_px * u, mid + radius_px * u
            g = np.full((len(sel), 1), 2 * radius_px)
            rows = np.stack([np.hstack([a, u, g]), np.hstack([b, -u, g])], 1).reshape(-1, 5)
            out += rows.tolist()
            single[i] = single[j] = False
    # one elongated peak
    h = int(math.ceil(2.5 * radius_px))
    hh, ww = norm.shape
    cx, cy = np.round(sx).astype(np.int64), np.round(sy).astype(np.int64)
    k = np.nonzero(single & (cx >= h) & (cy >= h) & (cx < ww - h) & (cy < hh - h))[0]
    if len(k):
        oy, ox = np.mgrid[-h : h + 1, -h : h + 1]
        disc = (np.hypot(ox, oy) <= 2.5 * radius_px).ravel()
        rim = (np.hypot(ox, oy) > h - 1).ravel()
        patches = norm[cy[k, None] + oy.ravel()[None], cx[k, None] + ox.ravel()[None]]
        wts = np.abs(patches - np.median(patches[:, rim], axis=1, keepdims=True)) * disc[None]
        dx = ox.ravel()[None] - (sx[k] - cx[k])[:, None]
        dy = oy.ravel()[None] - (sy[k] - cy[k])[:, None]
        m0 = np.maximum(wts.sum(axis=1), 1e-9)
        cxx, cyy, cxy = (wts * dx * dx).sum(1) / m0, (wts * dy * dy).sum(1) / m0, (wts * dx * dy).sum(1) / m0
        tr, det = cxx + cyy, cxx * cyy - cxy**2
        disc_ = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
        l1, l2 = 0.5 * tr + disc_, np.maximum(0.5 * tr - disc_, 1e-9)
        ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
        for n in np.nonzero(l1 / l2 > p.pair_elongation)[0]:
            add(np.array([sx[k[n]], sy[k[n]]]), np.array([math.cos(ang[n]), math.sin(ang[n])]))
    a = np.array(out, np.float64).reshape(-1, 5)
    return tuple(a[:, j] for j in range(5))


BIN_CENTRES = 0.5 * (np.array(EDGES[:-2]) + np.array(EDGES[1:-1]))  # R, the profile's bins


def half_depth_radius(prof: np.ndarray) -> np.ndarray:
    """Radius (R) of the outermost bin where each |profile| (n x bins) is still at least
    half its amplitude."""
    a = np.abs(np.atleast_2d(prof))
    above = a >= 0.5 * a.max(axis=1, keepdims=True)
    last = a.shape[1] - 1 - np.argmax(above[:, ::-1], axis=1)
    return BIN_CENTRES[last]


def point_like(prof: np.ndarray, p: PopulationSphereParams, margin: float = 0.0) -> np.ndarray:
    """An object below the resolution (an absorbing speck, a bright glint) images as the
    point spread: peaked at its centre, fading outwards, of either sign. A silica sphere
    is resolved, and a transparent lens: the light its ring loses goes to its core, so
    its centre is never much farther from the surround than its ring (0.75-1.0 R) on
    the same side. True per profile (n x bins) that is point-like (beyond ``margin``:
    the noise of a single profile's centre bin)."""
    prof = np.atleast_2d(prof)
    c, ring = prof[:, 0], prof[:, 3]
    return (c * ring > 0) & (np.abs(c) > p.point_peak * np.abs(ring) + margin)


def sphere_sized(prof: np.ndarray, p: PopulationSphereParams, margin: float = 0.0) -> np.ndarray:
    """Profiles (n x bins) of a sphere's size and not point-like (beyond ``margin``)."""
    r = half_depth_radius(prof)
    return (r >= p.size_range[0]) & (r <= p.size_range[1]) & ~point_like(prof, p, margin)


def screen(pr: Profiles, noise: float, p: PopulationSphereParams) -> np.ndarray:
    """Compact, radially symmetric, clearly above the noise."""
    amp = pr.amplitude
    tail = np.abs(pr.prof[:, int(np.searchsorted(EDGES, 2.1)) - 1 :]).max(axis=1)
    lobe = int(np.searchsorted(EDGES, 1.8)) - 1  # bins inside 1.5 R: the sphere's own image
    snr = np.sqrt((pr.prof[:, :lobe] ** 2 * pr.counts[None, :lobe]).sum(axis=1)) / noise
    clear = (amp >= p.min_snr * noise) | (snr >= p.min_profile_snr)
    return clear & (pr.asym <= p.max_asym * amp + noise) & (tail <= p.max_tail * amp)


def _weights(
    tpl: np.ndarray, counts: np.ndarray, noise: float, radius_px: float, p: PopulationSphereParams
) -> np.ndarray:
    """Inverse variance per bin of a profile's difference from templates ``tpl`` (k x
    bins): the pixel noise of two profiles, ``model_error`` of the amplitude, and the
    change of the profile over a centre error of ``centre_error_px``."""
    amp = np.abs(tpl).max(axis=1, keepdims=True)
    slope = np.gradient(tpl, BIN_CENTRES * radius_px, axis=1)  # per px
    return 1.0 / (2 * noise**2 / counts[None] + (p.model_error * amp) ** 2 + (p.centre_error_px * slope) ** 2)


def match_scores(
    prof: np.ndarray, tpl: np.ndarray, counts: np.ndarray, noise: float, radius_px: float, p: PopulationSphereParams
) -> tuple[np.ndarray, np.ndarray]:
    """Gain (n x k) of each profile on each template and the mean squared normalised
    residual of ``prof - gain x tpl`` (n x k)."""
    wt = _weights(tpl, counts, noise, radius_px, p)
    gain = prof @ tpl.T / (tpl * tpl).sum(axis=1)[None]
    chi2 = (prof**2) @ wt.T - 2 * gain * (prof @ (wt * tpl).T) + gain**2 * (wt * tpl**2).sum(axis=1)[None]
    return gain, chi2 / prof.shape[1]


def _alike(gain: np.ndarray, chi2: np.ndarray, p: PopulationSphereParams) -> np.ndarray:
    return (gain >= p.gain_range[0]) & (gain <= p.gain_range[1]) & (chi2 <= p.max_chi2)


def lens_halo(prof: np.ndarray, p: PopulationSphereParams, margin: np.ndarray | float = 0.0) -> np.ndarray:
    """A lens's signature: beyond 1.8 R the profile crosses to the other side of the
    surround from its main lobe (inside 1.5 R) by ``halo_min`` of it (plus ``margin``):
    the sphere sends outwards the light it takes from its centre; an absorbing speck
    has no such halo. Per profile (n x bins)."""
    prof = np.atleast_2d(prof)
    inner = prof[:, :6]
    lobe = inner[np.arange(len(prof)), np.abs(inner).argmax(axis=1)]
    outer = -np.sign(lobe)[:, None] * prof[:, 7:10]
    return outer.max(axis=1) >= p.halo_min * np.abs(lobe) + margin


def population_template(
    pr: Profiles, noise: float, radius_px: float, p: PopulationSphereParams, may_lead: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The median profile of the best sphere-like mode, or None when no such mode has
    ``min_population`` members beyond the continuum round it.

    A mode about each candidate of a sphere's size: its *close* members have a profile
    within ``mode_chi2`` of it and a gain within ``mode_gain_range`` (one batch, one
    contrast); its *side* members match the shape as closely but with a gain in the
    bands of the same log width just outside (``mode_side_bands``). Identical beads pile
    up in the central band and leave the side bands nearly empty; a continuum of debris
    specks fills all bands alike. Modes are ranked by ``close - side`` (the members in
    excess of the continuum). Sphere-like: either not point-like (:func:`sphere_sized`),
    or with a lens halo (:func:`lens_halo`), or *peaked* (side members at most
    ``mode_peaked`` x the close ones: a disc so blurred that it peaks at its centre is
    still one population of identical lenses). With ``mode_halo_first`` a halo mode
    whose excess is at least ``halo_excess_share`` of the best goes first. The median is
    taken over all members within ``max_chi2``. Returns the median and the mask of the
    mode's close members. ``may_lead``: the candidates a mode may be centred on (not on
    a robot, whose identical features would form a population of their own)."""
    margin = 2 * noise * math.sqrt(2 / pr.counts[0])  # noise of one profile's centre bin, x 2
    halo_margin = 2 * noise * math.sqrt(2 / pr.counts[7:10].min())
    hdr = half_depth_radius(pr.prof)
    sized = (hdr >= p.size_range[0]) & (hdr <= p.size_range[1])
    centres = np.nonzero(sized if may_lead is None else sized & may_lead)[0]
    if len(centres) < p.min_population:
        return None
    close = np.zeros(len(centres), np.int64)
    side = np.zeros(len(centres), np.float64)
    wide = replace(p, model_error=p.mode_model_error)
    (g0, g1), (s0, s1) = p.mode_gain_range, p.mode_side_bands
    for lo in range(0, len(centres), 256):
        gain, chi2 = match_scores(pr.prof, pr.prof[centres[lo : lo + 256]], pr.counts, noise, radius_px, wide)
        shape = chi2 <= p.mode_chi2
        close[lo : lo + 256] = (shape & (gain >= g0) & (gain <= g1)).sum(axis=0)
        side[lo : lo + 256] = (shape & (((gain >= s0) & (gain < g0)) | ((gain > g1) & (gain <= s1)))).sum(axis=0)
    # the side members per central band's width: what a continuum puts in the centre
    width = math.log(g1 / g0) / (math.log(g0 / s0) + math.log(s1 / g1))
    side = side * width
    excess = close - side
    # sphere-like candidates lead a mode (the mode's median is checked again below)
    cp = pr.prof[centres]
    loose = replace(p, point_peak=p.peaked_point_peak)
    leads = sphere_sized(cp, p, margin) | lens_halo(cp, p, halo_margin)
    peaked = (side <= p.mode_peaked * close) & (close >= p.peaked_min_members)
    peaked &= excess >= p.peaked_sigma * np.sqrt(close + side)  # not a fluctuation of the continuum
    leads |= peaked & ~point_like(cp, loose, margin)
    excess = np.where(leads, excess, -1)
    tight = replace(p, model_error=p.mode_model_error, gain_range=p.mode_gain_range)
    plain = None
    best = None
    for k in np.argsort(-excess, kind="stable")[: p.mode_tries]:
        if excess[k] < p.min_population:
            break
        c = centres[k]
        gain, chi2 = match_scores(pr.prof, pr.prof[c][None], pr.counts, noise, radius_px, tight)
        members = _alike(gain[:, 0], chi2[:, 0], p) & (chi2[:, 0] <= p.mode_chi2)
        gain, chi2 = match_scores(pr.prof, pr.prof[c][None], pr.counts, noise, radius_px, p)
        alike = _alike(gain[:, 0], chi2[:, 0], p)
        # the median of all alike, or of the mode's close members only: at a low signal
        # to noise the loose match also takes in the specks round a blurred population
        # and pulls its median their way (point-like), while the close members of a
        # small population are too few for a median that passes
        halo = like = False
        for sel in (alike, members) if p.median_of_close else (alike,):
            if not sel.any():
                continue
            tpl = np.median(pr.prof[sel], axis=0)
            n = math.sqrt(np.count_nonzero(sel))
            halo = bool(lens_halo(tpl, p, halo_margin / n)[0])
            one_batch = bool(peaked[k]) and not bool(point_like(tpl, loose, margin / n)[0])
            like = halo or one_batch or bool(sphere_sized(tpl, p, margin / n)[0])
            if like:
                break
        if not like:
            continue
        if best is None:
            best = excess[k]
        found = tpl, members
        if not p.mode_halo_first:
            return found
        if halo and excess[k] >= p.halo_excess_share * best:
            return found
        if plain is None:
            plain = found
    return plain


def template_match(
    pr: Profiles, tpl: np.ndarray, noise: float, radius_px: float, p: PopulationSphereParams
) -> tuple[np.ndarray, np.ndarray]:
    """Whether each profile is ``gain x tpl`` within the expected noise; returns the
    accept mask and the mean squared normalised residual."""
    gain, chi2 = match_scores(pr.prof, tpl[None], pr.counts, noise, radius_px, p)
    return _alike(gain[:, 0], chi2[:, 0], p), chi2[:, 0]


def asym_excess(pr: Profiles, noise: float) -> np.ndarray:
    """Departure from radial symmetry beyond the pixel noise, over the amplitude."""
    return np.sqrt(np.maximum(pr.asym**2 - noise**2, 0.0)) / np.maximum(pr.amplitude, 1e-9)


def round_as_population(pr: Profiles, members: np.ndarray, noise: float, p: PopulationSphereParams) -> np.ndarray:
    """Profiles as round as the population's ``members`` (its close core): identical
    beads are equally round, a blurred debris speck that matches their radial profile
    is less so."""
    ex = asym_excess(pr, noise)
    if not members.any():
        return np.zeros(len(ex), bool)
    return ex <= p.asym_factor * float(np.median(ex[members])) + p.asym_slack


def alike_as_population(
    pr: Profiles, tpl: np.ndarray, core: np.ndarray, noise: float, radius_px: float, p: PopulationSphereParams
) -> np.ndarray:
    """Profiles as close to ``tpl`` as the population's ``core`` is, in residual and gain:
    identical beads at a high signal-to-noise ratio match far better than the noise
    model allows, and a debris speck that passes the noise model does not."""
    gain, chi2 = match_scores(pr.prof, tpl[None], pr.counts, noise, radius_px, p)
    gain, chi2 = gain[:, 0], chi2[:, 0]
    if np.count_nonzero(core) < p.min_population:
        return np.ones(len(gain), bool)
    limit = p.core_chi2_factor * float(np.percentile(chi2[core], 90))
    g = gain[core]
    g_med = float(np.median(g))
    g_tol = max(p.core_gain_factor * 1.4826 * float(np.median(np.abs(g - g_med))), p.min_gain_tol)
    return (chi2 <= max(limit, p.min_chi2_limit)) & (np.abs(gain - g_med) <= g_tol)


def _apart(pr: Profiles, chi2: np.ndarray, known: np.ndarray, min_dist: float) -> list[int]:
    """Indices, best match first, at least ``min_dist`` px from ``known`` and each other."""
    kept: list[int] = []
    pts = [tuple(k) for k in known]
    for i in np.argsort(chi2):
        if all(math.hypot(pr.x[i] - a, pr.y[i] - b) >= min_dist for a, b in pts):
            kept.append(int(i))
            pts.append((pr.x[i], pr.y[i]))
    return kept


def under_light(
    pr: Profiles, spheres: Profiles, noise: float, p: PopulationSphereParams, flat_ok: np.ndarray | bool = True
) -> np.ndarray:
    """Spheres under projected light (a trap's annulus round them, a robot's sprite, a
    glow): the frame shows transmission x illumination, so a lit sphere's profile, divided
    bin by bin by the population's (flat-fielded, absolute), is the illumination it sits
    in. Light only adds: that ratio is nowhere below 1 (an absorbing speck darker than the
    spheres gives less) and it grows outwards to the light round the sphere (a trap's
    annulus, 1.4-3 R) without dipping at the ring (a speck of another shape gives an
    irregular ratio); and it rises by at least ``lit_min_rise`` (else the sphere is not lit
    and the template match has judged it). Or it sits in light all over: the ratio at
    least ``1 + lit_min_level`` and flat (only where ``flat_ok``: not in a robot's
    chamber, itself brighter all over). Per profile of ``pr``."""
    if len(spheres.x) < p.min_population or len(pr.x) == 0:
        return np.zeros(len(pr.x), bool)
    ref = np.median(spheres.prof + spheres.surround[:, None], axis=0)
    ref = np.append(ref, np.median(spheres.surround))
    ref = np.maximum(ref, 0.05)
    cand = np.concatenate([pr.prof + pr.surround[:, None], pr.surround[:, None]], axis=1)
    ratio = cand / ref[None]
    counts = np.append(pr.counts, pr.counts[-1])
    sig = noise * np.sqrt(1.0 / counts + 1.0 / (counts * len(spheres.x))) / ref
    inner = int(np.searchsorted(EDGES, p.lit_reach))  # bins out to the light's crest
    r, sg = ratio[:, :inner], sig[None, :inner]
    floor_ok = (r - 1 + 2 * sg).min(axis=1) >= 0
    step = np.diff(r, axis=1) + 2 * np.sqrt(sg[:, 1:] ** 2 + sg[:, :-1] ** 2)
    smooth = np.clip(-step, 0, None).sum(axis=1) <= p.lit_tolerance
    rise = ratio[:, 7:10].max(axis=1) - ratio[:, 3:5].max(axis=1) >= p.lit_min_rise
    # or it sits in light all over: the ratio flat (the population's profile x a level)
    level = np.median(r, axis=1, keepdims=True)
    flat = np.sqrt(np.mean((r / level - 1) ** 2, axis=1)) <= p.lit_flatness
    bright = (r.min(axis=1) >= 1 + p.lit_min_level) & flat & flat_ok
    return floor_ok & ((smooth & rise) | bright)


def off_discs(x: np.ndarray, y: np.ndarray, discs: Sequence[tuple[float, float, float]]) -> np.ndarray:
    """True where ``(x, y)`` lies in none of the discs ``(cx, cy, r)`` (px)."""
    ok = np.ones(len(x), bool)
    for cx, cy, rad in discs:
        ok &= np.hypot(x - cx, y - cy) > rad
    return ok


def off_annuli(x: np.ndarray, y: np.ndarray, annuli: list[tuple[float, float, float, float]]) -> np.ndarray:
    """True where ``(x, y)`` lies in none of the annuli ``(cx, cy, r_in, r_out)`` (px)."""
    ok = np.ones(len(x), bool)
    for cx, cy, r0, r1 in annuli:
        d = np.hypot(x - cx, y - cy)
        ok &= (d < r0) | (d > r1)
    return ok


def _members(
    pr: Profiles, tpl: np.ndarray, core: np.ndarray, noise: float, radius_px: float, p: PopulationSphereParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The population's members among ``pr`` for the template ``tpl`` and its ``core``:
    the template match, as round and as close as the core; the template re-learned from
    them once. Returns the accept mask, the residuals and the (re-learned) template."""
    round_enough = round_as_population(pr, core, noise, p)
    ok, chi2 = template_match(pr, tpl, noise, radius_px, p)
    ok &= round_enough & alike_as_population(pr, tpl, core, noise, radius_px, p)
    if np.count_nonzero(ok) >= p.min_population:
        tpl = np.median(pr.prof[ok], axis=0)
        ok, chi2 = template_match(pr, tpl, noise, radius_px, p)
        ok &= round_enough & alike_as_population(pr, tpl, core, noise, radius_px, p)
    return ok, chi2, tpl


def find_population_spheres(
    norm: np.ndarray,
    radius_px: float,
    p: PopulationSphereParams,
    seeds: Sequence[tuple[float, float]] = (),
    exclude: Sequence[tuple[float, float, float, float]] = (),
    no_lead: Sequence[tuple[float, float, float]] = (),
    half: np.ndarray | None = None,
) -> list[Target]:
    """Spheres alike to the frame's sphere population, away from ``seeds`` (spheres found
    already, whose profiles define the population when there are enough) and outside
    the ``exclude`` annuli ``(x, y, r_in, r_out)`` (robot bodies: their features are not
    the population's); no mode is centred inside the ``no_lead`` discs ``(x, y, r)``
    (robots), camera px. ``half``: ``norm`` downsampled 2x (area average), if made already."""
    noise = max(pixel_noise(norm), 1e-4)
    xs, ys = candidate_peaks(norm, radius_px, p, half)
    h, w = norm.shape
    m = SYM_HALF + 2
    ok = (xs >= m) & (ys >= m) & (xs < w - m) & (ys < h - m)
    xs, ys = xs[ok], ys[ok]
    keep = off_annuli(xs.astype(np.float64), ys.astype(np.float64), list(exclude))
    xs, ys = xs[keep], ys[keep]
    if len(xs) < p.min_population:
        return []
    x, y = symmetry_centres(norm, xs, ys, radius_px)
    near = np.hypot(x - xs, y - ys) <= p.max_centre_shift
    pr = radial_profiles(norm, x[near], y[near], radius_px)
    pr = pr.take(screen(pr, noise, p))
    if len(pr.x) == 0:
        return []
    seed_xy = np.array(list(seeds), np.float64).reshape(-1, 2)
    found = None
    if len(seed_xy) >= p.min_population:
        sp = radial_profiles(norm, seed_xy[:, 0], seed_xy[:, 1], radius_px)
        if len(sp.x) >= p.min_population:
            tpl = np.median(sp.prof, axis=0)
            found = tpl, template_match(pr, tpl, noise, radius_px, p)[0]
    if found is None or len(seed_xy) < p.seeds_trusted:
        # few ring-test spheres may be atypical ones (lit, in a chamber): the frame's own
        # mode is the population when it explains far more candidates than they do
        mode = population_template(pr, noise, radius_px, p, off_discs(pr.x, pr.y, no_lead))
        if found is None:
            found = mode
        elif mode is not None:
            n_seed = int(np.count_nonzero(_members(pr, *found, noise, radius_px, p)[0]))
            if np.count_nonzero(_members(pr, *mode, noise, radius_px, p)[0]) > p.mode_over_seeds * max(n_seed, 1):
                found = mode
    if found is None or len(pr.x) == 0:
        return []
    tpl, core = found
    ok, chi2, tpl = _members(pr, tpl, core, noise, radius_px, p)
    sel = pr.take(ok)
    chi2 = chi2[ok]
    kept = _apart(sel, chi2, seed_xy, 1.5 * radius_px)
    out = [
        Target(float(sel.x[i]), float(sel.y[i]), radius_px, score=float(1.0 / (1.0 + chi2[i] / p.max_chi2)))
        for i in kept
    ]
    if p.lit and len(out) >= p.min_population:
        lit = under_light(pr, sel, noise, p, off_discs(pr.x, pr.y, no_lead)) & ~ok
        lit &= screen(pr, noise, p)
        known = np.concatenate([seed_xy, np.array([[t.x, t.y] for t in out]).reshape(-1, 2)])
        sl = pr.take(lit)
        for i in _apart(sl, np.zeros(len(sl.x)), known, 1.5 * radius_px):
            out.append(Target(float(sl.x[i]), float(sl.y[i]), radius_px, score=0.5))
    # touching pairs: each sphere's profile with its neighbour's image (the template)
    # subtracted, held to the same tests as every other candidate
    px_, py_, ux, uy, gap = touching_pairs(norm, xs, ys, x, y, radius_px, p)
    known = np.concatenate([seed_xy, np.array([[t.x, t.y] for t in out]).reshape(-1, 2)])
    if len(px_) and len(known):
        # a hypothesis on a sphere found already is dropped below anyway: not profiled
        from scipy.spatial import cKDTree

        d, _ = cKDTree(known).query(np.stack([px_, py_], 1), distance_upper_bound=1.5 * radius_px)
        new = d >= 1.5 * radius_px
        px_, py_, ux, uy, gap = px_[new], py_[new], ux[new], uy[new], gap[new]
    if len(px_):
        mp = neighbour_free_profiles(norm, px_, py_, px_ + gap * ux, py_ + gap * uy, tpl, radius_px)
        both = Profiles(
            np.concatenate([pr.x, mp.x]),
            np.concatenate([pr.y, mp.y]),
            np.concatenate([pr.prof, mp.prof]),
            np.concatenate([pr.asym, mp.asym]),
            pr.counts,
            np.concatenate([pr.surround, mp.surround]),
        )
        core2 = np.concatenate([core, np.zeros(len(mp.x), bool)])
        ok2, chi2b = template_match(both, tpl, noise, radius_px, p)
        ok2 &= round_as_population(both, core2, noise, p)
        ok2 &= alike_as_population(both, tpl, core2, noise, radius_px, p)
        if p.lit:
            ok2 |= under_light(both, sel, noise, p, off_discs(both.x, both.y, no_lead))
        ok2 &= screen(both, noise, p)
        tail = np.arange(len(both.x)) >= len(pr.x)
        sel2 = both.take(ok2 & tail)
        chi2b = chi2b[ok2 & tail]
        for i in _apart(sel2, chi2b, known, 1.5 * radius_px):
            out.append(
                Target(float(sel2.x[i]), float(sel2.y[i]), radius_px, score=float(1.0 / (1.0 + chi2b[i] / p.max_chi2)))
            )
    return out


__all__ = [
    "PopulationSphereParams",
    "find_population_spheres",
    "pixel_noise",
    "population_template",
    "radial_profiles",
    "symmetry_centres",
    "template_match",
]
