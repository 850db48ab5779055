"""Synthetic tissue images (seed paper III.A.4): labels, shape classes, occupancy.

The distribution model with the nearest concentration gives the number of regions per
shape class. **Uniform** mode: the class means times the density factor
``f(c) / Σ means`` (f: the fitted labels-per-image polynomial), the area factor
(output area / training-image area), the model's manual ``density_scale`` and an
optional ``dilution`` (a suspension diluted below the fitted range: every count times
the factor). **Variable** mode: the image is cut into tiles and each tile's counts are
drawn from the distribution model (then the same factors, per tile area). Regions are
grown from sampled shape values (:mod:`sim.tissue.grow`) and dropped without overlap
(one clear pixel between regions) at uniform random positions, largest first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from oetdm.sim.tissue.grow import grow_region
from oetdm.sim.tissue.model import TissueModel
from scipy import ndimage as ndi

Mode = Literal["uniform", "variable"]
_K3 = np.ones((3, 3), bool)


@dataclass
class SynthImage:
    """One synthetic image: ``labels`` (int32, 0 = background, region ids from 1) and
    ``classes[id]`` (0 = cell, 1..K = debris class; ``classes[0]`` unused)."""

    labels: np.ndarray
    classes: np.ndarray
    pixel_size_um: float
    concentration: float
    dilution: float = 1.0
    asked: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # regions asked per class
    dropped: int = 0  # could not be placed

    @property
    def occupancy(self) -> np.ndarray:
        """Blocked pixels (bool)."""
        return self.labels > 0

    def class_labels(self, cell: bool) -> np.ndarray:
        """Label image of the cells (``cell=True``) or of the debris, ids renumbered from 1."""
        keep = (self.classes == 0) if cell else (self.classes > 0)
        keep[0] = False
        lut = np.zeros(len(self.classes), np.int32)
        lut[keep] = np.arange(1, int(keep.sum()) + 1)
        return lut[self.labels]

    def cell_points(self) -> np.ndarray:
        """Centroids (x, y) of the cells, px — the ground-truth annotation."""
        cells = self.class_labels(cell=True)
        n = int(cells.max())
        if n == 0:
            return np.zeros((0, 2))
        c = ndi.center_of_mass(np.ones_like(cells), cells, np.arange(1, n + 1))
        return np.array([(x, y) for y, x in c], float)

    def class_counts(self) -> np.ndarray:
        return np.bincount(self.classes[1:], minlength=len(self.asked) or 7)


def stochastic_round(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Round each value down or up with probability of its fractional part (unbiased)."""
    x = np.maximum(np.asarray(x, float), 0.0)
    base = np.floor(x)
    return (base + (rng.random(x.shape) < x - base)).astype(int)


def density_factor(model: TissueModel, concentration: float) -> float:
    """``f(c) / Σ means`` of the nearest distribution model."""
    k = model.nearest_index(concentration)
    total = float(np.sum(model.count_mean[k]))
    return model.labels_per_image(concentration) / total if total > 0 else 0.0


def class_counts(
    model: TissueModel,
    concentration: float,
    area_um2: float,
    rng: np.random.Generator,
    mode: Mode = "uniform",
    dilution: float = 1.0,
    tiles: int = 1,
) -> np.ndarray:
    """Regions to draw per shape class for one image (uniform) or per tile (variable:
    ``tiles`` draws from the distribution model, each for ``area_um2 / tiles``);
    shape ``(tiles, n_classes)``."""
    k = model.nearest_index(concentration)
    scale = density_factor(model, concentration) * model.density_scale * dilution
    if mode == "uniform":
        mean = np.asarray(model.count_mean[k]) * scale * area_um2 / model.image_area_um2
        return stochastic_round(mean[None, :], rng)
    if mode != "variable":
        raise ValueError(f"mode must be 'uniform' or 'variable', got {mode!r}")
    draws = rng.multivariate_normal(model.count_mean[k], model.count_cov[k], size=tiles, method="cholesky")
    return stochastic_round(np.maximum(draws, 0) * scale * (area_um2 / tiles) / model.image_area_um2, rng)


def place_region(
    labels: np.ndarray,
    guard: np.ndarray,
    mask: np.ndarray,
    box: tuple[int, int, int, int],
    rng: np.random.Generator,
    region_id: int,
    tries: int,
) -> bool:
    """Drop ``mask`` at a uniform random position inside ``box`` (y0, x0, y1, x1) where
    it meets no ``guard`` pixel; write it into ``labels`` and ``guard`` (dilated)."""
    h, w = mask.shape
    y0, x0, y1, x1 = box
    if y1 - y0 < h or x1 - x0 < w:
        return False
    m = mask.astype(bool)
    grown = ndi.binary_dilation(np.pad(m, 1), _K3)
    for _ in range(tries):
        y = int(rng.integers(y0, y1 - h + 1))
        x = int(rng.integers(x0, x1 - w + 1))
        if guard[y : y + h, x : x + w][m].any():
            continue
        labels[y : y + h, x : x + w][m] = region_id
        gy0, gx0 = max(y - 1, 0), max(x - 1, 0)
        gy1, gx1 = min(y + h + 1, guard.shape[0]), min(x + w + 1, guard.shape[1])
        guard[gy0:gy1, gx0:gx1] |= grown[gy0 - (y - 1) : gy1 - (y - 1), gx0 - (x - 1) : gx1 - (x - 1)]
        return True
    return False


def synthesize(
    model: TissueModel,
    concentration: float,
    shape: tuple[int, int] = (2048, 2048),
    pixel_size_um: float | None = None,
    mode: Mode = "uniform",
    seed: int = 0,
    dilution: float = 1.0,
    tile_grid: int = 4,
    tries: int = 30,
    keep_clear: tuple[int, int, int, int] | None = None,
    check_range: bool = True,
) -> SynthImage:
    """One synthetic image of ``shape`` px at ``concentration`` cells/µL (µm/px defaults to
    the model's). ``keep_clear`` (y0, x0, y1, x1 px) stays empty (e.g. the robots' start
    square). Raises :class:`~sim.tissue.model.TissueModelError` outside the fitted range."""
    if check_range:
        model.check_concentration(concentration)
    if not (dilution > 0 and math.isfinite(dilution)):
        raise ValueError(f"dilution must be a positive number, got {dilution!r}")
    rng = np.random.default_rng(seed)
    px = model.pixel_size_um if pixel_size_um is None else pixel_size_um
    h, w = shape
    labels = np.zeros(shape, np.int32)
    guard = np.zeros(shape, bool)
    if keep_clear is not None:
        cy0, cx0, cy1, cx1 = keep_clear
        guard[max(cy0, 0) : cy1, max(cx0, 0) : cx1] = True
    n_tiles = 1 if mode == "uniform" else tile_grid * tile_grid
    counts = class_counts(model, concentration, h * w * px * px, rng, mode, dilution, n_tiles)
    if mode == "uniform":
        boxes = [(0, 0, h, w)]
    else:
        ys, xs = np.linspace(0, h, tile_grid + 1).astype(int), np.linspace(0, w, tile_grid + 1).astype(int)
        boxes = [(ys[i], xs[j], ys[i + 1], xs[j + 1]) for i in range(tile_grid) for j in range(tile_grid)]
    jobs: list[tuple[float, int, int, np.ndarray]] = []  # (-area, tile, class, shape values)
    for t, row in enumerate(counts):
        for cls, n in enumerate(row):
            if n:
                for v in model.sample_shapes(cls, int(n), rng):
                    jobs.append((-float(v[0]), t, cls, v))
    jobs.sort(key=lambda j: j[0])
    classes = [0]
    dropped = 0
    for _, t, cls, values in jobs:
        mask = grow_region(values, px, rng)
        # a region may straddle its tile's edge: place its top-left corner in the tile
        y0, x0, y1, x1 = boxes[t]
        box = (y0, x0, min(y1 + mask.shape[0], h), min(x1 + mask.shape[1], w)) if n_tiles > 1 else boxes[t]
        if place_region(labels, guard, mask, box, rng, len(classes), tries):
            classes.append(cls)
        else:
            dropped += 1
    return SynthImage(
        labels, np.asarray(classes, np.int64), px, float(concentration), dilution, counts.sum(axis=0), dropped
    )


def free_space_fraction(occupancy: np.ndarray, pixel_size_um: float, robot_radius_um: float = 100.0) -> float:
    """Fraction of the area where a robot disk of ``robot_radius_um`` can sit without
    touching a blocked pixel: distance transform of the free pixels ≥ the radius."""
    occ = np.asarray(occupancy, bool)
    if not occ.any():
        return 1.0
    dist = ndi.distance_transform_edt(~occ) * pixel_size_um
    return float(np.mean(dist >= robot_radius_um))
