"""A brightfield-like rendering of synthetic tissue labels, so that the segmentation
pipeline can be refit on synthetic images (16-bit, like the rig's camera).

Transmission ``T``: 1 on clear substrate; cells a dark rim around a bright core (as
the paper's cells and microspheres look); debris a dark rim and a grey, textured
inside. Then a Gaussian PSF, uneven illumination (tilt and vignetting) and noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from oetdm.sim.tissue.synth import SynthImage
from scipy import ndimage as ndi


@dataclass(frozen=True)
class TissueLook:
    """Appearance (relative transmission; rim widths px)."""

    cell_rim: float = 0.55
    cell_core: float = 1.30
    cell_rim_px: float = 1.6
    debris_rim: float = 0.58
    debris_inside: float = 0.80
    debris_rim_px: float = 1.2
    texture: float = 0.05
    psf_sigma_px: float = 0.7
    level_adu: float = 20000.0
    tilt: float = 0.06
    vignetting: float = 0.12
    noise: float = 0.006  # relative rms


def transmission(img: SynthImage, look: TissueLook = TissueLook(), seed: int = 0) -> np.ndarray:
    """Relative transmission of the labelled sample (float32), before blur."""
    rng = np.random.default_rng(seed)
    t = np.ones(img.labels.shape, np.float32)
    inside = ndi.distance_transform_edt(img.labels > 0) if img.labels.any() else np.zeros(img.labels.shape)
    is_cell = img.classes[img.labels] == 0
    is_cell &= img.labels > 0
    is_debris = (img.labels > 0) & ~is_cell
    tex = cv2.GaussianBlur(rng.standard_normal(img.labels.shape).astype(np.float32), (0, 0), 2.0) * 2.0
    t[is_cell] = np.where(inside[is_cell] <= look.cell_rim_px, look.cell_rim, look.cell_core)
    deb = np.where(
        inside[is_debris] <= look.debris_rim_px, look.debris_rim, look.debris_inside + look.texture * tex[is_debris]
    )
    t[is_debris] = deb
    return t


def render_brightfield(img: SynthImage, look: TissueLook = TissueLook(), seed: int = 0) -> np.ndarray:
    """A 16-bit brightfield-like frame of a synthetic image."""
    rng = np.random.default_rng(seed + 1)
    t = cv2.GaussianBlur(transmission(img, look, seed), (0, 0), look.psf_sigma_px)
    h, w = t.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = xx / w - 0.5, yy / h - 0.5
    illum = look.level_adu * (1 + look.tilt * u) * (1 - look.vignetting * 2 * (u * u + v * v))
    s = illum * t
    s += s * look.noise * rng.standard_normal(s.shape).astype(np.float32)
    return np.clip(s + 100, 0, 65535).astype(np.uint16)
