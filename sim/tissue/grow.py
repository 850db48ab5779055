"""Region growth from sampled shape values (seed paper III.A.4), in pixels.

A random spline whose length is the fibre length and whose curliness grows as solidity
falls; ``branches`` adds side splines from random points of the first (a side branch
splits its parent, so ``j`` side branches make ``1 + 2j`` skeleton branches); ellipses on
points along the splines whose minor axis is the thickness; then the region is dilated
(exactly, through the distance transform; eroded when the drawing overshoots) until its
area matches the sampled area.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from oetdm.sim.tissue.features import FEATURES
from scipy import ndimage as ndi
from scipy.interpolate import splev, splprep

_I = {name: k for k, name in enumerate(FEATURES)}


def random_spline(
    rng: np.random.Generator,
    length_px: float,
    solidity: float,
    start: tuple[float, float] = (0.0, 0.0),
    heading: float | None = None,
) -> np.ndarray:
    """Points (x, y) along a random smooth curve of about ``length_px``, spaced ≤ 1 px;
    the heading turns by a normal angle of std ``2.5 (1 - solidity)`` rad per knot."""
    n_knots = int(np.clip(round(length_px / 12.0), 3, 9))
    step = length_px / (n_knots - 1)
    theta = rng.uniform(0, 2 * math.pi) if heading is None else heading
    turn = 2.5 * (1.0 - float(np.clip(solidity, 0.0, 1.0)))
    pts = [np.asarray(start, float)]
    for _ in range(n_knots - 1):
        theta += rng.normal(0.0, turn)
        pts.append(pts[-1] + step * np.array([math.cos(theta), math.sin(theta)]))
    p = np.array(pts)
    tck, _ = splprep(p.T, k=min(3, len(p) - 1), s=0)
    u = np.linspace(0, 1, max(8, int(length_px * 2)))
    x, y = splev(u, tck)
    curve = np.stack([x, y], axis=1)
    seg = np.hypot(*np.diff(curve, axis=0).T)
    total = float(seg.sum())
    if total > 0:  # rescale to the asked length
        curve = curve[0] + (curve - curve[0]) * (length_px / total)
    return curve


def skeleton_curves(rng: np.random.Generator, length_px: float, solidity: float, branches: int) -> list[np.ndarray]:
    """The main spline and its side splines (total length ≈ ``length_px``)."""
    side = max(0, int(round((branches - 1) / 2)))
    main_len = length_px / (1.0 + 0.4 * side)
    curves = [random_spline(rng, main_len, solidity)]
    for _ in range(side):
        main = curves[0]
        k = int(rng.integers(len(main) // 5, max(len(main) // 5 + 1, 4 * len(main) // 5)))
        d = main[min(k + 1, len(main) - 1)] - main[max(k - 1, 0)]
        ang = math.atan2(d[1], d[0]) + rng.choice([-1, 1]) * rng.uniform(0.6, 1.6)
        curves.append(random_spline(rng, 0.4 * main_len, solidity, tuple(main[k]), ang))
    return curves


def _draw(curves: list[np.ndarray], thickness_px: float, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Canvas with ellipses (minor axis = thickness across the curve, major 1.15×) at
    points every ~thickness/3 along the curves; returns ``(mask, offset_xy)``."""
    allp = np.vstack(curves)
    lo = np.floor(allp.min(axis=0)) - pad
    hi = np.ceil(allp.max(axis=0)) + pad
    w, h = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    canvas = np.zeros((h, w), np.uint8)
    half_minor = max(thickness_px / 2.0 - 0.5, 0.0)
    half_major = max(0.575 * thickness_px - 0.5, 0.0)
    spacing = max(1, int(thickness_px / 3))
    for c in curves:
        d = np.gradient(c, axis=0) if len(c) > 1 else np.array([[1.0, 0.0]])
        for k in range(0, len(c), spacing):
            x, y = c[k] - lo
            ang = math.degrees(math.atan2(d[k, 1], d[k, 0]))
            cv2.ellipse(canvas, ((float(x), float(y)), (2 * half_major + 1, 2 * half_minor + 1), ang), 1, -1)
    return canvas, lo


def grow_region(shape_values: np.ndarray, pixel_size_um: float, rng: np.random.Generator) -> np.ndarray:
    """A binary region (tight crop, uint8) grown from one raw feature vector (µm units)."""
    px = pixel_size_um
    area = max(float(shape_values[_I["area"]]) / px**2, 1.0)
    thick = max(float(shape_values[_I["thickness"]]) / px, 1.0)
    length = max(float(shape_values[_I["fibre_length"]]) / px, 1.0)
    solidity = float(shape_values[_I["solidity"]])
    branches = int(shape_values[_I["branches"]])
    thick = min(thick, 2.0 * math.sqrt(area / math.pi))  # no thicker than a disk of that area
    drawn = length - 0.25 * thick  # a tube's skeleton runs on into its rounded ends
    curves = skeleton_curves(rng, drawn, solidity, branches) if drawn > 2 else [np.zeros((1, 2))]
    pad = int(math.ceil(thick + math.sqrt(area) + 2))
    for _ in range(4):
        mask, _ = _draw(curves, thick, pad)
        got = int(mask.sum())
        if got <= 1.05 * area or thick <= 1.0:
            break
        thick = max(1.0, thick * math.sqrt(area / got))
    mask = fit_to_area(mask, area)
    ys, xs = np.nonzero(mask)
    return mask[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]


def fit_to_area(mask: np.ndarray, area_px: float) -> np.ndarray:
    """The mask dilated (or, when too large, eroded) through its distance transform to
    exactly ``area_px`` pixels (ties broken towards the centroid), uint8."""
    m = mask > 0
    target = max(int(round(area_px)), 1)
    have = int(m.sum())
    if have == target:
        return mask.astype(np.uint8)
    ys, xs = np.nonzero(m)
    yy, xx = np.indices(m.shape)
    towards = np.hypot(yy - ys.mean(), xx - xs.mean()) * 1e-3
    if have > target:
        key = np.where(m, ndi.distance_transform_edt(m) - towards, -np.inf)
    else:
        key = np.where(m, np.inf, -ndi.distance_transform_edt(~m) - towards)
    flat = (
        np.argpartition(key.ravel(), key.size - target)[key.size - target :]
        if target < key.size
        else np.arange(key.size)
    )
    out: np.ndarray = np.zeros(m.size, np.uint8)
    out[flat] = 1
    out = out.reshape(m.shape)
    if have > target:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(out, connectivity=8)
        if n > 2:
            out = (lab == 1 + int(np.argmax(stats[1:, 4]))).astype(np.uint8)
    return out
