"""Microspheres the ring test cannot see: a matched radial-profile filter of either sign.

A 10 µm silica sphere is a strong lens: in focus its image is a bright core in a dark ring,
defocused (or through a coarse 8-bit ADC) the ring blurs into a disc, and on the other
side of focus the signs swap. What stays is a compact, radially symmetric profile at the
sphere's apparent size. Debris specks are irregular, mostly only dark, and of varied
contrast, while the spheres of one batch look alike in one frame.

Candidates: local maxima of |response - median| above the frame's robust noise (``k`` ×
1.48 MAD) of two zero-mean kernels at the sphere radius R — a core disc against a ring
annulus, and (only when the ring test found fewer than ``min_population`` spheres) a disc
of the ring's radius against the surround. Three modes, screened with annulus means:
*ring* (core and ring on opposite sides of the surround), *disc* (one side, core deeper,
with a brighter halo beyond: the lens sends outwards the light it takes from the centre),
*donut* (one side, ring deeper); then per candidate the same signs in 8 angular sectors,
sector ring means and surrounds alike (profile symmetry), the radial profile back near
the surround by ~2.3 R. Last, one population: only the candidates in the densest band of
contrast (a factor ``depth_band``) are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from oetdm.pipeline.scene import Target

PAD = 16  # px of reflected border for the annulus means (>= halo radius)


@dataclass(frozen=True)
class ProfileSphereParams:
    """Thresholds of the matched-profile sphere search (radii in sphere radii R,
    contrasts in relative transmission)."""

    enabled: bool = True
    core_frac: float = 0.55  # core disc radius / R
    ring_frac: float = 1.45  # outer radius of the ring annulus / R
    surround_frac: float = 2.3  # outer radius of the surround annulus / R
    k_mad: float = 8.0  # response above median + k x 1.48 MAD of the frame's response
    min_contrast: float = 0.03  # |core - ring| at least this
    min_sectors: int = 7  # of 8 with core and ring on opposite sides of the surround
    max_asym: float = 0.9  # spread of the 8 sector ring means / |core - ring|
    disc_ring_min: float = 0.2  # disc: ring depth / core depth in this range (a blurred disc)
    disc_ring_max: float = 0.9
    max_surround_spread: float = 0.9  # spread of the 8 sector surrounds / contrast
    disc_shoulder: float = 0.6  # disc: depth at ~1 R / depth at the centre at least this
    disc_tail: float = 0.3  # disc: |depth| at ~2.3 R / centre depth at most this
    disc_halo: float = 0.15  # disc: the halo at halo_frac R brighter than the surround by this x centre depth
    max_core_spread: float = 0.4  # disc: spread of the 8 sector core means / contrast
    halo_frac: tuple[float, float] = (2.75, 3.1)
    depth_band: float = 1.35  # one population of spheres: contrasts within this factor
    min_population: int = 3
    donut: bool = True  # also look for core and ring of one sign, the ring deeper
    donut_core_min: float = 0.3  # donut: core depth / ring depth at least this
    min_response: float = 0.04  # |template response| at least this (relative transmission)
    signs: tuple[int, ...] = (1, -1)  # +1: bright core, dark ring; -1: the reverse


def _template(
    radius_px: float, p: ProfileSphereParams, inner: float | None = None, outer: float | None = None
) -> np.ndarray:
    """Zero-mean disc-minus-annulus kernel (float32), unit L2 norm: disc to ``inner`` R
    (default ``core_frac``), annulus to ``outer`` R (default ``ring_frac``)."""
    inner = p.core_frac if inner is None else inner
    outer = p.ring_frac if outer is None else outer
    half = int(math.ceil(outer * radius_px))
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    rr = np.hypot(xx, yy)
    core = rr <= inner * radius_px
    ring = (rr > inner * radius_px) & (rr <= outer * radius_px)
    t = np.zeros(rr.shape, np.float32)
    t[core] = 1.0 / core.sum()
    t[ring] = -1.0 / ring.sum()
    return t / float(np.linalg.norm(t))


DEPTH_RANGES = ((0.0, 0.33), (0.8, 1.15), (2.1, 2.45), (1.3, 1.6))  # R: centre, shoulder, tail, edge


@dataclass
class SectorStats:
    """Per candidate (rows): 8 sector means of core and ring, 8 sector medians of the
    surround, and the mean over each of ``DEPTH_RANGES`` and ``halo_frac`` (in R)."""

    cores: np.ndarray
    rings: np.ndarray
    surs: np.ndarray
    ranges: np.ndarray  # n x (len(DEPTH_RANGES) + 1), the halo last
    sur: np.ndarray  # n: median of the 8 sector surrounds


def sector_stats(
    norm: np.ndarray, xs: np.ndarray, ys: np.ndarray, radius_px: float, p: ProfileSphereParams
) -> SectorStats:
    """The sector statistics about integer centres ``(xs, ys)``, all at once (the window
    is padded with 1.0, clear substrate, beyond the frame)."""
    half = int(math.ceil(p.halo_frac[1] * radius_px)) + 1
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    rr = np.hypot(xx, yy)
    sector = ((np.arctan2(yy, xx) + math.pi) / (2 * math.pi) * 8).astype(int) % 8
    pad = np.pad(norm, half, mode="constant", constant_values=1.0)
    patches = pad[ys[:, None] + half + yy.ravel()[None], xs[:, None] + half + xx.ravel()[None]]
    r_core, r_ring, r_sur = (p.core_frac * radius_px, p.ring_frac * radius_px, p.surround_frac * radius_px)
    rr, sector = rr.ravel(), sector.ravel()
    core_all = patches[:, rr <= max(r_core, 1.0)].mean(axis=1)
    n = len(xs)
    cores, rings, surs = np.zeros((n, 8)), np.zeros((n, 8)), np.zeros((n, 8))
    for k in range(8):
        in_s = sector == k
        core = in_s & (rr <= r_core)
        cores[:, k] = patches[:, core].mean(axis=1) if core.any() else core_all
        rings[:, k] = patches[:, in_s & (rr > r_core) & (rr <= r_ring)].mean(axis=1)
        surs[:, k] = np.median(patches[:, in_s & (rr > r_ring + 0.5) & (rr <= r_sur)], axis=1)
    rel = rr / radius_px
    ranges = np.stack(
        [patches[:, (rel >= lo) & (rel < hi)].mean(axis=1) for lo, hi in (*DEPTH_RANGES, p.halo_frac)], axis=1
    )
    return SectorStats(cores, rings, surs, ranges, np.median(surs, axis=1))


def profile_test(
    norm: np.ndarray, x: float, y: float, radius_px: float, sign: int, p: ProfileSphereParams
) -> tuple[bool, float]:
    """Whether ``(x, y)`` (rounded to the pixel) holds a radially symmetric sphere
    profile of ``sign`` (+1: the core brighter than the ring, 0: a donut); returns
    ``(ok, contrast)``."""
    st = sector_stats(norm, np.array([int(round(x))]), np.array([int(round(y))]), radius_px, p)
    return profile_test_stats(st, 0, sign, p)


def profile_test_stats(st: SectorStats, i: int, sign: int, p: ProfileSphereParams) -> tuple[bool, float]:
    """:func:`profile_test` on row ``i`` of precomputed :class:`SectorStats`: the
    contrast is the core-to-ring one for a ring, the core-to-surround one for a disc,
    the ring-to-surround one for a donut."""
    cores, rings, surs = st.cores[i], st.rings[i], st.surs[i]
    sur = float(st.sur[i])
    if sign == 0:
        # a donut: core and ring on the same side of the surround, the ring the deeper
        s = 1 if float(rings.mean()) > sur else -1
        depth_core, depth_ring = s * (cores - surs), s * (rings - surs)
        contrast = float(np.mean(depth_ring))
        good = (depth_core > 0) & (depth_ring >= 0.9 * depth_core) & (depth_core >= p.donut_core_min * depth_ring)
        if contrast < p.min_contrast or int(np.count_nonzero(good)) < p.min_sectors:
            return False, contrast
        if float(np.ptp(rings)) > p.max_asym * contrast or float(np.ptp(surs)) > p.max_surround_spread * contrast:
            return False, contrast
        return True, contrast
    ring_mode = sign * (float(cores.mean()) - sur) > 0 and sign * (sur - float(rings.mean())) > 0
    if ring_mode:
        contrast = sign * float(cores.mean() - rings.mean())
        good = (sign * (cores - surs) > 0) & (sign * (surs - rings) > 0)
    else:
        # a disc (defocus blurs the ring into the core): core and ring on the same side
        # of the surround, the core farther, every sector alike
        depth_core, depth_ring = sign * (cores - surs), sign * (rings - surs)
        good = (depth_core > depth_ring) & (depth_ring > p.disc_ring_min * depth_core)
        good &= depth_ring < p.disc_ring_max * depth_core
        contrast = float(np.mean(depth_core))
        # the radial profile: still deep at one radius, back near the surround beyond,
        # and a brighter halo round it (the lens sends the light it takes from the
        # centre outwards; an absorbing speck has none)
        d0, shoulder, tail, edge, halo = (sign * (v - sur) for v in st.ranges[i])
        if (
            d0 <= 0
            or shoulder < p.disc_shoulder * d0
            or abs(tail) > p.disc_tail * d0
            or edge > 0.5 * d0
            or float(np.ptp(cores)) > p.max_core_spread * contrast
        ):
            return False, contrast
        if halo > -p.disc_halo * d0:
            return False, contrast
    if contrast < p.min_contrast or int(np.count_nonzero(good)) < p.min_sectors:
        return False, contrast
    if float(rings.max() - rings.min()) > p.max_asym * contrast:
        return False, contrast
    if float(surs.max() - surs.min()) > p.max_surround_spread * contrast:
        return False, contrast
    return True, contrast


def _annulus_mean(
    pad: np.ndarray, radius_px: float, lo: float, hi: float, py: np.ndarray, px: np.ndarray
) -> np.ndarray:
    """Mean over the annulus ``lo R < r <= hi R`` about each ``(px, py)`` of the image
    padded by ``PAD`` px in ``pad``."""
    half = int(math.ceil(hi * radius_px))
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    rr = np.hypot(xx, yy)
    m = ((rr > lo * radius_px) | (lo == 0)) & (rr <= max(hi * radius_px, 1.0))
    out = np.empty(len(py), np.float64)
    ky, kx = np.nonzero(m)
    ky, kx = ky + PAD - half, kx + PAD - half
    for j in range(0, len(py), 4096):
        yj, xj = py[j : j + 4096, None] + ky[None, :], px[j : j + 4096, None] + kx[None, :]
        out[j : j + 4096] = pad[yj, xj].mean(axis=1)
    return out


def find_profile_spheres(
    norm: np.ndarray,
    radius_px: float,
    p: ProfileSphereParams,
    known: list[tuple[float, float]] | tuple[tuple[float, float], ...] = (),
) -> list[Target]:
    """Spheres found by the matched profile filter, away from ``known`` centres (camera px)."""
    t = _template(radius_px, p)
    resp = cv2.filter2D(norm, cv2.CV_32F, t, borderType=cv2.BORDER_REFLECT)
    sub = resp[::4, ::4]
    med = float(np.median(sub))
    mad = 1.4826 * float(np.median(np.abs(sub - med)))
    level = max(p.k_mad * mad, p.min_response)
    a = np.abs(resp - med)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(radius_px) + 1,) * 2)
    peaks = (a >= cv2.dilate(a, k)) & (a > level)
    ringed = len(known) >= p.min_population  # the ring test found this frame's spheres
    if p.donut and not ringed:
        # a sphere whose core and ring are both darker (or both brighter) than the
        # substrate, the ring the deeper: the disc-minus-annulus kernel sees little of it
        t2 = _template(radius_px, p, inner=p.ring_frac, outer=p.surround_frac)
        resp2 = cv2.filter2D(norm, cv2.CV_32F, t2, borderType=cv2.BORDER_REFLECT)
        sub2 = resp2[::4, ::4]
        med2 = float(np.median(sub2))
        mad2 = 1.4826 * float(np.median(np.abs(sub2 - med2)))
        a2 = np.abs(resp2 - med2)
        peaks |= (a2 >= cv2.dilate(a2, k)) & (a2 > max(p.k_mad * mad2, p.min_response))
        a = np.maximum(a / level, a2 / max(p.k_mad * mad2, p.min_response)) * level
    py, px = np.nonzero(peaks)
    pad = np.pad(norm, PAD, mode="reflect")
    # cheap screen at every peak: mean core, ring and surround from annulus filters
    core_m, ring_m, sur_m = (
        _annulus_mean(pad, radius_px, lo, hi, py, px)
        for lo, hi in ((0.0, p.core_frac), (p.core_frac, p.ring_frac), (p.ring_frac + 0.5 / radius_px, p.surround_frac))
    )
    dc, dr = core_m - sur_m, ring_m - sur_m
    ringlike = (dc * dr < 0) & (np.abs(dc - dr) >= p.min_contrast)
    disclike = (dc * dr > 0) & (np.abs(dc) > np.abs(dr)) & (np.abs(dc) >= p.min_contrast)
    halo_m = _annulus_mean(pad, radius_px, p.halo_frac[0], p.halo_frac[1], py, px)
    disclike &= (halo_m - sur_m) * dc < 0
    d0 = _annulus_mean(pad, radius_px, 0.0, 0.33, py, px) - sur_m
    shoulder = _annulus_mean(pad, radius_px, 0.8, 1.15, py, px) - sur_m
    tail = _annulus_mean(pad, radius_px, 2.1, 2.45, py, px) - sur_m
    disclike &= (shoulder * d0 > 0) & (np.abs(shoulder) >= 0.9 * p.disc_shoulder * np.abs(d0))
    disclike &= np.abs(tail) <= 1.1 * p.disc_tail * np.abs(d0)
    donutlike = (dc * dr > 0) & (np.abs(dr) >= np.abs(dc)) & (np.abs(dc) >= p.donut_core_min * np.abs(dr))
    donutlike &= (
        (np.abs(dr) >= p.min_contrast) & (np.abs(tail) <= 1.1 * p.disc_tail * np.abs(dr)) & (p.donut and not ringed)
    )
    if ringed:
        # the ring test already found this frame's spheres ringed: one batch, one look
        disclike[:] = False
        donutlike[:] = False
    keep = ringlike | disclike | donutlike
    py, px = py[keep], px[keep]
    donutlike = donutlike[keep]
    order = np.argsort(-a[py, px])
    kn = np.array(list(known), np.float64).reshape(-1, 2)
    out: list[Target] = []
    depths: list[float] = []
    h, w = norm.shape
    stats = sector_stats(norm, px[order], py[order], radius_px, p)
    for j, i in enumerate(order):
        x, y = float(px[i]), float(py[i])
        if x < radius_px or y < radius_px or x > w - 1 - radius_px or y > h - 1 - radius_px:
            continue
        sign = 1 if resp[py[i], px[i]] > med else -1
        if donutlike[i]:
            sign = 0
        if sign != 0 and sign not in p.signs:
            continue
        if len(kn) and float(np.min(np.hypot(kn[:, 0] - x, kn[:, 1] - y))) < 2.0 * radius_px:
            continue
        if any(math.hypot(x - o.x, y - o.y) < 2.0 * radius_px for o in out):
            continue
        ok, contrast = profile_test_stats(stats, j, sign, p)
        if not ok:
            continue
        score = float(np.clip(a[py[i], px[i]] / (2 * level), 0.0, 1.0))
        out.append(Target(x, y, radius_px, score=score))
        depths.append(contrast)
    return _one_population(out, np.array(depths), p)


def _one_population(found: list[Target], depths: np.ndarray, p: ProfileSphereParams) -> list[Target]:
    """The candidates whose contrast lies in the densest band of width ``depth_band``
    (a factor): the spheres of one batch are alike, so in one frame they share one
    contrast, while debris specks that the optics blur into the same disc vary.
    Fewer than ``min_population`` alike: nothing is kept."""
    if len(found) == 0:
        return []
    ld = np.log(np.maximum(depths, 1e-6))
    half = 0.5 * math.log(p.depth_band)
    counts = np.array([np.count_nonzero(np.abs(ld - c) <= half) for c in ld])
    best = int(np.argmax(counts))
    if counts[best] < p.min_population:
        return []
    centre = float(np.median(ld[np.abs(ld - ld[best]) <= half]))
    return [t for t, v in zip(found, ld) if abs(v - centre) <= half]


__all__ = ["ProfileSphereParams", "find_profile_spheres", "profile_test"]
