"""The fitted tissue model (seed paper III.A.2-3) and its JSON file.

* Cell shapes: one multivariate normal; debris shapes: a Gaussian mixture of K = 6
  components (the debris shape classes); both fitted by maximum likelihood with
  scikit-learn on the seven region features of :mod:`sim.tissue.features`. Positive
  features are modelled in log space and solidity in logit space (a normal in raw space
  would put mass on negative areas); :func:`to_model_space` / :func:`from_model_space`.
* Per concentration (cells/µL): a multivariate normal of the per-image counts of the
  seven shape classes (class 0 = cells, 1..K = debris classes ordered by mean area).
* A polynomial (cubic when ≥ 4 concentrations) of labels per image against concentration.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from oetdm.sim.tissue.features import FEATURES, N_FEATURES, label_features

FORMAT_VERSION = 1
DEFAULT_CONCENTRATIONS = (1.0, 10.0, 20.0, 50.0, 100.0, 200.0, 400.0)
N_DEBRIS_CLASSES = 6
_LOG = np.array([True, True, True, False, True, True, True])
_SOLIDITY = FEATURES.index("solidity")
_FLOOR = 1e-2  # µm or µm²: floor before the logarithm


class TissueModelError(ValueError):
    """A model cannot be fitted, read or used as asked; the message says why."""


def to_model_space(x: np.ndarray) -> np.ndarray:
    """Raw features (µm units) -> the space the normals live in (log / logit)."""
    x = np.asarray(x, float).reshape(-1, N_FEATURES)
    y = np.empty_like(x)
    y[:, _LOG] = np.log(np.maximum(x[:, _LOG], _FLOOR))
    s = np.clip(x[:, _SOLIDITY], 0.02, 0.995)
    y[:, _SOLIDITY] = np.log(s / (1 - s))
    return y


def from_model_space(y: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_model_space`; branches rounded to whole numbers ≥ 1."""
    y = np.asarray(y, float).reshape(-1, N_FEATURES)
    x = np.empty_like(y)
    x[:, _LOG] = np.exp(np.clip(y[:, _LOG], -20, 20))
    x[:, _SOLIDITY] = 1 / (1 + np.exp(-y[:, _SOLIDITY]))
    b = FEATURES.index("branches")
    x[:, b] = np.maximum(1, np.rint(x[:, b]))
    return x


@dataclass
class LabelledImage:
    """One training image as labels: cell and debris label images (0 = background, ids
    from 1), its concentration (cells/µL) and pixel size (µm/px)."""

    cell_labels: np.ndarray
    debris_labels: np.ndarray
    concentration: float
    pixel_size_um: float

    def __post_init__(self) -> None:
        if self.cell_labels.shape != self.debris_labels.shape:
            raise TissueModelError(
                f"cell and debris labels differ in shape: {self.cell_labels.shape} vs {self.debris_labels.shape}"
            )


@dataclass
class TissueModel:
    """Shape and distribution models of a tissue suspension (see the module docstring).

    Lengths µm, areas µm², concentrations cells/µL; ``image_shape`` (rows, cols) and
    ``pixel_size_um`` are those of the training images (the area factor of synthesis
    refers to them); ``density_scale`` is the paper's manual label-density factor.
    """

    pixel_size_um: float
    image_shape: tuple[int, int]
    cell_mean: list[float]
    cell_cov: list[list[float]]
    debris_weights: list[float]
    debris_means: list[list[float]]
    debris_covs: list[list[list[float]]]
    concentrations: list[float]
    count_mean: list[list[float]]
    count_cov: list[list[list[float]]]
    label_poly: list[float]
    n_images: int
    density_scale: float = 1.0
    description: str = ""
    features: tuple[str, ...] = FEATURES
    format_version: int = FORMAT_VERSION
    extras: dict = field(default_factory=dict)

    # -- evaluation ---------------------------------------------------------------
    @property
    def n_classes(self) -> int:
        """Shape classes: cells plus the debris classes."""
        return 1 + len(self.debris_weights)

    @property
    def concentration_range(self) -> tuple[float, float]:
        return (min(self.concentrations), max(self.concentrations))

    @property
    def image_area_um2(self) -> float:
        return self.image_shape[0] * self.image_shape[1] * self.pixel_size_um**2

    def check_concentration(self, c: float) -> None:
        """Raise :class:`TissueModelError` unless ``c`` lies in the fitted range."""
        lo, hi = self.concentration_range
        if not (isinstance(c, (int, float)) and math.isfinite(c) and lo <= c <= hi):
            raise TissueModelError(f"concentration {c!r} cells/µL is outside the fitted range [{lo:g}, {hi:g}]")

    def labels_per_image(self, c: float) -> float:
        """The fitted polynomial f(c): labels per training-size image at ``c`` cells/µL."""
        return max(float(np.polyval(self.label_poly, c)), 0.0)

    def nearest_index(self, c: float) -> int:
        """Index of the distribution model with the nearest concentration."""
        return int(np.argmin(np.abs(np.asarray(self.concentrations) - c)))

    def sample_shapes(self, cls: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` raw feature vectors (µm units) of shape class ``cls`` (0 = cell)."""
        if cls == 0:
            mean, cov = np.asarray(self.cell_mean), np.asarray(self.cell_cov)
        else:
            mean, cov = np.asarray(self.debris_means[cls - 1]), np.asarray(self.debris_covs[cls - 1])
        return from_model_space(rng.multivariate_normal(mean, cov, size=n, method="cholesky"))

    # -- file ---------------------------------------------------------------------
    def to_json(self) -> dict:
        d = asdict(self)
        d["features"] = list(self.features)
        d["image_shape"] = list(self.image_shape)
        return d

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    @classmethod
    def from_json(cls, d: object) -> TissueModel:
        if not isinstance(d, dict):
            raise TissueModelError("a tissue model must be a JSON object")
        if d.get("format_version") != FORMAT_VERSION:
            raise TissueModelError(
                f"tissue model format_version {d.get('format_version')!r} is not supported (need {FORMAT_VERSION})"
            )
        if tuple(d.get("features", ())) != FEATURES:
            raise TissueModelError(f"tissue model features must be {list(FEATURES)}")
        try:
            m = cls(**{**d, "features": FEATURES, "image_shape": tuple(d["image_shape"])})
        except (TypeError, KeyError) as exc:
            raise TissueModelError(f"tissue model is missing or has unknown fields: {exc}") from None
        k = len(m.concentrations)
        if not (
            np.shape(m.count_mean) == (k, m.n_classes)
            and np.shape(m.count_cov) == (k, m.n_classes, m.n_classes)
            and np.shape(m.cell_cov) == (N_FEATURES, N_FEATURES)
            and np.shape(m.debris_means) == (m.n_classes - 1, N_FEATURES)
        ):
            raise TissueModelError("tissue model arrays have inconsistent shapes")
        return m

    @classmethod
    def load(cls, path: str | Path) -> TissueModel:
        path = Path(path)
        try:
            return cls.from_json(json.loads(path.read_text()))
        except FileNotFoundError:
            raise TissueModelError(f"tissue model file not found: {path}") from None
        except json.JSONDecodeError as exc:
            raise TissueModelError(f"tissue model {path} is not valid JSON: {exc}") from None


def default_model_path() -> Path:
    """The model shipped with the package (see ``docs/harvest.md`` for what it was fitted on)."""
    return Path(__file__).with_name("data") / "default_model.json"


def load_default_model() -> TissueModel:
    return TissueModel.load(default_model_path())


# -- fitting ---------------------------------------------------------------------------
def _gaussian_fit(y: np.ndarray, k: int, seed: int):
    from sklearn.mixture import GaussianMixture

    g = GaussianMixture(
        n_components=k, covariance_type="full", reg_covar=1e-4, n_init=2 if k > 1 else 1, random_state=seed
    )
    return g.fit(y)


def _count_normal(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MLE mean and covariance of per-image class counts (a small ridge keeps it proper)."""
    mean = counts.mean(axis=0)
    dev = counts - mean
    cov = dev.T @ dev / len(counts) + 1e-6 * np.eye(counts.shape[1])
    return mean, cov


def fit_tissue_model(
    images: Sequence[LabelledImage], n_debris_classes: int = N_DEBRIS_CLASSES, seed: int = 0, description: str = ""
) -> TissueModel:
    """Fit the shape, distribution and label-density models on labelled images."""
    if not images:
        raise TissueModelError("no images to fit")
    px = images[0].pixel_size_um
    shape = images[0].cell_labels.shape
    if any(abs(im.pixel_size_um - px) > 1e-9 for im in images):
        raise TissueModelError("all training images must share one pixel size")
    cells, debris, owners = [], [], []
    for k, im in enumerate(images):
        cells.append(label_features(im.cell_labels, px)[1])
        d = label_features(im.debris_labels, px)[1]
        debris.append(d)
        owners.append(np.full(len(d), k))
    xc, xd, owner = np.vstack(cells), np.vstack(debris), np.concatenate(owners)
    if len(xc) < N_FEATURES + 1:
        raise TissueModelError(f"need at least {N_FEATURES + 1} cell regions to fit, found {len(xc)}")
    if len(xd) < 10 * n_debris_classes:
        raise TissueModelError(f"need at least {10 * n_debris_classes} debris regions to fit, found {len(xd)}")
    g_cell = _gaussian_fit(to_model_space(xc), 1, seed)
    g_deb = _gaussian_fit(to_model_space(xd), n_debris_classes, seed)
    order = np.argsort(g_deb.means_[:, 0])  # debris classes by mean log-area
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    cls = rank[g_deb.predict(to_model_space(xd))] + 1
    counts = np.zeros((len(images), 1 + n_debris_classes))
    counts[:, 0] = [len(c) for c in cells]
    np.add.at(counts, (owner, cls), 1)
    conc = np.array([im.concentration for im in images], float)
    levels = sorted(set(conc.tolist()))
    means, covs = zip(*(_count_normal(counts[conc == c]) for c in levels))
    degree = min(3, len(levels) - 1)
    poly = np.polyfit(conc, counts.sum(axis=1), degree) if degree > 0 else np.array([counts.sum(axis=1).mean()])
    return TissueModel(
        pixel_size_um=float(px),
        image_shape=(int(shape[0]), int(shape[1])),
        cell_mean=g_cell.means_[0].tolist(),
        cell_cov=g_cell.covariances_[0].tolist(),
        debris_weights=g_deb.weights_[order].tolist(),
        debris_means=g_deb.means_[order].tolist(),
        debris_covs=g_deb.covariances_[order].tolist(),
        concentrations=[float(c) for c in levels],
        count_mean=[m.tolist() for m in means],
        count_cov=[c.tolist() for c in covs],
        label_poly=np.atleast_1d(poly).tolist(),
        n_images=len(images),
        description=description,
    )
