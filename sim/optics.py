"""Ground-truth optics of the simulated rig: where each DMD pixel lands in the camera.

DMD pixel -> camera pixel is an affine map (scale, small rotation, centring error)
followed by radial lens distortion about the camera centre. The controller never sees
these numbers; it must find the mapping by calibration.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from oetdm.pipeline.gridlookup import contiguous_table, grid_lookup, grid_raster
from oetdm.sim.params import ProjectorOptics

_LUT_STEP = 8
_LUT_MARGIN = 512


@dataclass(frozen=True)
class OpticalMapping:
    """DMD <-> camera mapping: ``camera = distort(A @ [dmd, 1])``.

    ``affine`` is 2x3 (camera px from DMD px); ``k1``, ``k2`` are radial terms in units
    of ``(r / norm_px)^2`` and ``^4`` about ``centre_px``.
    """

    affine: np.ndarray
    k1: float
    k2: float
    centre_px: tuple[float, float]
    norm_px: float
    dmd_shape: tuple[int, int]
    camera_shape: tuple[int, int]

    @classmethod
    def random(cls, optics: ProjectorOptics, camera_shape: tuple[int, int], rng: np.random.Generator) -> OpticalMapping:
        """A seeded, plausible mapping that centres the DMD footprint in the camera."""
        s = optics.camera_px_per_dmd_px * (1 + rng.uniform(-0.01, 0.01))
        a = rng.uniform(-optics.rotation_rad_max, optics.rotation_rad_max)
        lin = s * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        dh, dw = optics.dmd_shape
        ch, cw = camera_shape
        dmd_centre = np.array([(dw - 1) / 2, (dh - 1) / 2])
        cam_centre = np.array([(cw - 1) / 2, (ch - 1) / 2])
        shift = rng.uniform(-optics.offset_px_max, optics.offset_px_max, 2)
        t = cam_centre + shift - lin @ dmd_centre
        k1 = float(rng.uniform(*optics.radial_k1_range)) * float(rng.choice([-1.0, 1.0]))
        k2 = float(rng.uniform(-optics.radial_k2_max, optics.radial_k2_max))
        return cls(
            np.hstack([lin, t[:, None]]),
            k1,
            k2,
            (float(cam_centre[0]), float(cam_centre[1])),
            float(max(ch, cw) / 2),
            optics.dmd_shape,
            camera_shape,
        )

    def _radial(self, r2: np.ndarray) -> np.ndarray:
        return 1 + self.k1 * r2 + self.k2 * r2 * r2

    def dmd_to_camera(self, xy_dmd: np.ndarray) -> np.ndarray:
        """DMD pixels (..., 2) -> camera pixels (..., 2)."""
        p = np.asarray(xy_dmd, float)
        u = p @ self.affine[:, :2].T + self.affine[:, 2]
        c = np.asarray(self.centre_px)
        d = (u - c) / self.norm_px
        r2 = np.sum(d * d, axis=-1, keepdims=True)
        return c + d * self._radial(r2) * self.norm_px

    def camera_to_dmd(self, xy_cam: np.ndarray, iterations: int = 6) -> np.ndarray:
        """Camera pixels (..., 2) -> DMD pixels (..., 2), inverting the distortion by
        fixed-point iteration (converges to < 1e-4 px for the distortions used here)."""
        q = np.asarray(xy_cam, float)
        c = np.asarray(self.centre_px)
        dq = (q - c) / self.norm_px
        d = dq.copy()
        for _ in range(iterations):
            r2 = np.sum(d * d, axis=-1, keepdims=True)
            d = dq / self._radial(r2)
        u = c + d * self.norm_px
        return (u - self.affine[:, 2]) @ np.linalg.inv(self.affine[:, :2]).T

    @cached_property
    def _lut(self) -> tuple[np.ndarray, float, float]:
        """Camera -> DMD on a grid every ``_LUT_STEP`` px (with a margin round the sensor)."""
        h, w = self.camera_shape
        m = _LUT_MARGIN
        ys, xs = np.mgrid[-m : h + m + _LUT_STEP : _LUT_STEP, -m : w + m + _LUT_STEP : _LUT_STEP].astype(float)
        return contiguous_table(self.camera_to_dmd(np.stack([xs, ys], axis=-1))), float(-m), float(-m)

    def camera_to_dmd_fast(self, xy_cam: np.ndarray) -> np.ndarray:
        """:meth:`camera_to_dmd` by bilinear lookup (error < 1e-3 px); exact outside the table."""
        lut, x0, y0 = self._lut
        q = np.asarray(xy_cam, float)
        out, ok = grid_lookup(lut, (x0, y0), _LUT_STEP, q)
        if not ok.all():
            out[~ok] = self.camera_to_dmd(q[~ok])
        return out

    @cached_property
    def camera_remap(self) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps (float32, camera shape) giving the DMD position of each
        camera pixel: the light image seen by the camera is ``remap(light, *maps)``.
        Looked up in :attr:`_lut` (within 0.003 DMD px of the exact inverse on a 2048²
        sensor, in 0.1 s instead of 2 s: every simulated rig pays this once)."""
        lut, x0, y0 = self._lut
        mx, my, ok = grid_raster(lut, (x0, y0), _LUT_STEP, self.camera_shape)
        if not ok.all():  # the table has a margin round the sensor: never, but exact if so
            ys, xs = np.nonzero(~ok)
            xy = self.camera_to_dmd(np.stack([xs, ys], axis=-1).astype(float))
            mx[ys, xs], my[ys, xs] = xy[:, 0], xy[:, 1]
        return mx, my

    @cached_property
    def _remap_blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per block of ``_BLOCK``² camera pixels: the least and greatest DMD x and y of
        :attr:`camera_remap` in it (``x_min, x_max, y_min, y_max``)."""
        h, w = self.camera_shape
        bh, bw = -(-h // _BLOCK), -(-w // _BLOCK)
        out = []
        for m in self.camera_remap:
            a = np.pad(m, ((0, bh * _BLOCK - h), (0, bw * _BLOCK - w)), mode="edge")
            a = a.reshape(bh, _BLOCK, bw, _BLOCK)
            out += [a.min(axis=(1, 3)), a.max(axis=(1, 3))]
        return out[0], out[1], out[2], out[3]


def camera_boxes(optics: OpticalMapping, dmd_boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Camera windows ``(y0, y1, x0, x1)`` (end exclusive, multiples of ``_BLOCK`` or the
    sensor's edge) holding every camera pixel whose bilinear look-up in
    :attr:`OpticalMapping.camera_remap` reads a DMD pixel of ``dmd_boxes`` (same form);
    the windows of two boxes may overlap."""
    x_min, x_max, y_min, y_max = optics._remap_blocks
    h, w = optics.camera_shape
    out = []
    for y0, y1, x0, x1 in dmd_boxes:
        # a pixel mapped to X reads columns floor(X) and floor(X) + 1: it touches x0..x1-1
        # for x0 - 1 <= X < x1 (a pixel more each side for the map's fixed-point rounding)
        hit = (x_max >= x0 - 2) & (x_min <= x1 + 1) & (y_max >= y0 - 2) & (y_min <= y1 + 1)
        rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
        if len(rows) == 0:
            continue
        out.append(
            (
                int(rows[0]) * _BLOCK,
                min((int(rows[-1]) + 1) * _BLOCK, h),
                int(cols[0]) * _BLOCK,
                min((int(cols[-1]) + 1) * _BLOCK, w),
            )
        )
    return out


#: Side (camera px) of the blocks of :func:`camera_boxes`
_BLOCK = 32


class LightField:
    """The light on the sample for one projector image, in DMD pixel coordinates.

    Holds the blurred, gain-corrected intensity in [0, 1] and samples it at any DMD
    position (bilinear; 0 outside the DMD). Off the image's lit parts (beyond the blur's
    reach) the intensity is the black level exactly: the blur and the gain are worked out
    only in :attr:`boxes`, windows round the lit parts (a trap pattern lights a few per
    cent of the DMD, and the whole-image blur took most of a projected frame's cost).
    The whole-DMD :attr:`intensity` is put together only when something asks for it (the
    camera, a few times a second); :meth:`sample` (the physics, every step) reads a canvas
    shared by the lights of one DMD, rewritten only in the windows, so a pattern tick
    costs no whole-DMD array.
    """

    def __init__(self, image: np.ndarray, optics: ProjectorOptics, gain: np.ndarray):
        img = np.asarray(image)
        if img.shape != tuple(optics.dmd_shape):
            raise ValueError(f"projector image must have shape {optics.dmd_shape}, got {img.shape}")
        if not (img.dtype == np.uint8 or img.dtype == np.bool_ or np.issubdtype(img.dtype, np.floating)):
            raise TypeError(f"projector image must be uint8, bool or float in [0, 1], got {img.dtype}")
        black = optics.black_level
        margin = blur_reach_px(optics.blur_dmd_px)
        #: DMD windows ``(y0, y1, x0, x1)`` (rows, cols, end exclusive) outside which the
        #: intensity is the black level; they do not overlap
        self.boxes = lit_boxes(img, margin)
        #: the intensity outside :attr:`boxes`
        self.black = np.float32(black)
        self.shape: tuple[int, int] = (int(img.shape[0]), int(img.shape[1]))
        patches = []
        for y0, y1, x0, x1 in self.boxes:
            f = _as_unit_float(img[y0:y1, x0:x1])
            if optics.blur_dmd_px > 0:
                f = cv2.GaussianBlur(f, (0, 0), optics.blur_dmd_px, borderType=cv2.BORDER_CONSTANT)
            patches.append((black + (1 - black) * f * gain[y0:y1, x0:x1]).astype(np.float32, copy=False))
        #: the intensity in each of :attr:`boxes` (float32, the box's shape)
        self.patches: list[np.ndarray] = patches
        self.is_dark = not self.boxes

    @cached_property
    def intensity(self) -> np.ndarray:
        """The intensity over the whole DMD (float32, read-only): a copy of the shared
        canvas holding this light."""
        canvas = _canvas(self.shape, self.black)
        with canvas.lock:
            out = canvas.holding(self).copy()
        out.flags.writeable = False
        return out

    def sample(self, xy_dmd: np.ndarray) -> np.ndarray:
        """Intensity at DMD positions (..., 2), bilinear, 0 outside (``cv2.remap``: the
        physics samples some 30 000 points a step, and the numpy gather took half of it).

        The remap reads a whole-DMD canvas shared by every light of this DMD shape and
        black level, kept black outside the windows of the light it last held: handing it
        over to another light rewrites only the two lights' windows."""
        xy = np.asarray(xy_dmd, np.float32)
        flat = xy.reshape(-1, 2)
        n = len(flat)
        if n == 0:
            return np.zeros(xy.shape[:-1], np.float32)
        cols = min(n, _REMAP_COLS)
        rows = -(-n // cols)
        if rows * cols == n:
            grid = flat
        else:
            grid = np.full((rows * cols, 2), -2.0, np.float32)  # padding: outside, read as 0
            grid[:n] = flat
        canvas = _canvas(self.shape, self.black)
        with canvas.lock:
            val = cv2.remap(
                canvas.holding(self),
                grid.reshape(rows, cols, 2),
                None,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
        return val.reshape(-1)[:n].reshape(xy.shape[:-1])


class _Canvas:
    """A whole-DMD float32 image at the black level outside the windows of one light."""

    def __init__(self, shape: tuple[int, int], black: np.float32):
        self.image = np.full(shape, black, np.float32)
        self.black = black
        self.lock = threading.Lock()
        self._held: LightField | None = None

    def holding(self, light: LightField) -> np.ndarray:
        """The image with ``light``'s windows in it (call with :attr:`lock` held)."""
        held = self._held
        if held is not light:
            if held is not None:
                for y0, y1, x0, x1 in held.boxes:
                    self.image[y0:y1, x0:x1] = self.black
            for (y0, y1, x0, x1), patch in zip(light.boxes, light.patches):
                self.image[y0:y1, x0:x1] = patch
            self._held = light
        return self.image


_CANVASES: dict[tuple[tuple[int, int], float], _Canvas] = {}
_CANVASES_LOCK = threading.Lock()


def _canvas(shape: tuple[int, int], black: np.float32) -> _Canvas:
    """The canvas of a DMD shape and black level, made once."""
    key = (shape, float(black))
    with _CANVASES_LOCK:
        canvas = _CANVASES.get(key)
        if canvas is None:
            canvas = _CANVASES[key] = _Canvas(shape, black)
    return canvas


def _as_unit_float(img: np.ndarray) -> np.ndarray:
    """A projector image (uint8, bool or float) as float32 in [0, 1]."""
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.bool_:
        return img.astype(np.float32)
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def blur_reach_px(sigma_px: float) -> int:
    """A margin (px) beyond the reach of ``cv2.GaussianBlur(..., (0, 0), sigma_px)`` on
    float32 (its kernel has ``round(8 sigma + 1) | 1`` taps); 0 for no blur."""
    return int(math.ceil(4 * sigma_px)) + 2 if sigma_px > 0 else 0


def _runs(mask: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """``[start, stop)`` runs of True in a 1-d mask; runs split only where more than
    ``gap`` False lie between them."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return []
    cut = np.flatnonzero(np.diff(idx) > gap + 1)
    starts = [int(idx[0]), *idx[cut + 1].tolist()]
    stops = [*(idx[cut] + 1).tolist(), int(idx[-1]) + 1]
    return list(zip(starts, stops))


def lit_boxes(img: np.ndarray, margin: int) -> list[tuple[int, int, int, int]]:
    """Windows ``(y0, y1, x0, x1)`` (end exclusive, clipped to the image) round the
    non-zero pixels of ``img``, each ``margin`` px beyond its own and more than
    ``margin`` px from any other window's non-zero pixels, so a filter of that reach run
    on each window alone gives what it gives on the whole image; windows do not overlap.

    Columns start on a multiple of :data:`_ALIGN` and end on one or at the image's edge:
    OpenCV's filters work a row in SIMD lanes and its last few pixels one by one, which
    rounds differently in the last bit; so aligned, a window's pixels fall in the same
    lanes as in the whole image, and the results agree to the bit."""
    h, w = img.shape
    lit = img != 0
    boxes = []
    for r0, r1 in _runs(lit.any(axis=1), 2 * margin):
        for c0, c1 in _runs(lit[r0:r1].any(axis=0), 2 * (margin + _ALIGN)):
            x0 = max(c0 - margin, 0) // _ALIGN * _ALIGN
            x1 = min(-(-(c1 + margin) // _ALIGN) * _ALIGN, w)
            boxes.append((max(r0 - margin, 0), min(r1 + margin, h), x0, x1))
    return boxes


#: Column alignment of :func:`lit_boxes` (floats: two AVX-512 registers)
_ALIGN = 32


#: Width of the point grid handed to ``cv2.remap`` (its maps may not exceed 32767 a side;
#: up to that many points go as one row, with no padded copy).
_REMAP_COLS = 32767


def projector_gain(optics: ProjectorOptics) -> np.ndarray:
    """Smooth fall-off of projector intensity towards the DMD corners (1 at the centre)."""
    h, w = optics.dmd_shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xs - (w - 1) / 2) / (w / 2)) ** 2 + ((ys - (h - 1) / 2) / (h / 2)) ** 2
    return (1 - optics.falloff * r2 / 2).astype(np.float32)
