"""The hand-set seed model: plausible shapes and counts of a dissociated neural tissue
suspension at 1.61 µm/px (4x objective, 2048² frames). It is *not* fitted on real
images; the shipped default model is fitted on synthetic suspensions drawn from it
(:mod:`sim.tissue.default`)."""

from __future__ import annotations

import math

import numpy as np
from oetdm.sim.tissue.features import N_FEATURES
from oetdm.sim.tissue.model import DEFAULT_CONCENTRATIONS, FORMAT_VERSION, TissueModel, to_model_space

# (area µm², thickness µm, fibre length µm, solidity, branches), log-space spread
_CELL = (75.0, 9.0, 3.5, 0.95, 1)
_DEBRIS = (  # small particles, blobs, large blobs, fibres, branched fibres, clumps
    (25.0, 4.5, 3.0, 0.9, 1),
    (140.0, 10.0, 8.0, 0.88, 1),
    (600.0, 22.0, 20.0, 0.82, 1),
    (260.0, 5.0, 55.0, 0.45, 1),
    (900.0, 7.0, 160.0, 0.30, 5),
    (3500.0, 40.0, 70.0, 0.70, 3),
)
_SHARE = np.array([0.40, 0.26, 0.08, 0.14, 0.08, 0.04])  # of the debris count
_DEBRIS_AT_1 = 300.0  # debris regions per 2048² frame at 1 cell/µL
_DEBRIS_PER_CELL = 3.0  # more debris per cell/µL
_CELLS_PER_UNIT = 1.09  # cells per frame per cell/µL (3.3 mm × 3.3 mm × 100 µm ≈ 1.09 µL)


def _raw(area: float, thick: float, length: float, solidity: float, branches: int) -> np.ndarray:
    major = max(length, thick)
    minor = min(thick, 4 * area / (math.pi * major))
    return np.array([area, major, minor, solidity, thick, length, branches], float)


def _cov(spread: float) -> list[list[float]]:
    c = np.eye(N_FEATURES) * spread**2
    c[3, 3] = 0.15**2  # logit solidity
    c[6, 6] = 0.1**2  # log branches
    for a, b in ((0, 1), (0, 2), (0, 4), (0, 5), (1, 5), (2, 4)):  # sizes grow together
        c[a, b] = c[b, a] = 0.6 * spread**2
    return c.tolist()


def class_means(c: float) -> np.ndarray:
    """Mean regions per frame of the seven classes at ``c`` cells/µL."""
    debris = (_DEBRIS_AT_1 + _DEBRIS_PER_CELL * (c - 1.0)) * _SHARE
    return np.concatenate([[_CELLS_PER_UNIT * c], debris])


def seed_model() -> TissueModel:
    conc = list(DEFAULT_CONCENTRATIONS)
    means = [class_means(c) for c in conc]
    totals = [float(m.sum()) for m in means]
    return TissueModel(
        pixel_size_um=1.61,
        image_shape=(2048, 2048),
        cell_mean=to_model_space(_raw(*_CELL))[0].tolist(),
        cell_cov=_cov(0.12),
        debris_weights=(_SHARE / _SHARE.sum()).tolist(),
        debris_means=[to_model_space(_raw(*d))[0].tolist() for d in _DEBRIS],
        debris_covs=[_cov(0.3) for _ in _DEBRIS],
        concentrations=conc,
        count_mean=[m.tolist() for m in means],
        count_cov=[np.diag(np.maximum(m, 0.25)).tolist() for m in means],  # Poisson-like
        label_poly=np.polyfit(conc, totals, 3).tolist(),
        n_images=0,
        density_scale=1.0,
        description="hand-set seed model (not fitted)",
        format_version=FORMAT_VERSION,
    )
