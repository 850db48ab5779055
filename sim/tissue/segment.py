"""Cell and debris labels from brightfield images (seed paper III.A.1).

The microsphere/debris pipeline of :mod:`pipeline.detect_spheres` and
:mod:`pipeline.detect_debris` with the paper's three changes: per-image gamma
correction to a common mean intensity instead of Gaussian smoothing, no morphological
opening of the cell candidates, and an extra opening of the debris mask after its
closing. Cells are the candidates that pass the ring test. Ground-truth cells, when an
annotation is given (points CSV/JSON, or a mask image), replace the automatic ones: the
segmented region under each point (or a disk of the cell radius where there is none).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from oetdm.pipeline.detect_debris import DebrisDetectionParams, structure_mask
from oetdm.pipeline.detect_prep import component_stats, prepare_frame, validate_frame
from oetdm.pipeline.detect_robots import fill_holes, hysteresis
from oetdm.pipeline.detect_spheres import SphereDetectionParams, ring_test
from skimage.morphology import skeletonize


class AnnotationError(ValueError):
    """An annotation file that cannot be read or does not fit its image."""


@dataclass(frozen=True)
class SegmentParams:
    """Segmentation settings (gradient thresholds in relative transmission per px)."""

    target_mean: float = 0.85  # mean of every gamma-corrected image (0..1 scale)
    gamma_bounds: tuple[float, float] = (0.6, 2.0)  # γ is clamped: dense frames keep their contrast
    sphere: SphereDetectionParams = field(default_factory=lambda: SphereDetectionParams(min_ring_contrast=0.05))
    debris: DebrisDetectionParams = field(default_factory=lambda: DebrisDetectionParams(dark_level=0.9))
    debris_open_radius: int = 1
    debris_min_area: int = 3
    cell_min_area: int = 6
    cell_max_area: int = 120
    cell_radius_px: float = 3.0  # disk for an annotated cell with no segmented region
    min_deviation: float = 0.12  # |T - 1| a region pixel must show (trims the gradient halo)


@dataclass
class Segmentation:
    """Cell and debris label images (int32, 0 = background) and the gamma used."""

    cell_labels: np.ndarray
    debris_labels: np.ndarray
    gamma: float


def gamma_to_mean(
    image01: np.ndarray, target: float, bounds: tuple[float, float] = (0.05, 20.0)
) -> tuple[np.ndarray, float]:
    """``image01 ** γ`` with γ (bisection in log space, within ``bounds``) such that its
    mean is ``target``."""
    x = np.clip(image01.astype(np.float32), 1e-4, 1.0)
    sample = x[::4, ::4]
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if float(np.mean(sample ** math.exp(mid))) > target:
            lo = mid
        else:
            hi = mid
    g = math.exp(0.5 * (lo + hi))
    return x**g, g


def corrected_frame(
    frame: np.ndarray, target_mean: float, bounds: tuple[float, float] = (0.05, 20.0)
) -> tuple[np.ndarray, float]:
    """Exposure correction (scaled to the 99.9th percentile, gamma to a common mean),
    then the pipeline's flat field: relative transmission (float32) and γ."""
    f = validate_frame(frame).astype(np.float32)
    top = float(np.percentile(f, 99.9))
    corr, g = gamma_to_mean(f / max(top, 1e-6), target_mean, bounds)
    return prepare_frame(corr).norm, g


def _scharr(norm: np.ndarray) -> np.ndarray:
    gx = cv2.Scharr(norm, cv2.CV_32F, 1, 0, scale=1 / 32)
    gy = cv2.Scharr(norm, cv2.CV_32F, 0, 1, scale=1 / 32)
    return cv2.magnitude(gx, gy)


def cell_candidates(norm: np.ndarray, high: np.ndarray, p: SegmentParams) -> np.ndarray:
    """Label image of cell candidates: high-threshold structures closed, filled and
    size-filtered (no opening), skeleton short enough for a round object, ring test
    passed at the brightest pixel."""
    m = fill_holes(cv2.morphologyEx(high, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)))
    m = trim_to_contrast(m, norm, p.min_deviation)
    n, labels, stats, _ = component_stats(m)
    out = np.zeros(m.shape, np.int32)
    k_out = 0
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if not p.cell_min_area <= area <= p.cell_max_area:
            continue
        comp = labels[y : y + h, x : x + w] == k
        if np.count_nonzero(skeletonize(comp)) > p.sphere.max_skeleton_px:
            continue
        win = np.where(comp, norm[y : y + h, x : x + w], -np.inf)
        cy, cx = np.unravel_index(int(np.argmax(win)), win.shape)
        ok, _, _ = ring_test(norm, float(x + cx), float(y + cy), p.sphere)
        if ok:
            k_out += 1
            out[y : y + h, x : x + w][comp] = k_out
    return out


def debris_mask(low: np.ndarray, norm: np.ndarray, cells: np.ndarray, p: SegmentParams) -> np.ndarray:
    """The pipeline's debris mask (closing, fill) plus the extra opening, minus cells."""
    m = trim_to_contrast(structure_mask(low, norm, p.debris), norm, p.min_deviation)
    r = p.debris_open_radius
    if r > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    m[cv2.dilate((cells > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0] = 0
    return m


def trim_to_contrast(mask: np.ndarray, norm: np.ndarray, min_deviation: float) -> np.ndarray:
    """Keep the pixels of ``mask`` that differ from clear substrate (T = 1) by at least
    ``min_deviation`` (the gradient masks spread past the objects' edges), filled."""
    return fill_holes((mask > 0) & (np.abs(norm - 1.0) >= min_deviation))


def _relabel_by_size(mask: np.ndarray, min_area: int) -> np.ndarray:
    n, labels, stats, _ = component_stats(mask)
    keep = np.zeros(n, np.int32)
    ok = np.nonzero(stats[:, 4] >= min_area)[0]
    ok = ok[ok > 0]
    keep[ok] = np.arange(1, len(ok) + 1)
    return keep[labels]


def cells_from_points(
    points: np.ndarray, candidates: np.ndarray, structures: np.ndarray, p: SegmentParams
) -> np.ndarray:
    """Ground-truth cell labels: for each annotated point (x, y px) the candidate under
    it, else the structure component under it if cell-sized, else a disk."""
    h, w = candidates.shape
    _, s_lab, s_stats, _ = component_stats(structures)
    out = np.zeros((h, w), np.int32)
    for k, (x, y) in enumerate(np.asarray(points, float).reshape(-1, 2), start=1):
        i, j = int(round(y)), int(round(x))
        if not (0 <= i < h and 0 <= j < w):
            raise AnnotationError(f"annotated cell at ({x:g}, {y:g}) px lies outside the {w}x{h} image")
        if candidates[i, j]:
            region = candidates == candidates[i, j]
        elif s_lab[i, j] and s_stats[s_lab[i, j], 4] <= p.cell_max_area:
            region = s_lab == s_lab[i, j]
        else:
            region = np.zeros((h, w), np.uint8)
            cv2.circle(region, (j, i), int(round(p.cell_radius_px)), 1, -1)
            region = region > 0
        out[region & (out == 0)] = k
    return out


def segment_image(
    frame: np.ndarray, params: SegmentParams = SegmentParams(), annotation: Annotation | None = None
) -> Segmentation:
    """Cell and debris labels of one brightfield frame (camera px)."""
    p = params
    norm, g = corrected_frame(frame, p.target_mean, p.gamma_bounds)
    mag = _scharr(norm)
    s = p.sphere
    high = hysteresis(mag > s.high_low, mag > s.high_high)
    low = hysteresis(mag > s.low_low, mag > s.low_high)
    cand = cell_candidates(norm, high, p)
    if annotation is None:
        cells = cand
    elif annotation.mask is not None:
        if annotation.mask.shape != norm.shape:
            raise AnnotationError(f"annotation mask is {annotation.mask.shape}, image is {norm.shape}")
        cells = _relabel_by_size((annotation.mask > 0).astype(np.uint8), 1)
    else:
        structures = trim_to_contrast(structure_mask(low, norm, p.debris), norm, p.min_deviation)
        assert annotation.points is not None  # an annotation holds points or a mask (read_annotation)
        cells = cells_from_points(annotation.points, cand, structures, p)
    debris = _relabel_by_size(debris_mask(low, norm, cells, p), p.debris_min_area)
    return Segmentation(cells, debris, g)


@dataclass
class Annotation:
    """Ground-truth cells: points ``(x, y)`` px, or a mask (non-zero = cell)."""

    points: np.ndarray | None = None
    mask: np.ndarray | None = None


def read_annotation(path: str | Path) -> Annotation:
    """Read a points CSV (columns ``x, y``, px), a points JSON (``[[x, y], ...]`` or
    ``{"cells": [[x, y], ...]}``), or a mask image (PNG/TIFF, non-zero = cell)."""
    path = Path(path)
    if not path.is_file():
        raise AnnotationError(f"annotation file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            with path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
            if rows and not {"x", "y"} <= set(rows[0]):
                raise AnnotationError(f"{path}: CSV needs columns 'x' and 'y', has {list(rows[0])}")
            return Annotation(points=np.array([[float(r["x"]), float(r["y"])] for r in rows]).reshape(-1, 2))
        if suffix == ".json":
            d = json.loads(path.read_text())
            pts = d.get("cells") if isinstance(d, dict) else d
            arr = np.asarray(pts, float)
            if arr.size and (arr.ndim != 2 or arr.shape[1] != 2):
                raise AnnotationError(f"{path}: expected a list of [x, y] points")
            return Annotation(points=arr.reshape(-1, 2))
        if suffix in (".png", ".tif", ".tiff"):
            import tifffile

            mask = tifffile.imread(path) if suffix != ".png" else cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if mask is None or mask.ndim != 2:
                raise AnnotationError(f"{path}: annotation mask must be a 2-D image")
            return Annotation(mask=np.asarray(mask))
    except (ValueError, TypeError, KeyError) as exc:
        if isinstance(exc, AnnotationError):
            raise
        raise AnnotationError(f"cannot read annotation {path}: {exc}") from None
    raise AnnotationError(f"annotation must be .csv, .json, .png or .tif, got {path.name}")
