"""Sign-agnostic robot detection: the cogwheel found by where its edges are, not by
whether it is brighter or darker than the substrate.

What is physically fixed is the geometry (tooth count, diameters, chamber, opening: the
rig's :class:`~pipeline.shapes.CogwheelShape` and nominal pixel size); what a rig varies
is the look (body darker or lighter, outline dark or bright, blur, glow, noise). So the
frame is reduced to its *edge energy* — the smoothed gradient magnitude of the
flat-fielded frame, which is the same for a dark or a bright edge — and matched against
the cogwheel's contours (outer outline with teeth and slot, chamber and slot walls) drawn
as bands of the same width:

1. candidates: normalised cross-correlation of the downsampled edge energy with the
   rotation-averaged contour (rings at the chamber, root and tip radii), at a few
   apparent sizes (the pixel size may be off the nominal one by ±15 %); local maxima above
   a threshold taken from the response map's own median and spread;
2. per candidate, at full resolution: apparent size from the radial profile of the edge
   energy, heading from the circular correlation of its polar profile with the
   template's, centre from the NCC of the rotated contour template over the visible part
   of the frame (robots cut by the border). The NCC is the detection's score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from oetdm.pipeline.detect_robots import polar_offsets
from oetdm.pipeline.median import median
from oetdm.pipeline.shapes import CogwheelShape


@dataclass(frozen=True)
class EdgeRobotParams:
    """Parameters of the edge-based robot search (camera px unless marked)."""

    edge_sigma: float = 1.6  # smoothing of the gradient magnitude into a band, px
    band_sigma: float = 1.6  # width of the template's contour bands, px
    sizes: tuple[float, ...] = (0.88, 1.0, 1.14)  # apparent size / nominal, trial sizes
    size_range: tuple[float, float] = (0.82, 1.22)  # allowed apparent size of a robot
    candidate_min: float = 0.12  # small-scale ring NCC needed for a candidate
    candidate_mads: float = 3.0  # ... and this many robust spreads above the map's median
    border_candidate_ratio: float = 0.6  # of that threshold within a robot radius of the border
    max_candidates: int = 40
    energy_clip_percentile: float = 98.0  # the coarse edge energy is clipped at this percentile
    # robots centred outside the frame (up to half a radius): candidates from the NCC
    # over the visible part, at most this many per frame
    max_outside_candidates: int = 8
    min_score: float = 0.42  # full-resolution contour NCC of a robot
    border_score: float = 0.5  # ... for a robot cut by the border
    # ... and for one of which less than a third shows (a few teeth and a bit of rim
    # match clutter too: tuning draws, true >= 0.75, false <= 0.49)
    small_visible_score: float = 0.65
    search_px: int = 6
    iterations: int = 4
    give_up_score: float = 0.32  # a candidate this poor after two steps is dropped early
    # ... and one this poor after its first half-resolution step (tuning draws: robots
    # >= 0.25 there, nine in ten non-robots below 0.21, half below 0.13)
    first_step_score: float = 0.17
    angle_step_deg: float = 1.0


@dataclass(frozen=True)
class EdgeTemplate:
    """Contour bands of the cogwheel at heading 0 and one apparent size."""

    image: np.ndarray  # (2K+1)^2 float32, centre (K, K)
    half: int
    radii: np.ndarray
    polar_fft_conj: np.ndarray  # of the polar profile (rows mean-removed)
    radial: np.ndarray  # rotation-averaged profile over ``radii``
    size: float


def _fill(shape: tuple[int, int], pts: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], 1, cv2.LINE_8, shift=4)
    return m


_OFFSETS: dict[tuple[bytes, int], tuple[np.ndarray, np.ndarray]] = {}


def _offsets(radii: np.ndarray, n_ang: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~pipeline.detect_robots.polar_offsets` looked up by the radii's bytes (a
    tuple of a few hundred floats as the cache key cost more than the sampling)."""
    key = (np.ascontiguousarray(radii, np.float64).tobytes(), n_ang)
    got = _OFFSETS.get(key)
    if got is None:
        if len(_OFFSETS) > 256:
            _OFFSETS.clear()
        got = _OFFSETS[key] = polar_offsets(tuple(float(r) for r in radii), n_ang)
    return got


def polar(image: np.ndarray, cx: float, cy: float, radii: np.ndarray, n_ang: int) -> np.ndarray:
    """Bilinear samples of ``image`` on circles about ``(cx, cy)`` (0 outside)."""
    ox, oy = _offsets(radii, n_ang)
    return cv2.remap(
        image,
        ox + np.float32(cx),
        oy + np.float32(cy),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )


@lru_cache(maxsize=64)
def edge_template(
    shape: CogwheelShape, pixel_size_um: float, size: float, band_sigma: float, angle_step_deg: float
) -> EdgeTemplate:
    """The contour-band template for apparent ``size`` (1 = nominal pixel size)."""
    os_ = 4
    px = pixel_size_um / size
    r_px = shape.outer_radius / px
    half = int(math.ceil(r_px + 3 * band_sigma + 2))
    n = (2 * half + 1) * os_
    c = (n - 1) / 2
    sc = os_ / px
    full = _fill((n, n), shape.outline(1440) * sc + c)
    chamber = _fill((n, n), shape.chamber_outline(360) * sc + c)
    k = np.ones((3, 3), np.uint8)
    lines = np.maximum(
        cv2.morphologyEx(full, cv2.MORPH_GRADIENT, k), cv2.morphologyEx(chamber * full, cv2.MORPH_GRADIENT, k)
    ).astype(np.float32)
    t: np.ndarray = cv2.resize(lines, (2 * half + 1, 2 * half + 1), interpolation=cv2.INTER_AREA)
    t = cv2.GaussianBlur(t, (0, 0), band_sigma)
    t = t / max(float(t.max()), 1e-6)  # float32 still
    radii = np.arange(max(0.5 * shape.chamber_radius / px, 3.0), r_px + 2 * band_sigma + 2, 1.0)
    n_ang = int(round(360 / angle_step_deg))
    pol = polar(t, half, half, radii, n_ang)
    radial = pol.mean(axis=1)
    pol = pol - radial[:, None]
    return EdgeTemplate(t.astype(np.float32), half, radii, np.conj(np.fft.rfft(pol, axis=1)), radial, size)


def edge_energy(norm: np.ndarray, sigma: float) -> np.ndarray:
    """Smoothed gradient magnitude of a flat-fielded image (float32): the same for dark
    and bright edges."""
    g = cv2.GaussianBlur(norm, (0, 0), 0.8)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0, scale=1 / 32)
    gy = cv2.Scharr(g, cv2.CV_32F, 0, 1, scale=1 / 32)
    mag = cv2.magnitude(gx, gy)
    return cv2.GaussianBlur(mag, (0, 0), sigma) if sigma > 0 else mag


@lru_cache(maxsize=16)
def _ring_template(
    shape: CogwheelShape, pixel_size_um: float, size: float, scale: int, band_sigma: float
) -> np.ndarray:
    """Rotation average of the contour template, downsampled ``scale``x."""
    t = edge_template(shape, pixel_size_um, size, band_sigma, 1.0).image
    h = t.shape[0]
    c = (h - 1) / 2
    acc = np.zeros_like(t)
    for a in np.arange(24) * 15.0:
        m = cv2.getRotationMatrix2D((c, c), a, 1.0)
        acc += cv2.warpAffine(t, m, (h, h), flags=cv2.INTER_LINEAR)
    s = max(int(round(h / scale)) | 1, 3)
    return cv2.resize(acc / 24, (s, s), interpolation=cv2.INTER_AREA)


def ring_response(
    energy_small: np.ndarray, scale: int, shape: CogwheelShape, pixel_size_um: float, size: float, band_sigma: float
) -> np.ndarray:
    """NCC map of the rotation-averaged contour at apparent ``size`` over the downsampled
    edge energy, one value per pixel of ``energy_small`` (robots centred outside the
    frame reach in through a zero border)."""
    t = _ring_template(shape, pixel_size_um, round(size, 2), scale, band_sigma)
    k = t.shape[0] // 2
    img = cv2.copyMakeBorder(energy_small, k, k, k, k, cv2.BORDER_CONSTANT, value=0.0)
    res = cv2.matchTemplate(img, t, cv2.TM_CCOEFF_NORMED)
    return np.nan_to_num(res[: energy_small.shape[0], : energy_small.shape[1]], nan=0.0)


def response_threshold(res: np.ndarray, p: EdgeRobotParams) -> float:
    """The candidate bar of a response map: ``max(candidate_min, median + candidate_mads
    x MAD)`` of the map itself."""
    med = float(median(res))
    mad = float(median(np.abs(res - med))) * 1.4826
    return max(p.candidate_min, med + p.candidate_mads * mad)


def response_peaks(
    res: np.ndarray, scale: int, r_small: float, p: EdgeRobotParams, limit: int
) -> list[tuple[float, float, float]]:
    """Local maxima ``(x, y, response)`` (camera px) above the map's robust threshold:
    ``max(candidate_min, median + candidate_mads x MAD)``, strongest first."""
    thr = response_threshold(res, p)
    ksz = int(2 * round(0.7 * r_small) + 1)
    # a robot cut by the border shows only part of its contour: a lower bar near the border
    bar = np.full(res.shape, thr, np.float32)
    b = int(math.ceil(r_small))
    bar[:b, :] = bar[-b:, :] = bar[:, :b] = bar[:, -b:] = p.border_candidate_ratio * thr
    peaks = (res >= cv2.dilate(res, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (ksz, ksz)))) & (res > bar)
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-res[ys, xs])[:limit]
    return [((xs[i] + 0.5) * scale - 0.5, (ys[i] + 0.5) * scale - 0.5, float(res[ys[i], xs[i]])) for i in order]


def outside_peaks(
    energy_small: np.ndarray,
    scale: int,
    shape: CogwheelShape,
    pixel_size_um: float,
    size: float,
    p: EdgeRobotParams,
    outside: int,
    thr: float,
    limit: int,
) -> list[tuple[float, float, float]]:
    """Candidates centred outside the frame, up to ``outside`` downsampled px beyond a
    border: local maxima ``(x, y, response)`` (camera px) above ``thr`` of the NCC of the
    rotation-averaged contour over the part of it inside the frame only (a zero padding
    would dilute the part that shows), strongest first."""
    t = _ring_template(shape, pixel_size_um, round(size, 2), scale, p.band_sigma)
    k = t.shape[0] // 2
    h, w = energy_small.shape
    pad = k + outside
    img = cv2.copyMakeBorder(energy_small, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0.0)
    res = _masked_ncc(img, (pad, pad + h, pad, pad + w), t)
    res[outside : outside + h, outside : outside + w] = -1.0  # centres inside: the other map
    r_small = shape.outer_radius / pixel_size_um / scale * size
    ksz = int(2 * round(0.7 * r_small) + 1)
    peaks = (res >= cv2.dilate(res, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (ksz, ksz)))) & (res > thr)
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-res[ys, xs])[:limit]
    return [
        ((xs[i] - outside + 0.5) * scale - 0.5, (ys[i] - outside + 0.5) * scale - 0.5, float(res[ys[i], xs[i]]))
        for i in order
    ]


Rect = tuple[int, int, int, int]  # valid rows r0:r1 and columns c0:c1 of a window


def _box_sums(s: np.ndarray, k0: np.ndarray, k1: np.ndarray, l0: np.ndarray, l1: np.ndarray) -> np.ndarray:
    """Sums over the rectangles rows ``k0:k1`` x columns ``l0:l1`` (outer product of the
    row and column ranges) from the zero-padded integral image ``s``."""
    a, b = k0[:, None], k1[:, None]
    c, d = l0[None, :], l1[None, :]
    return s[b, d] - s[a, d] - s[b, c] + s[a, c]


def _masked_ncc(win: np.ndarray, rect: Rect, t: np.ndarray) -> np.ndarray:
    """NCC of template ``t`` at every offset in ``win`` (as ``cv2.matchTemplate``) over
    the window pixels inside ``rect`` only; ``win`` must be 0 outside ``rect``.

    Offsets where less than a quarter of the template falls inside ``rect`` get -1. The
    valid part of a window is a rectangle (the frame), so every sum but the
    cross-correlation is a box sum of an integral image: one ``matchTemplate`` instead of
    six.
    """
    th, tw = t.shape
    oh, ow = win.shape[0] - th + 1, win.shape[1] - tw + 1
    r0, r1, c0, c1 = rect
    i, j = np.arange(oh), np.arange(ow)
    k0, k1 = np.clip(r0 - i, 0, th), np.clip(r1 - i, 0, th)  # template rows inside, per offset
    l0, l1 = np.clip(c0 - j, 0, tw), np.clip(c1 - j, 0, tw)
    t64 = t.astype(np.float64)
    st_int, stt_int = cv2.integral2(t64, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
    n = np.maximum((k1 - k0)[:, None] * (l1 - l0)[None, :], 1).astype(np.float64)
    st = _box_sums(st_int, k0, k1, l0, l1)
    stt = _box_sums(stt_int, k0, k1, l0, l1)
    w_int, ww_int = cv2.integral2(win, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
    si = w_int[th : th + oh, tw : tw + ow] - w_int[:oh, tw : tw + ow] - w_int[th : th + oh, :ow] + w_int[:oh, :ow]
    sii = ww_int[th : th + oh, tw : tw + ow] - ww_int[:oh, tw : tw + ow] - ww_int[th : th + oh, :ow] + ww_int[:oh, :ow]
    sit = cv2.matchTemplate(win, t, cv2.TM_CCORR)
    cov = sit - si * st / n
    var = np.maximum(stt - st * st / n, 1e-12) * np.maximum(sii - si * si / n, 1e-12)
    res = np.clip(cov / np.sqrt(var), -1.0, 1.0).astype(np.float32)
    res[n < 0.25 * t.size] = -1.0
    return res


def _parabola(a: float, b: float, c: float) -> float:
    """Offset of the vertex of the parabola through ``(-1, a), (0, b), (1, c)``, clipped
    to ±0.5."""
    d = a - 2 * b + c
    return 0.0 if abs(d) < 1e-12 else min(max(0.5 * (a - c) / d, -0.5), 0.5)


def _peak(res: np.ndarray) -> tuple[float, float, float]:
    """Sub-pixel ``(column, row, value)`` of the maximum of a correlation map."""
    _, score, _, (jx, jy) = cv2.minMaxLoc(res)
    dx = dy = 0.0
    if 0 < jx < res.shape[1] - 1:
        dx = _parabola(float(res[jy, jx - 1]), float(res[jy, jx]), float(res[jy, jx + 1]))
    if 0 < jy < res.shape[0] - 1:
        dy = _parabola(float(res[jy - 1, jx]), float(res[jy, jx]), float(res[jy + 1, jx]))
    return jx + dx, jy + dy, float(score)


@dataclass(frozen=True)
class EdgeFit:
    """A refined robot pose from the edge energy (camera px, rad) with its NCC score."""

    x: float
    y: float
    theta: float
    size: float
    score: float
    visible: float  # fraction of the template inside the frame


class EdgeRefiner:
    """Refines candidate poses on one frame's edge energy, computed lazily in windows:
    first at half resolution (cheap rejection of non-robots), then at full resolution."""

    def __init__(
        self,
        norm: np.ndarray,
        shape: CogwheelShape,
        pixel_size_um: float,
        p: EdgeRobotParams,
        half: np.ndarray | None = None,
    ):
        self.norm = norm
        self.shape = shape
        self.pixel_size_um = pixel_size_um
        self.p = p
        self._half: np.ndarray | None = half  # ``norm`` at half resolution (area average), if made already

    @property
    def half_res(self) -> np.ndarray:
        if self._half is None:
            h, w = self.norm.shape
            self._half = cv2.resize(self.norm, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        return self._half

    def _energy(
        self, img: np.ndarray, x: float, y: float, half: int, sigma: float
    ) -> tuple[np.ndarray, Rect, int, int]:
        """Edge energy of the ``(2 half + 1)^2`` window about the pixel nearest ``(x, y)``
        (0 outside the frame), the rectangle of it inside the frame, and its top-left
        corner ``(x0, y0)`` in ``img``. Outside the frame the window is filled with the
        median of its inside, a flat fill, so the border makes no edge."""
        m = int(4 * sigma) + 3
        hh = half + m
        n = 2 * hh + 1
        h, w = img.shape
        x0, y0 = int(round(x)) - hh, int(round(y)) - hh
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x0 + n, w), min(y0 + n, h)
        if cx0 == x0 and cy0 == y0 and cx1 == x0 + n and cy1 == y0 + n:
            e = edge_energy(img[y0 : y0 + n, x0 : x0 + n], sigma)[m:-m, m:-m]
            return e, (0, n - 2 * m, 0, n - 2 * m), x0 + m, y0 + m
        inside = cx0 < cx1 and cy0 < cy1
        fill = float(median(img[cy0:cy1, cx0:cx1])) if inside else 1.0
        win = np.full((n, n), np.float32(fill), np.float32)
        if inside:
            win[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = img[cy0:cy1, cx0:cx1]
        e = edge_energy(win, sigma)[m:-m, m:-m]
        k = n - 2 * m
        r0, r1 = min(max(cy0 - y0 - m, 0), k), min(max(cy1 - y0 - m, 0), k)
        c0, c1 = min(max(cx0 - x0 - m, 0), k), min(max(cx1 - x0 - m, 0), k)
        out = np.zeros_like(e)
        out[r0:r1, c0:c1] = e[r0:r1, c0:c1]
        return out, (r0, r1, c0, c1), x0 + m, y0 + m

    def _size(
        self, e: np.ndarray, cx: float, cy: float, size0: float, px: float, band: float, size_window: float
    ) -> float:
        """Apparent size from the radial edge profile (1-D search within ``size_window``)."""
        lo, hi = self.p.size_range
        lo, hi = max(lo, size0 - size_window), min(hi, size0 + size_window)
        t0 = edge_template(self.shape, px, 1.0, band, self.p.angle_step_deg)
        radii = np.arange(2.0, t0.radii[-1] * self.p.size_range[1] + 2, 0.5)
        prof = polar(e, cx, cy, radii, 90).mean(axis=1)
        trial = np.arange(lo, hi + 1e-9, 0.02)
        if len(trial) == 0:
            return size0
        # the template's radial profile at every trial size (rows), correlated at once
        tr = np.interp(radii[None, :] / trial[:, None], t0.radii, t0.radial, left=0.0, right=0.0)
        a = prof - prof.mean()
        b = tr - tr.mean(axis=1, keepdims=True)
        den = np.sqrt((a * a).sum() * (b * b).sum(axis=1))
        c = (b @ a) / np.where(den > 0, den, 1.0)
        return float(trial[int(np.argmax(c))])

    def _level(
        self,
        img: np.ndarray,
        px: float,
        x: float,
        y: float,
        size: float,
        iterations: int,
        search: int,
        estimate_size_at: int,
        sigma: float,
        band: float,
        size_window: float = 0.1,
        first_score: float = -1.0,
    ) -> tuple[float, float, float, float, float]:
        """Pose iterations on one resolution level: ``(x, y, theta, size, score)``; a
        first step scoring below ``first_score`` ends them."""
        p = self.p
        tpl = edge_template(self.shape, px, round(size, 2), band, p.angle_step_deg)
        theta, score = 0.0, -1.0
        for it in range(iterations):
            half = int(math.ceil(tpl.radii[-1] * p.size_range[1] / tpl.size)) + search + 2
            e, rect, x0, y0 = self._energy(img, x, y, half, sigma)
            cx, cy = x - x0, y - y0
            if it == estimate_size_at:
                size = self._size(e, cx, cy, size, px, band, size_window)
                tpl = edge_template(self.shape, px, round(size, 2), band, p.angle_step_deg)
            prof = polar(e, cx, cy, tpl.radii, tpl.polar_fft_conj.shape[1] * 2 - 2)
            prof -= prof.mean(axis=1, keepdims=True)
            # the sum over radii of the circular correlations, as one inverse transform
            spec = (np.fft.rfft(prof, axis=1) * tpl.polar_fft_conj).sum(0)
            corr = np.fft.irfft(spec, n=prof.shape[1])
            k = int(np.argmax(corr))
            nang = len(corr)
            dk = _parabola(float(corr[(k - 1) % nang]), float(corr[k]), float(corr[(k + 1) % nang]))
            phi = (k + dk) * 2 * math.pi / nang
            theta = math.atan2(math.sin(phi), math.cos(phi))
            rot = cv2.warpAffine(
                tpl.image,
                cv2.getRotationMatrix2D((tpl.half, tpl.half), -math.degrees(theta), 1.0),
                tpl.image.shape[::-1],
                flags=cv2.INTER_LINEAR,
            )
            ix, iy = int(round(cx)), int(round(cy))
            r0, c0 = max(iy - tpl.half - search, 0), max(ix - tpl.half - search, 0)
            sub = e[r0 : iy + tpl.half + search + 1, c0 : ix + tpl.half + search + 1]
            if sub.shape[0] < rot.shape[0] or sub.shape[1] < rot.shape[1]:
                break
            vr = (
                min(max(rect[0] - r0, 0), sub.shape[0]),
                min(max(rect[1] - r0, 0), sub.shape[0]),
                min(max(rect[2] - c0, 0), sub.shape[1]),
                min(max(rect[3] - c0, 0), sub.shape[1]),
            )
            whole = vr == (0, sub.shape[0], 0, sub.shape[1])
            res = cv2.matchTemplate(sub, rot, cv2.TM_CCOEFF_NORMED) if whole else _masked_ncc(sub, vr, rot)
            jx, jy, score = _peak(res)
            nx, ny = x0 + c0 + jx + tpl.half, y0 + r0 + jy + tpl.half
            moved = math.hypot(nx - x, ny - y)
            x, y = nx, ny
            if it >= estimate_size_at and (moved < 0.3 or score < p.give_up_score):
                break
            if it == 0 and score < first_score:
                break
        return x, y, theta, size, score

    def refine(self, x: float, y: float, size: float, size_window: float = 0.1) -> EdgeFit:
        """Pose and score of a candidate at ``(x, y)`` px with apparent ``size``."""
        p = self.p
        h, w = self.norm.shape
        # half resolution: centre, size, heading; a poor match ends here
        hx, hy, theta, size, score = self._level(
            self.half_res,
            2 * self.pixel_size_um,
            (x - 0.5) / 2,
            (y - 0.5) / 2,
            size,
            p.iterations,
            max(p.search_px // 2, 2),
            1,
            0.5 * p.edge_sigma,
            0.5 * p.band_sigma,
            size_window,
            p.first_step_score,
        )
        x, y = 2 * hx + 0.5, 2 * hy + 0.5
        if score >= p.give_up_score:
            x, y, theta, size, score = self._level(
                self.norm, self.pixel_size_um, x, y, size, 2, 3, -1, p.edge_sigma, p.band_sigma
            )
        tpl = edge_template(self.shape, self.pixel_size_um, round(size, 2), p.band_sigma, p.angle_step_deg)
        vis = _visible(x, y, tpl.radii[-1] - 2 * p.band_sigma, (h, w))
        return EdgeFit(float(x), float(y), theta, float(size), float(score), vis)


def _unit_disc() -> tuple[np.ndarray, np.ndarray]:
    k = np.linspace(-1, 1, 21)
    u, v = np.meshgrid(k, k)
    disc = u**2 + v**2 <= 1
    return u[disc], v[disc]


_DISC_U, _DISC_V = _unit_disc()  # 21 x 21 samples of the unit disc


def _visible(x: float, y: float, r: float, shape: tuple[int, int]) -> float:
    """Fraction of the disc of radius ``r`` px about ``(x, y)`` inside the frame (sampled)."""
    h, w = shape
    if x - r >= -0.5 and y - r >= -0.5 and x + r <= w - 0.5 and y + r <= h - 0.5:
        return 1.0
    px, py = x + r * _DISC_U, y + r * _DISC_V
    return float(((px >= -0.5) & (px <= w - 0.5) & (py >= -0.5) & (py <= h - 0.5)).mean())


def _refine_by_border(ref: EdgeRefiner, x: float, y: float, size: float, r_px: float) -> EdgeFit:
    """A candidate's fit; one within a robot radius ``r_px`` of the border that matches
    poorly is tried again from a quarter radius nearer that border: the zero padding of
    the candidate map pulls a cut robot's peak inwards, and a start that far off fails."""
    f = ref.refine(x, y, size, size_window=0.05)
    h, w = ref.norm.shape
    d = {(-1, 0): x, (1, 0): w - 1 - x, (0, -1): y, (0, 1): h - 1 - y}
    (ux, uy), dist = min(d.items(), key=lambda kv: kv[1])
    if f.score >= ref.p.give_up_score or dist >= r_px:
        return f
    g = ref.refine(x + 0.25 * r_px * ux, y + 0.25 * r_px * uy, size, size_window=0.05)
    return g if g.score > f.score else f


def find_robots_by_edges(
    norm: np.ndarray,
    small: np.ndarray,
    scale: int,
    shape: CogwheelShape,
    pixel_size_um: float,
    p: EdgeRobotParams = EdgeRobotParams(),
    half: np.ndarray | None = None,
) -> list[EdgeFit]:
    """Robots in a flat-fielded frame (``norm``, and ``small`` = ``norm`` downsampled
    ``scale``x; ``half``: downsampled 2x, if made already) from their edges, best score
    first; every fit is returned with its score (the caller applies the thresholds).

    The apparent size is one per frame (the optics): it is measured on the strongest
    candidates of each trial size first, then every candidate is refined at that size.
    """
    coarse = 2 * scale
    es = edge_energy(small, 0.7)
    es = cv2.resize(es, (es.shape[1] // 2, es.shape[0] // 2), interpolation=cv2.INTER_AREA)
    # the strongest edges (opaque debris) are clipped: the candidates' NCC should rank by
    # where the edges lie, not by a dark blob's contrast beside a faint robot
    es = np.minimum(es, np.float32(np.percentile(es, p.energy_clip_percentile)))
    r_small = shape.outer_radius / pixel_size_um / coarse
    out = int(math.ceil(0.5 * r_small * p.size_range[1]))  # how far outside a centre may be
    ref = EdgeRefiner(norm, shape, pixel_size_um, p, half)
    lo, hi = p.size_range
    fits: list[EdgeFit] = []
    if hi - lo > 0.1:  # measure the frame's apparent size on a few strong candidates
        sizes = []
        for size in p.sizes:
            res = ring_response(es, coarse, shape, pixel_size_um, size, p.band_sigma)
            for x, y, _ in response_peaks(res, coarse, r_small * size, p, 3):
                f = ref.refine(x, y, size, size_window=0.1)
                if f.score >= p.min_score:
                    sizes.append((f.score, f.size))
                    fits.append(f)
        frame_size = float(np.median([s for _, s in sizes])) if sizes else 1.0
    else:
        frame_size = 0.5 * (lo + hi)
    res = ring_response(es, coarse, shape, pixel_size_um, frame_size, p.band_sigma)
    for x, y, _ in response_peaks(res, coarse, r_small * frame_size, p, p.max_candidates):
        if any(
            math.hypot(x - f.x, y - f.y) < 0.5 * f.size * shape.outer_radius / pixel_size_um and f.score >= p.min_score
            for f in fits
        ):
            continue
        fits.append(_refine_by_border(ref, x, y, frame_size, frame_size * shape.outer_radius / pixel_size_um))
    thr = response_threshold(res, p)
    for x, y, _ in outside_peaks(es, coarse, shape, pixel_size_um, frame_size, p, out, thr, p.max_outside_candidates):
        if any(
            math.hypot(x - f.x, y - f.y) < 0.5 * f.size * shape.outer_radius / pixel_size_um and f.score >= p.min_score
            for f in fits
        ):
            continue
        fits.append(ref.refine(x, y, frame_size, size_window=0.05))
    fits.sort(key=lambda f: -f.score)
    return fits


__all__ = [
    "EdgeFit",
    "EdgeRefiner",
    "EdgeRobotParams",
    "edge_energy",
    "edge_template",
    "find_robots_by_edges",
    "outside_peaks",
    "response_peaks",
    "response_threshold",
    "ring_response",
]
