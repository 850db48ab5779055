"""Frame checks and the shared first steps of detection: flat-field and downsampling.

A brightfield frame is divided by a smooth estimate of its clear-substrate brightness,
so every later threshold is a *relative transmission* (1.0 = clear substrate) that does
not depend on exposure, vignetting or lamp level.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from oetdm.pipeline.masks import component_stats as component_stats  # re-exported: its old home
from scipy import ndimage as ndi


class FrameError(ValueError):
    """A frame that cannot be analysed (wrong dtype, shape, or no content)."""


def validate_frame(frame: np.ndarray, min_size: int = 64) -> np.ndarray:
    """Check a camera frame and return it as a 2-D array.

    Accepts 2-D ``uint8``, ``uint16`` or floating arrays (a trailing singleton channel
    is dropped) at least ``min_size`` px on each side. Raises :class:`FrameError` for
    anything else, for non-finite values, and for constant (empty) frames.
    """
    if not isinstance(frame, np.ndarray):
        raise FrameError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[..., 0]
    if frame.ndim != 2:
        raise FrameError(f"frame must be 2-D (rows, cols), got shape {frame.shape}")
    if frame.dtype not in (np.uint8, np.uint16) and not np.issubdtype(frame.dtype, np.floating):
        raise FrameError(f"frame dtype must be uint8, uint16 or float, got {frame.dtype}")
    h, w = frame.shape
    if h < min_size or w < min_size:
        raise FrameError(f"frame is too small: {h}x{w} px (need at least {min_size}x{min_size})")
    if np.issubdtype(frame.dtype, np.floating) and not np.isfinite(frame).all():
        raise FrameError("frame has NaN or infinite values")
    lo, hi = float(frame.min()), float(frame.max())
    if hi <= lo:
        raise FrameError(f"frame is empty: every pixel is {lo:g}")
    if hi <= 0:
        raise FrameError("frame has no light (maximum <= 0)")
    return frame


@dataclass(frozen=True)
class FlatFieldParams:
    """Background estimation: median over a coarse grid, then smoothing.

    ``grid``: coarse image side, px; ``median_size``: median window in coarse px (must
    exceed a robot's diameter there); ``smooth_sigma``: coarse px.
    """

    grid: int = 64
    median_size: int = 7
    smooth_sigma: float = 1.5


@dataclass
class PreparedFrame:
    """A frame divided by its background, at full resolution and downsampled.

    ``norm``: float32 full-resolution relative transmission; ``small``: ``norm``
    downsampled by ``scale`` (area average); ``background``: coarse background, ADU.
    """

    norm: np.ndarray
    small: np.ndarray
    scale: int
    background: np.ndarray
    _half: np.ndarray | None = None

    @property
    def half(self) -> np.ndarray:
        """``norm`` at half resolution (area average; made once, on first use)."""
        if self._half is None:
            h, w = self.norm.shape
            self._half = cv2.resize(self.norm, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        return self._half


def estimate_background(frame: np.ndarray, params: FlatFieldParams = FlatFieldParams()) -> np.ndarray:
    """Clear-substrate brightness on a ``grid`` x ``grid`` coarse image (float32, ADU)."""
    h, w = frame.shape
    g = params.grid
    small = cv2.resize(frame.astype(np.float32), (min(g, w), min(g, h)), interpolation=cv2.INTER_AREA)
    bg = ndi.median_filter(small, size=params.median_size, mode="nearest")
    if params.smooth_sigma > 0:
        bg = cv2.GaussianBlur(bg, (0, 0), params.smooth_sigma, borderType=cv2.BORDER_REPLICATE)
    return np.maximum(bg, 1e-3 * max(float(bg.max()), 1e-6)).astype(np.float32)


def prepare_frame(frame: np.ndarray, scale: int = 4, params: FlatFieldParams = FlatFieldParams()) -> PreparedFrame:
    """Flat-field a validated frame: ``norm = frame / background`` (float32)."""
    h, w = frame.shape
    bg = estimate_background(frame, params)
    full_bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    norm = np.divide(frame, full_bg, dtype=np.float32)  # the frame cast to float32 on the way
    small = cv2.resize(norm, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    return PreparedFrame(norm=norm, small=small, scale=scale, background=bg)


def to_uint8(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Linear map of ``[lo, hi]`` to ``[0, 255]`` (clipped), uint8."""
    a = 255.0 / (hi - lo)
    return cv2.convertScaleAbs(image, alpha=a, beta=-lo * a)


def window(image: np.ndarray, x: float, y: float, half: int, fill: float = 1.0) -> tuple[np.ndarray, int, int]:
    """A ``(2 half + 1)^2`` window centred on the pixel nearest ``(x, y)``, padded with
    ``fill`` outside the image; returns the window and its top-left corner ``(x0, y0)``."""
    h, w = image.shape
    ix, iy = int(round(x)), int(round(y))
    x0, y0 = ix - half, iy - half
    x1, y1 = ix + half + 1, iy + half + 1
    if x0 >= 0 and y0 >= 0 and x1 <= w and y1 <= h:
        return image[y0:y1, x0:x1], x0, y0
    out = np.full((2 * half + 1, 2 * half + 1), fill, image.dtype)
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx0 < cx1 and cy0 < cy1:
        out[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0] = image[cy0:cy1, cx0:cx1]
    return out, x0, y0


def nonzero_indices(mask: np.ndarray) -> np.ndarray:
    """Flat indices of the non-zero pixels of a 2-D uint8 mask (fast path via OpenCV)."""
    pts = cv2.findNonZero(mask)
    if pts is None:
        return np.zeros(0, np.int64)
    pts = pts.reshape(-1, 2)
    return pts[:, 1].astype(np.int64) * mask.shape[1] + pts[:, 0]
