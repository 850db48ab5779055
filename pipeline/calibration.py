"""Camera <-> projector (DMD) calibration (seed paper II.B, DESIGN §4.1).

Procedure: the DMD shows a grid of dots, first all together, then — alternately by
rows and by columns — subsets that spell each dot's row and column index in binary,
each bit shown together with its complement (so a bit is read by comparing two frames
and needs no threshold). A dark frame is subtracted from every frame. Dots are found in
the "all dots" frame as blobs with sub-pixel, intensity-weighted centroids; each dot's
code is read at its centroid in the bit frames; weakly coded dots are dropped. Pairs
(camera px, DMD px) are screened by a RANSAC homography and then by the residuals of a
smooth fit (iterated gating), and a 2-D polynomial (default degree 5, captures radial
lens distortion) is fitted in each direction. A random tenth of the dots is held out
and reported separately.

The result is a :class:`Calibration`, saved as versioned JSON for the rig config.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

FORMAT = "oetdm-calibration"
FORMAT_VERSION = 1


# ------------------------------------------------------------------ patterns
@dataclass(frozen=True)
class DotPatternParams:
    """The dot grid, DMD px: pitch between dots, dot radius, margin to the DMD edge."""

    pitch: int = 32
    radius: int = 3
    margin: int = 16


def dot_grid(dmd_shape: tuple[int, int], p: DotPatternParams = DotPatternParams()) -> tuple[np.ndarray, np.ndarray]:
    """Dot centres: x positions of the columns and y positions of the rows, DMD px."""
    h, w = dmd_shape
    xs = np.arange(p.margin, w - p.margin + 1, p.pitch, dtype=float)
    ys = np.arange(p.margin, h - p.margin + 1, p.pitch, dtype=float)
    return xs, ys


def _bits(n: int) -> int:
    return max(int(math.ceil(math.log2(max(n, 2)))), 1)


@dataclass(frozen=True)
class CalibrationPattern:
    """One projector frame of the sequence: ``kind`` in {"dark", "all", "row", "col"},
    ``bit`` index, ``inverse`` for the complement frame."""

    kind: str
    bit: int
    inverse: bool
    image: np.ndarray


def calibration_patterns(
    dmd_shape: tuple[int, int], p: DotPatternParams = DotPatternParams()
) -> list[CalibrationPattern]:
    """The whole sequence (uint8 DMD images): dark, all dots, then row and column bits
    alternately, each followed by its complement."""
    xs, ys = dot_grid(dmd_shape, p)
    nbx, nby = _bits(len(xs)), _bits(len(ys))
    ii, jj = np.meshgrid(np.arange(len(ys)), np.arange(len(xs)), indexing="ij")

    def draw(sel: np.ndarray) -> np.ndarray:
        img = np.zeros(dmd_shape, np.uint8)
        for i, j in zip(ii[sel], jj[sel]):
            cv2.circle(img, (int(xs[j]), int(ys[i])), p.radius, 255, -1, lineType=cv2.LINE_8)
        return img

    every = np.ones(ii.shape, bool)
    out = [
        CalibrationPattern("dark", -1, False, np.zeros(dmd_shape, np.uint8)),
        CalibrationPattern("all", -1, False, draw(every)),
    ]
    for b in range(max(nbx, nby)):
        for kind, idx, nb in (("row", ii, nby), ("col", jj, nbx)):
            if b >= nb:
                continue
            on = ((idx >> b) & 1).astype(bool)
            out.append(CalibrationPattern(kind, b, False, draw(on)))
            out.append(CalibrationPattern(kind, b, True, draw(~on)))
    return out


# ------------------------------------------------------------------ dots
@dataclass(frozen=True)
class DotDetectionParams:
    """Blob detection in a dark-subtracted frame (camera px)."""

    smooth_sigma: float = 1.5
    min_snr: float = 6.0  # peak over robust noise of the smoothed difference
    min_area: int = 6
    max_area: int = 600
    min_code_contrast: float = 0.3  # |bit - complement| / all-dots level, every bit


def robust_noise(image: np.ndarray) -> float:
    """Noise rms from the median absolute deviation (a sparse subsample)."""
    sub = image[::7, ::7].ravel()
    med = float(np.median(sub))
    return 1.4826 * float(np.median(np.abs(sub - med))) + 1e-9


def detect_dots(diff: np.ndarray, p: DotDetectionParams = DotDetectionParams()) -> np.ndarray:
    """Sub-pixel centroids ``(n, 2)`` (x, y camera px) of bright blobs in a
    dark-subtracted frame."""
    g = cv2.GaussianBlur(diff.astype(np.float32), (0, 0), p.smooth_sigma)
    noise = robust_noise(g)
    mask = (g > p.min_snr * noise).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros((0, 2))
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    wts = g[ys, xs] - p.min_snr * noise * 0.5
    sw = np.bincount(lab, wts, n)
    cx = np.bincount(lab, wts * xs, n) / np.maximum(sw, 1e-9)
    cy = np.bincount(lab, wts * ys, n) / np.maximum(sw, 1e-9)
    area = stats[:, cv2.CC_STAT_AREA]
    ok = (area >= p.min_area) & (area <= p.max_area)
    ok[0] = False
    return np.stack([cx[ok], cy[ok]], axis=1)


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at points ``(n, 2)``."""
    m = xy.astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(
        image, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    ).ravel()


def blurred_at(image: np.ndarray, xy: np.ndarray, sigma: float, dark: np.ndarray | None = None) -> np.ndarray:
    """``cv2.GaussianBlur(image - dark, (0, 0), sigma)`` sampled bilinearly (as ``cv2.remap``
    does with float maps, 0 off the image) at points ``(n, 2)`` (x, y px), worked out only in
    the windows the points read: a calibration decodes some twenty frames at a few hundred
    dots, and subtracting the dark from each whole frame and blurring it was most of the
    decoding's cost. The same sums as the whole image's blur (its kernel, reflected
    borders) in float64: equal to some 1e-7."""
    ksize = int(round(sigma * 8 + 1)) | 1  # OpenCV's kernel size for float images
    half = ksize // 2
    kernel = cv2.getGaussianKernel(ksize, sigma, cv2.CV_64F).ravel()
    h, w = image.shape
    q = np.asarray(xy, float).reshape(-1, 2)
    fl = np.floor(q)
    x0, y0 = fl[:, 0].astype(np.int64), fl[:, 1].astype(np.int64)
    fx, fy = q[:, 0] - fl[:, 0], q[:, 1] - fl[:, 1]
    taps = np.arange(-half, half + 2)  # the kernel's reach round both bilinear neighbours
    wx = np.zeros((len(q), len(taps)))
    wy = np.zeros((len(q), len(taps)))
    wx[:, :-1] += (1 - fx)[:, None] * kernel
    wx[:, 1:] += fx[:, None] * kernel
    wy[:, :-1] += (1 - fy)[:, None] * kernel
    wy[:, 1:] += fy[:, None] * kernel
    cols = _reflect101(x0[:, None] + taps, w)
    rows = _reflect101(y0[:, None] + taps, h)
    win = image[rows[:, :, None], cols[:, None, :]].astype(np.float64)
    if dark is not None:
        win -= dark[rows[:, :, None], cols[:, None, :]]
    val = np.einsum("ni,nij,nj->n", wy, win, wx)
    # remap reads 0 beyond the image, where the windows would read reflected pixels
    off = (x0 < 0) | (y0 < 0) | (x0 + 1 > w - 1) | (y0 + 1 > h - 1)
    if off.any():  # a point at the image's rim: the whole image's way, for those alone
        full = cv2.GaussianBlur(
            (image.astype(np.float32) - (0 if dark is None else dark.astype(np.float32))), (0, 0), sigma
        )
        val[off] = _sample(full, q[off])
    return val


def _reflect101(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices reflected into ``[0, n)`` as OpenCV's ``BORDER_REFLECT_101`` (``gfedcb|abcdefgh|gfedcba``)."""
    period = 2 * (n - 1)
    r = np.abs(idx) % period if n > 1 else np.zeros_like(idx)
    return np.where(r > n - 1, period - r, r)


def decode_dots(
    centroids: np.ndarray,
    frames: dict[tuple[str, int, bool], np.ndarray],
    all_frame: np.ndarray,
    p: DotDetectionParams = DotDetectionParams(),
    dark: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row and column index of each dot from the bit frames (dark-subtracted, or raw with
    ``dark`` given, which is then subtracted where they are read) and a mask of dots whose
    every bit was clear."""
    sig = p.smooth_sigma
    ref = blurred_at(all_frame, centroids, sig)
    row = np.zeros(len(centroids), int)
    col = np.zeros(len(centroids), int)
    ok = ref > 0
    for (kind, bit, inverse), img in frames.items():
        if inverse:
            continue
        a = blurred_at(img, centroids, sig, dark)
        b = blurred_at(frames[(kind, bit, True)], centroids, sig, dark)
        on = a > b
        ok &= np.abs(a - b) > p.min_code_contrast * np.maximum(ref, 1e-9)
        if kind == "row":
            row |= on.astype(int) << bit
        else:
            col |= on.astype(int) << bit
    return row, col, ok


# ------------------------------------------------------------------ fitting
def poly_terms(uv: np.ndarray, degree: int) -> np.ndarray:
    """Monomials ``u^i v^j`` (i + j <= degree) of normalised points ``(n, 2)``."""
    u, v = uv[:, 0], uv[:, 1]
    cols = [u**i * v ** (d - i) for d in range(degree + 1) for i in range(d + 1)]
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class PolyMap:
    """A 2-D polynomial point map: ``out = terms((in - centre) / scale) @ coef``."""

    degree: int
    centre: tuple[float, float]
    scale: float
    coef: np.ndarray  # (n_terms, 2)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        q = np.asarray(xy, float)
        flat = q.reshape(-1, 2)
        uv = (flat - np.asarray(self.centre)) / self.scale
        return (poly_terms(uv, self.degree) @ self.coef).reshape(q.shape)

    def to_json(self) -> dict:
        return {"degree": self.degree, "centre": list(self.centre), "scale": self.scale, "coef": self.coef.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> PolyMap:
        return cls(int(d["degree"]), tuple(d["centre"]), float(d["scale"]), np.asarray(d["coef"], float))


def fit_poly_map(src: np.ndarray, dst: np.ndarray, degree: int, shape: tuple[int, int]) -> PolyMap:
    """Least-squares polynomial map ``src -> dst``, inputs normalised over ``shape``."""
    h, w = shape
    centre = ((w - 1) / 2, (h - 1) / 2)
    scale = max(h, w) / 2
    a = poly_terms((src - np.asarray(centre)) / scale, degree)
    coef, *_ = np.linalg.lstsq(a, dst, rcond=None)
    return PolyMap(degree, centre, scale, coef)


@dataclass(frozen=True)
class FitParams:
    """Fitting: polynomial degree, RANSAC gate (camera px), residual gate, hold-out."""

    degree: int = 5
    ransac_px: float = 6.0
    gate_sigmas: float = 4.0
    gate_floor_dmd_px: float = 0.6
    iterations: int = 4
    holdout_fraction: float = 0.1
    seed: int = 0


@dataclass
class Calibration:
    """Fitted camera <-> DMD mapping. Residuals are DMD px (fit dots and held-out dots)."""

    camera_to_dmd_map: PolyMap
    dmd_to_camera_map: PolyMap
    dmd_shape: tuple[int, int]
    camera_shape: tuple[int, int]
    rms_px: float
    max_px: float
    holdout_rms_px: float
    holdout_max_px: float
    n_dots: int
    n_rejected: int
    fit_seconds: float
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    extras: dict = field(default_factory=dict)

    def camera_to_dmd(self, xy: np.ndarray) -> np.ndarray:
        """Camera px (..., 2) -> DMD px (..., 2)."""
        return self.camera_to_dmd_map(xy)

    def dmd_to_camera(self, xy: np.ndarray) -> np.ndarray:
        """DMD px (..., 2) -> camera px (..., 2)."""
        return self.dmd_to_camera_map(xy)

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "created": self.created,
            "dmd_shape": list(self.dmd_shape),
            "camera_shape": list(self.camera_shape),
            "model": "polynomial",
            "camera_to_dmd": self.camera_to_dmd_map.to_json(),
            "dmd_to_camera": self.dmd_to_camera_map.to_json(),
            "residuals_dmd_px": {
                "rms": self.rms_px,
                "max": self.max_px,
                "holdout_rms": self.holdout_rms_px,
                "holdout_max": self.holdout_max_px,
            },
            "n_dots": self.n_dots,
            "n_rejected": self.n_rejected,
            "fit_seconds": self.fit_seconds,
            "extras": self.extras,
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def from_json(cls, d: dict) -> Calibration:
        if d.get("format") != FORMAT:
            raise ValueError(f"not a calibration file (format {d.get('format')!r})")
        if int(d.get("version", -1)) != FORMAT_VERSION:
            raise ValueError(f"unsupported calibration version {d.get('version')!r} (need {FORMAT_VERSION})")
        r = d["residuals_dmd_px"]
        return cls(
            PolyMap.from_json(d["camera_to_dmd"]),
            PolyMap.from_json(d["dmd_to_camera"]),
            tuple(d["dmd_shape"]),
            tuple(d["camera_shape"]),
            float(r["rms"]),
            float(r["max"]),
            float(r["holdout_rms"]),
            float(r["holdout_max"]),
            int(d["n_dots"]),
            int(d["n_rejected"]),
            float(d["fit_seconds"]),
            d.get("created", ""),
            d.get("extras", {}),
        )

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read calibration {path}: {exc}") from None
        return cls.from_json(data)


def fit_calibration(
    cam: np.ndarray,
    dmd: np.ndarray,
    dmd_shape: tuple[int, int],
    camera_shape: tuple[int, int],
    p: FitParams = FitParams(),
) -> Calibration:
    """Fit both directions from paired points ``(n, 2)``, rejecting outliers."""
    t0 = time.perf_counter()
    cam = np.asarray(cam, float)
    dmd = np.asarray(dmd, float)
    n = len(cam)
    need = (p.degree + 1) * (p.degree + 2) // 2
    if n < max(need + 4, 8):
        raise ValueError(f"too few calibration dots: {n} (need at least {max(need + 4, 8)})")
    good = np.ones(n, bool)
    if n >= 4:
        _, inl = cv2.findHomography(dmd, cam, cv2.RANSAC, p.ransac_px, maxIters=2000, confidence=0.999)
        if inl is not None:
            good = inl.ravel().astype(bool)
    rng = np.random.default_rng(p.seed)
    hold = rng.random(n) < p.holdout_fraction
    fit = good & ~hold
    for _ in range(p.iterations):
        c2d = fit_poly_map(cam[fit], dmd[fit], p.degree, camera_shape)
        res = np.hypot(*(c2d(cam) - dmd).T)
        mad = 1.4826 * float(np.median(res[fit]))
        gate = max(p.gate_sigmas * mad, p.gate_floor_dmd_px)
        new = good & ~hold & (res < gate)
        if new.sum() < need + 4 or np.array_equal(new, fit):
            fit = new if new.sum() >= need + 4 else fit
            break
        fit = new
    c2d = fit_poly_map(cam[fit], dmd[fit], p.degree, camera_shape)
    d2c = fit_poly_map(dmd[fit], cam[fit], p.degree, dmd_shape)
    res = np.hypot(*(c2d(cam) - dmd).T)
    gate = max(p.gate_sigmas * 1.4826 * float(np.median(res[fit])), p.gate_floor_dmd_px)
    held = hold & good & (res < 3 * gate)  # held-out dots that are not gross mismatches
    rms = float(np.sqrt(np.mean(res[fit] ** 2)))
    hres = res[held]
    (dr, dc), (cr, cc) = dmd_shape, camera_shape  # plain 2-tuples (a shape read from a file is a list)
    return Calibration(
        c2d,
        d2c,
        (dr, dc),
        (cr, cc),
        rms,
        float(res[fit].max()),
        float(np.sqrt(np.mean(hres**2))) if len(hres) else float("nan"),
        float(hres.max()) if len(hres) else float("nan"),
        int(fit.sum()),
        int(n - fit.sum() - held.sum()),
        time.perf_counter() - t0,
        extras={"n_holdout": int(held.sum())},
    )


# ------------------------------------------------------------------ procedure
@dataclass(frozen=True)
class CalibrationParams:
    """The whole procedure: patterns, dot detection, fitting, frames averaged per pattern."""

    pattern: DotPatternParams = field(default_factory=DotPatternParams)
    dots: DotDetectionParams = field(default_factory=DotDetectionParams)
    fit: FitParams = field(default_factory=FitParams)
    frames_per_pattern: int = 1


def pair_dots(
    frames: dict[tuple[str, int, bool], np.ndarray],
    dark: np.ndarray,
    all_dots: np.ndarray,
    dmd_shape: tuple[int, int],
    p: CalibrationParams = CalibrationParams(),
) -> tuple[np.ndarray, np.ndarray]:
    """Camera centroids and their DMD coordinates from raw frames of the sequence."""
    dark32 = dark.astype(np.float32)
    all_diff = np.subtract(all_dots, dark32, dtype=np.float32)
    cents = detect_dots(all_diff, p.dots)
    # the bit frames are read at the dots alone (the dark subtracted there)
    row, col, ok = decode_dots(cents, frames, all_diff, p.dots, dark=dark32)
    xs, ys = dot_grid(dmd_shape, p.pattern)
    ok &= (row < len(ys)) & (col < len(xs))
    dmd = np.stack([xs[col[ok]], ys[row[ok]]], axis=1)
    cam = cents[ok]
    # a code seen twice is ambiguous (a stray spot copying a dot's code): keep neither
    codes = row[ok] * len(xs) + col[ok]
    uniq, counts = np.unique(codes, return_counts=True)
    single = np.isin(codes, uniq[counts == 1])
    return cam[single], dmd[single]


def run_calibration(
    show: Callable[[np.ndarray], None],
    grab: Callable[[], np.ndarray],
    dmd_shape: tuple[int, int],
    p: CalibrationParams = CalibrationParams(),
) -> Calibration:
    """Project the sequence with ``show(image)``, capture each with ``grab()``, fit."""
    t0 = time.perf_counter()
    captured: dict = {}
    camera_shape: tuple[int, int] | None = None
    for pat in calibration_patterns(dmd_shape, p.pattern):
        show(pat.image)
        if p.frames_per_pattern <= 1:
            acc = np.array(grab())  # a copy in the camera's type: read as float where it is used
        else:
            acc = np.array(grab(), np.float32)  # a copy: summed in place
            for _ in range(p.frames_per_pattern - 1):
                acc += np.asarray(grab(), np.float32)
            acc /= p.frames_per_pattern
        camera_shape = acc.shape
        captured[(pat.kind, pat.bit, pat.inverse)] = acc
    show(np.zeros(dmd_shape, np.uint8))
    dark = captured.pop(("dark", -1, False))
    all_dots = captured.pop(("all", -1, False))
    cam, dmd = pair_dots(captured, dark, all_dots, dmd_shape, p)
    assert camera_shape is not None  # the sequence has patterns (the dark and all-dots ones at least)
    cal = fit_calibration(cam, dmd, dmd_shape, camera_shape, p.fit)
    cal.extras["procedure_seconds"] = time.perf_counter() - t0
    cal.extras["n_paired"] = int(len(cam))
    return cal


def ground_truth_error(
    cal: Calibration,
    true_dmd_to_camera: Callable[[np.ndarray], np.ndarray],
    dmd_shape: tuple[int, int],
    margin: float = 16.0,
    step: float = 8.0,
    camera_shape: tuple[int, int] | None = None,
) -> tuple[float, float]:
    """RMS and max of ``cal.camera_to_dmd`` against a true mapping on a dense grid of
    DMD points (``margin`` in from the DMD edge) seen by the camera, DMD px."""
    h, w = dmd_shape
    gx, gy = np.meshgrid(np.arange(margin, w - margin + 1e-9, step), np.arange(margin, h - margin + 1e-9, step))
    d = np.stack([gx.ravel(), gy.ravel()], 1)
    c = true_dmd_to_camera(d)
    if camera_shape is not None:
        ch, cw = camera_shape
        inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] <= cw - 1) & (c[:, 1] <= ch - 1)
        d, c = d[inside], c[inside]
    err = np.hypot(*(cal.camera_to_dmd(c) - d).T)
    return float(np.sqrt(np.mean(err**2))), float(err.max())


__all__ = [
    "Calibration",
    "CalibrationParams",
    "CalibrationPattern",
    "DotDetectionParams",
    "DotPatternParams",
    "FitParams",
    "PolyMap",
    "calibration_patterns",
    "blurred_at",
    "decode_dots",
    "detect_dots",
    "dot_grid",
    "fit_calibration",
    "ground_truth_error",
    "pair_dots",
    "run_calibration",
    "asdict",
]
