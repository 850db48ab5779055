"""Brightfield renderer: 16-bit camera frames of the simulated world, with ground truth.

Image model (camera pixels, electrons before the ADC)::

    S(p) = B(p) · (1 + c · L(p)) · blur_psf(T)(p)
    frame = S + sqrt(S + σ_read²) · n,   ADU = frame / gain + offset

* ``T`` is the transmission of the sample: 1 on clear substrate, below 1 where objects
  absorb or scatter light away (dark refractive edges), above 1 where they focus it
  (sphere cores, robot chamber, bright debris cores). Objects are stamped as
  pre-rendered multiplicative sprites: the cogwheel is drawn once at ``oversample``×
  resolution and rotated into a local window with ``cv2.warpAffine``; spheres come from
  a bank of sub-pixel-shifted sprites; debris sprites are drawn once per object and the
  debris layer is cached for a stage position (debris does not move).
* ``blur_psf`` is one Gaussian pass over ``T`` (objective PSF).
* ``B`` is the illumination: level, vignetting, smooth unevenness, out-of-focus dust on
  the optics (fixed to the camera). ``L`` is the projected light reflected from the
  a-Si:H layer, ``world.light.intensity`` seen through ``world.optics.camera_remap``;
  ``c = light_contrast``. ``B · (1 + c L)`` is cached while the light does not change.
* Noise: Gaussian approximation of shot noise plus read noise, drawn from a seeded
  pre-generated bank of normals at random offsets and flips (fast, and the same seed
  and call order give the same frames); a small lamp flicker per frame.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numba as nb
import numpy as np
from oetdm.pipeline.shapes import CogwheelShape
from oetdm.sim.optics import _ALIGN, blur_reach_px, camera_boxes
from oetdm.sim.params import WorldParams
from oetdm.sim.world import DebrisShape, World


@dataclass(frozen=True)
class CameraNoise:
    """Sensor model (defaults: sCMOS like the Orca Flash 4.0 of the paper)."""

    background_adu: float = 20000.0  # clear-substrate level at the image centre, ADU
    offset_adu: float = 100.0  # ADC offset (dark level), ADU
    gain_e_per_adu: float = 0.46  # conversion gain, e-/ADU
    read_noise_e: float = 1.6  # read noise rms, e-
    flicker: float = 0.002  # lamp intensity jitter per frame, relative rms
    enabled: bool = True
    bit_depth: int = 16  # ADC depth: 16 -> uint16 0..65535; 12 -> uint16 0..4095; 8 -> uint8


@dataclass(frozen=True)
class Illumination:
    """Brightfield illumination and the projected-light overlay."""

    vignetting: float = 0.18  # relative drop of brightness at the sensor corners
    unevenness: float = 0.03  # rms of the smooth background variation, relative
    tilt: float = 0.04  # peak-to-peak linear gradient across the field, relative
    dust_spots: int = 6  # out-of-focus dust rings on the optics (fixed to the camera)
    dust_contrast: float = 0.025  # depth of those rings, relative
    light_contrast: float = 0.04  # brightening by full projected light, relative to background
    glow: float = 0.0  # projected light scattered round the lit patterns, relative to background
    glow_sigma_px: float = 0.0  # spread of that glow, camera px


@dataclass(frozen=True)
class RobotLook:
    """Appearance of the SU-8 cogwheel (relative transmission; lengths µm)."""

    body_gain: float = 1.06  # somewhat bright body
    chamber_gain: float = 1.22  # brighter semi-enclosed chamber
    edge_darkness: float = 0.62  # depth of the dark refractive outline
    edge_sigma_um: float = 1.5
    edge_inset_um: float = 1.2  # the dark line sits just inside the SU-8 edge
    halo: float = 0.10  # faint bright halo just outside the edge
    halo_offset_um: float = 3.5
    halo_sigma_um: float = 1.6
    inner_line_darkness: float = 0.22  # second, fainter contour (top edge of the thick wall)
    inner_line_inset_um: float = 6.0
    texture: float = 0.015  # rms of low-frequency body texture


@dataclass(frozen=True)
class SphereLook:
    """Appearance of a silica microsphere: dark ring round a bright core (µm)."""

    core_gain: float = 0.75  # peak brightening at the centre
    core_sigma_um: float = 1.4
    ring_darkness: float = 0.7
    ring_radius_um: float = 4.3
    ring_sigma_um: float = 1.1
    halo: float = 0.06
    halo_radius_um: float = 7.5
    halo_sigma_um: float = 1.5


@dataclass(frozen=True)
class DebrisLook:
    """Appearance of debris: absorbing bodies with dark rims; some with bright cores."""

    absorption: float = 0.55  # darkening of the interior at density 1
    edge_darkness: float = 0.3  # extra darkening at the rim at density 1
    edge_sigma_um: float = 1.0
    bright_core_fraction: float = 0.3  # share of blobs (> 18 µm) with a refractive bright core
    bright_core_gain: float = 0.35
    halo: float = 0.05
    texture: float = 0.35  # relative variation of the absorption inside an object


@dataclass(frozen=True)
class RenderParams:
    """Everything the renderer needs beyond the world's geometry."""

    psf_sigma_px: float = 0.8  # objective PSF, camera px
    oversample: int = 4  # sprite resolution, sub-pixels per camera pixel
    sphere_shifts: int = 8  # sub-pixel positions per axis in the sphere sprite bank
    noise_bank_margin_px: int = 256  # room for random offsets into the noise bank
    camera: CameraNoise = field(default_factory=CameraNoise)
    illumination: Illumination = field(default_factory=Illumination)
    robot: RobotLook = field(default_factory=RobotLook)
    sphere: SphereLook = field(default_factory=SphereLook)
    debris: DebrisLook = field(default_factory=DebrisLook)


# ------------------------------------------------------------------ helpers
def _gauss(x: np.ndarray, mu: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - mu) / sigma) ** 2)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.tanh(0.5 * x))


def _signed_distance(mask: np.ndarray, step_um: float) -> np.ndarray:
    """Signed distance µm to a mask's edge (positive inside), from a uint8 mask."""
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - mask, cv2.DIST_L2, 5)
    return ((inside - outside) * step_um).astype(np.float32)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Low-frequency noise with unit rms."""
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma_px)
    return n / max(float(n.std()), 1e-9)


def _fill_polygon(shape: tuple[int, int], polygon_px: np.ndarray) -> np.ndarray:
    """uint8 mask of a polygon given in pixel coordinates (sub-pixel vertices)."""
    mask = np.zeros(shape, np.uint8)
    pts = np.round(polygon_px * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return mask


def multiply_window(canvas: np.ndarray, patch: np.ndarray, x0: int, y0: int) -> None:
    """``canvas[y0:, x0:] *= patch`` in place, clipped at the canvas borders."""
    h, w = canvas.shape
    ph, pw = patch.shape
    cx0, cy0 = max(x0, 0), max(y0, 0)
    cx1, cy1 = min(x0 + pw, w), min(y0 + ph, h)
    if cx0 >= cx1 or cy0 >= cy1:
        return
    window = canvas[cy0:cy1, cx0:cx1]
    np.multiply(window, patch[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0], out=window)


class _LayerCache:
    """The few renderers' fixed layers last made in this process (sprites, background,
    noise bank: some 70 MB and 0.2 s of CPU for a 2048² sensor), by seed and parameters:
    a rig opened again, or a second renderer of one scene, reuses them. Never written:
    the sprites are read-only arrays; the background and the noise bank stay writeable
    only because the frame kernel is compiled for writeable arrays."""

    def __init__(self, size: int):
        self.size = size
        self._items: OrderedDict[tuple, tuple] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple) -> tuple | None:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
            return item

    def put(self, key: tuple, item: tuple) -> None:
        with self._lock:
            self._items[key] = item
            while len(self._items) > self.size:
                self._items.popitem(last=False)


_LAYERS = _LayerCache(3)


# ------------------------------------------------------------------ sprites
def robot_sprite(
    shape: CogwheelShape, look: RobotLook, pixel_um: float, oversample: int, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """The cogwheel's transmission at ``oversample``× resolution, heading along +x
    (columns), centred; returns the sprite and its centre index (sub-pixels)."""
    step = pixel_um / oversample
    reach = shape.outer_radius + 14.0
    half = int(math.ceil(reach / step))
    n = 2 * half + 1
    c = float(half)
    full = _fill_polygon((n, n), shape.outline(1440) / step + c)
    chamber = _fill_polygon((n, n), shape.chamber_outline(360) / step + c)
    body = full & (1 - chamber)
    sd = _signed_distance(body, step)
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float32)
    u, v = (xs - c) * step, (ys - c) * step
    r = np.hypot(u, v)
    inside = _sigmoid(sd / 0.6)
    t = np.ones((n, n), np.float32)
    texture = _smooth_noise(rng, (n, n), 6.0 / step) * look.texture
    t += inside * ((look.body_gain - 1) + texture)
    # The chamber focuses light: brightest at its centre, fading into the slot.
    in_chamber = _sigmoid((shape.chamber_radius - r) / 1.0) * (1 - inside)
    x_in = math.sqrt(shape.chamber_radius**2 - shape.slot_half_width**2)
    slot = chamber.astype(np.float32) * (u > x_in) * (1 - inside)
    slot_fade = np.clip(1 - (u - x_in) / (shape.outer_radius - x_in), 0, 1)
    gain = look.chamber_gain - 1
    t += in_chamber * gain * (0.8 + 0.2 * (1 - (r / shape.chamber_radius) ** 2))
    t += slot * gain * 0.8 * slot_fade
    t -= look.edge_darkness * _gauss(sd, look.edge_inset_um, look.edge_sigma_um)
    t -= look.inner_line_darkness * _gauss(sd, look.inner_line_inset_um, 1.2)
    t += look.halo * _gauss(sd, -look.halo_offset_um, look.halo_sigma_um)
    blurred = cv2.GaussianBlur(t, (0, 0), 0.45 * oversample)  # anti-alias before resampling
    return np.clip(blurred, 0.05, None).astype(np.float32), c


def sphere_sprites(look: SphereLook, pixel_um: float, shifts: int, sub: int = 8) -> tuple[np.ndarray, int]:
    """Bank ``[ky, kx, h, w]`` of sphere transmission patches, centre at patch index
    ``(c + ky/shifts, c + kx/shifts)``; returns the bank and ``c``."""
    reach_um = look.halo_radius_um + 3 * look.halo_sigma_um
    c = int(math.ceil(reach_um / pixel_um)) + 1
    n = 2 * c + 1
    off = (np.arange(sub) + 0.5) / sub - 0.5
    grid = (np.arange(n)[:, None] + off[None, :]).ravel()  # sub-sample positions, px
    bank = np.empty((shifts, shifts, n, n), np.float32)
    for ky in range(shifts):
        for kx in range(shifts):
            dy = (grid - c - ky / shifts) * pixel_um
            dx = (grid - c - kx / shifts) * pixel_um
            r = np.hypot(dx[None, :], dy[:, None])
            t = (
                1
                + look.core_gain * _gauss(r, 0, look.core_sigma_um)
                - look.ring_darkness * _gauss(r, look.ring_radius_um, look.ring_sigma_um)
                + look.halo * _gauss(r, look.halo_radius_um, look.halo_sigma_um)
            )
            bank[ky, kx] = t.reshape(n, sub, n, sub).mean(axis=(1, 3))
    return np.clip(bank, 0.05, None), c


def debris_sprite(
    debris: DebrisShape, look: DebrisLook, pixel_um: float, oversample: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A debris object's transmission in camera pixels; returns the patch and the sample
    position µm of its pixel (0, 0)."""
    pad_um = 6.0
    lo = debris.polygon_um.min(axis=0) - pad_um
    hi = debris.polygon_um.max(axis=0) + pad_um
    size = np.ceil((hi - lo) / pixel_um).astype(int) + 1
    step = pixel_um / oversample
    shape_hi = (int(size[1]) * oversample, int(size[0]) * oversample)
    # Sub-pixel j covers camera pixel j // oversample; its centre sits at offset
    # (j + 0.5) / oversample - 0.5 camera px from the pixel centre.
    poly = (debris.polygon_um - lo) / step + 0.5 * oversample - 0.5
    mask = _fill_polygon(shape_hi, poly)
    sd = _signed_distance(mask, step)
    inside = _sigmoid(sd / 0.5)
    dens = float(np.clip(debris.density, 0.0, 1.0))
    tex = 1 + look.texture * _smooth_noise(rng, shape_hi, 2.5 / step)
    absorb = look.absorption * dens * np.clip(tex, 0.2, 2.0)
    if debris.kind == "fibre":
        absorb *= 0.8
    t = 1 - inside * absorb
    t -= look.edge_darkness * dens * _gauss(sd, 0.6, look.edge_sigma_um)
    t += look.halo * _gauss(sd, -2.5, 1.2)
    big = debris.area_um2 > math.pi * 9.0**2  # small specks stay dark all over
    if debris.kind == "blob" and rng.random() < look.bright_core_fraction and big:
        depth = np.clip((sd - 2.0) / 4.0, 0, 1)
        t += look.bright_core_gain * depth * inside
    t = np.clip(t, 0.05, None).astype(np.float32)
    patch = cv2.resize(t, (int(size[0]), int(size[1])), interpolation=cv2.INTER_AREA)
    return patch, lo


def _merge(spans: list[tuple[int, int, int]], gap: int) -> list[tuple[int, int, list[int]]]:
    """Intervals ``(start, stop, index)`` merged where less than ``gap`` lies between:
    ``(start, stop, indices)``."""
    out: list[tuple[int, int, list[int]]] = []
    for a, b, i in sorted(spans):
        if out and a - out[-1][1] < gap:
            out[-1] = (out[-1][0], max(out[-1][1], b), [*out[-1][2], i])
        else:
            out.append((a, b, [i]))
    return out


def sprite_groups(
    patches: list[tuple[np.ndarray, int, int]], shape: tuple[int, int], reach: int
) -> list[tuple[tuple[int, int, int, int], list[int]]]:
    """The sprites ``(patch, x0, y0)`` on a canvas of ``shape`` in groups far enough
    apart (rows ``4 reach``, columns ``4 reach + 2 _ALIGN``) for a filter of that reach
    to be worked out round each group alone: ``((y0, y1, x0, x1), indices)`` with the
    group's bounding box (clipped to the canvas; end exclusive) and its sprites in
    their order."""
    h, w = shape
    rects = {}
    for i, (p, x0, y0) in enumerate(patches):
        ph, pw = p.shape
        r = (max(y0, 0), min(y0 + ph, h), max(x0, 0), min(x0 + pw, w))
        if r[0] < r[1] and r[2] < r[3]:
            rects[i] = r
    groups = []
    for _, _, band in _merge([(r[0], r[1], i) for i, r in rects.items()], 4 * reach + 1):
        for xa, xb, members in _merge([(rects[i][2], rects[i][3], i) for i in band], 4 * reach + 2 * _ALIGN + 1):
            ya = min(rects[i][0] for i in members)
            yb = max(rects[i][1] for i in members)
            groups.append(((ya, yb, xa, xb), sorted(members)))
    return groups


# ------------------------------------------------------------------ renderer
class Renderer:
    """Renders brightfield frames of a :class:`~sim.world.World`.

    ``Renderer(world_or_params, seed)``: the world (or its :class:`WorldParams`) fixes the
    geometry (pixel size, sensor, robot shape, sphere radius); ``seed`` fixes the
    illumination, the object textures and the noise sequence.
    """

    def __init__(self, world_or_params: World | WorldParams, seed: int = 0, params: RenderParams | None = None):
        wp = world_or_params.params if isinstance(world_or_params, World) else world_or_params
        self.world_params: WorldParams = wp
        self.params = params or RenderParams()
        self.seed = seed
        self.shape = tuple(wp.sensor_shape)
        self.pixel_um = wp.pixel_size_um
        self.frame_index = 0
        self._noise_rng = np.random.default_rng([seed, 11])
        p = self.params
        self._robot_half = int(math.ceil((wp.robot.shape.outer_radius + 14.0) / self.pixel_um)) + 1
        key = (seed, p, wp.robot.shape, self.pixel_um, self.shape)
        layers = _LAYERS.get(key)
        if layers is None:
            layers = (
                *robot_sprite(wp.robot.shape, p.robot, self.pixel_um, p.oversample, np.random.default_rng([seed, 12])),
                *sphere_sprites(p.sphere, self.pixel_um, p.sphere_shifts),
                self._make_background(np.random.default_rng([seed, 13])),
                self._make_noise_bank(np.random.default_rng([seed, 14])),
            )
            layers[0].flags.writeable = layers[2].flags.writeable = False  # the sprites
            _LAYERS.put(key, layers)
        self._robot, self._robot_c, self._spheres, self._sphere_c, self._background, self._noise_bank = layers
        self._debris_sprites: dict[int, tuple[DebrisShape, np.ndarray, np.ndarray]] = {}
        self._debris_key: tuple | None = None
        self._debris_layer: np.ndarray | None = None
        self._light_key: tuple | None = None
        self._illum: np.ndarray | None = None
        self._black_key: tuple | None = None
        self._black_illum = self._illum_buf = np.empty(0, np.float32)
        self._illum_boxes: list[tuple[int, int, int, int]] = []
        self._canvas = np.empty(self.shape, np.float32)  # blur_psf(T): blurred debris, sprites
        self._canvas_of: np.ndarray | None = None  # the blurred debris layer it holds
        self._canvas_boxes: list[tuple[int, int, int, int]] = []  # where it holds sprites
        self._blurred: np.ndarray | None = None  # blur_psf of the debris layer ...
        self._blurred_of: np.ndarray | None = None  # ... that this layer was
        self._signal = np.empty(self.shape, np.float32)
        self._warm_up()

    # ------------------------------------------------------------ set-up
    def _make_background(self, rng: np.random.Generator) -> np.ndarray:
        """Clear-substrate brightness in ADU above offset: vignetting, unevenness, tilt, dust."""
        ill = self.params.illumination
        h, w = self.shape
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = (w - 1) / 2 + rng.uniform(-60, 60), (h - 1) / 2 + rng.uniform(-60, 60)
        r2 = ((xs - cx) ** 2 + (ys - cy) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        b = 1 - ill.vignetting * r2 * (1 + 0.3 * r2) / 1.3
        coarse = _smooth_noise(rng, (48, 48), 4.0)  # features ~ a sixth of the field
        smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        b *= 1 + ill.unevenness * smooth
        a = rng.uniform(0, 2 * math.pi)
        b *= 1 + 0.5 * ill.tilt * ((xs / w - 0.5) * math.cos(a) + (ys / h - 0.5) * math.sin(a)) * 2
        b = b.astype(np.float32)
        for _ in range(ill.dust_spots):
            self._add_dust_ring(b, rng)
        return b * np.float32(self.params.camera.background_adu)

    def _add_dust_ring(self, b: np.ndarray, rng: np.random.Generator) -> None:
        """An out-of-focus dust particle on the optics: a faint dark doughnut, in place."""
        ill = self.params.illumination
        h, w = b.shape
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        rad = rng.uniform(12, 45)
        k = int(2 * rad) + 2
        x0, y0 = max(int(x) - k, 0), max(int(y) - k, 0)
        x1, y1 = min(int(x) + k, w), min(int(y) + k, h)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        d = np.hypot(xs - x, ys - y)
        depth = ill.dust_contrast * rng.uniform(0.4, 1.0)
        b[y0:y1, x0:x1] *= 1 - depth * (_gauss(d, rad, 0.25 * rad) + 0.5 * _gauss(d, 0, 0.4 * rad))

    def _make_noise_bank(self, rng: np.random.Generator) -> np.ndarray:
        m = self.params.noise_bank_margin_px
        return rng.standard_normal((self.shape[0] + m, self.shape[1] + m), dtype=np.float32)

    # ------------------------------------------------------------ layers
    def _world_to_px(self, world: World, xy_um: np.ndarray) -> np.ndarray:
        return world.camera.sample_to_camera(np.asarray(xy_um, float).reshape(-1, 2))

    def illumination(self, world: World) -> np.ndarray:
        """``B · (1 + c · L)`` in ADU above offset, cached while the light is unchanged.

        Without glow only the camera windows that see the light's lit DMD windows
        (:attr:`LightField.boxes`) are worked out; elsewhere the light is its black level
        and the result is that of an all-black image, worked out once. A view of an
        internal buffer, valid until the next call."""
        light = world.light
        key = (id(light), id(world.optics))
        if self._light_key == key and self._illum is not None:
            return self._illum
        ill = self.params.illumination
        c = ill.light_contrast
        if light.is_dark or (c == 0 and ill.glow == 0):
            illum = self._background
        elif ill.glow > 0 and ill.glow_sigma_px > 0:
            lum = self._remap_light(world, light.intensity)
            gain = 1 + c * lum
            spread = cv2.GaussianBlur(lum, (0, 0), ill.glow_sigma_px, borderType=cv2.BORDER_REPLICATE)
            gain += ill.glow * spread
            illum = self._background * gain
        else:
            illum = self._lit_illumination(world, light)
        self._illum = illum
        self._light_key = key
        self._light_ref = (light, world.optics)  # keep ids from being reused
        return illum

    def _remap_light(self, world: World, intensity: np.ndarray, box: tuple[int, int, int, int] | None = None):
        """Light intensity (DMD) seen by the camera pixels of ``box`` ``(y0, y1, x0, x1)``
        (end exclusive; the whole sensor by default)."""
        mx, my = world.optics.camera_remap
        if box is not None:
            y0, y1, x0, x1 = box
            mx, my = mx[y0:y1, x0:x1], my[y0:y1, x0:x1]
        return cv2.remap(
            intensity.astype(np.float32, copy=False),
            mx,
            my,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def _lit_illumination(self, world: World, light) -> np.ndarray:
        """``B · (1 + c · L)`` for a light that is its black level outside its boxes: the
        all-black result with the windows that see the boxes worked out again."""
        c = self.params.illumination.light_contrast
        base_key = (id(world.optics), float(light.black), light.shape)
        if self._black_key != base_key:
            black = np.full(light.shape, light.black, np.float32)
            self._black_illum = self._background * (1 + c * self._remap_light(world, black))
            self._illum_buf = self._black_illum.copy()
            self._illum_boxes = []
            self._black_key = base_key
            self._black_ref = world.optics  # keep its id from being reused
        out, base = self._illum_buf, self._black_illum
        for y0, y1, x0, x1 in self._illum_boxes:  # back to all-black where the last light was
            out[y0:y1, x0:x1] = base[y0:y1, x0:x1]
        boxes = camera_boxes(world.optics, light.boxes)
        for y0, y1, x0, x1 in boxes:
            lum = self._remap_light(world, light.intensity, (y0, y1, x0, x1))
            out[y0:y1, x0:x1] = self._background[y0:y1, x0:x1] * (1 + c * lum)
        self._illum_boxes = boxes
        return out

    def light_in_camera(self, world: World) -> np.ndarray:
        """The projected light intensity (0..1) at every camera pixel (ground truth)."""
        mx, my = world.optics.camera_remap
        return cv2.remap(
            world.light.intensity.astype(np.float32),
            mx,
            my,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def _debris_entry(self, i: int, d: DebrisShape) -> tuple[np.ndarray, np.ndarray]:
        entry = self._debris_sprites.get(i)
        if entry is None or entry[0] is not d:
            rng = np.random.default_rng([self.seed, 15, i])
            patch, origin = debris_sprite(d, self.params.debris, self.pixel_um, self.params.oversample, rng)
            entry = (d, patch, origin)
            self._debris_sprites[i] = entry
        return entry[1], entry[2]

    def debris_layer(self, world: World) -> np.ndarray:
        """Transmission of all debris at the current stage position (cached)."""
        key = (world.camera.stage_offset_um, tuple(id(d) for d in world.debris))
        if self._debris_key == key and self._debris_layer is not None:
            return self._debris_layer
        layer = np.ones(self.shape, np.float32)
        h, w = self.shape
        off = np.asarray(world.camera.stage_offset_um)
        for i, d in enumerate(world.debris):
            x0, y0 = (d.polygon_um.min(axis=0) - off) / self.pixel_um
            x1, y1 = (d.polygon_um.max(axis=0) - off) / self.pixel_um
            if x1 < -8 or y1 < -8 or x0 > w + 8 or y0 > h + 8:
                continue
            patch, origin = self._debris_entry(i, d)
            q = (origin - off) / self.pixel_um  # camera position of the patch's pixel (0, 0)
            ix, iy = int(math.floor(q[0])), int(math.floor(q[1]))
            fx, fy = q[0] - ix, q[1] - iy
            ph, pw = patch.shape
            m = np.array([[1, 0, fx], [0, 1, fy]], np.float32)
            shifted = cv2.warpAffine(
                patch, m, (pw + 1, ph + 1), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0
            )
            multiply_window(layer, shifted, ix, iy)
        self._debris_layer = layer
        self._debris_key = key
        self._debris_ref = list(world.debris)
        return layer

    def _robot_patch(self, x: float, y: float, theta: float) -> tuple[np.ndarray, int, int]:
        """The robot sprite rotated into a window centred on camera point ``(x, y)``: the
        patch and the camera position of its pixel (0, 0)."""
        k = self._robot_half
        ix, iy = int(round(x)), int(round(y))
        s = self.params.oversample
        c, sn = math.cos(theta), math.sin(theta)
        # dst (local window) -> src (sprite): src = cs + s R(-θ) (dst + origin - p).
        lin = s * np.array([[c, sn], [-sn, c]])
        dst_centre = np.array([x - (ix - k), y - (iy - k)])
        t = self._robot_c - lin @ dst_centre
        m = np.hstack([lin, t[:, None]]).astype(np.float32)
        size = 2 * k + 1
        patch = cv2.warpAffine(
            self._robot,
            m,
            (size, size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=1.0,
        )
        return patch, ix - k, iy - k

    def _sphere_patch(self, x: float, y: float) -> tuple[np.ndarray, int, int]:
        """The sphere sprite for camera point ``(x, y)`` and its pixel (0, 0)'s position."""
        n = self.params.sphere_shifts
        ix, iy = math.floor(x), math.floor(y)
        kx, ky = int(round((x - ix) * n)), int(round((y - iy) * n))
        if kx == n:
            ix, kx = ix + 1, 0
        if ky == n:
            iy, ky = iy + 1, 0
        c = self._sphere_c
        return self._spheres[ky, kx], ix - c, iy - c

    def _patches(self, world: World) -> list[tuple[np.ndarray, int, int]]:
        """The robots' then the spheres' sprites in view, as ``(patch, x0, y0)``."""
        h, w = self.shape
        out = []
        rob = self._world_to_px(world, world.rob_xy)
        reach = self._robot_half
        for (x, y), th in zip(rob, world.rob_theta):
            if -reach < x < w + reach and -reach < y < h + reach:
                out.append(self._robot_patch(float(x), float(y), float(th)))
        sph = self._world_to_px(world, world.sph_xy)
        c = self._sphere_c
        for x, y in sph:
            if -c < x < w + c and -c < y < h + c:
                out.append(self._sphere_patch(float(x), float(y)))
        return out

    def _blurred_debris(self, world: World) -> np.ndarray:
        """``blur_psf`` of :meth:`debris_layer` (cached with it)."""
        layer = self.debris_layer(world)
        if self._blurred_of is not layer:
            self._blurred = self._blur(layer.copy())
            self._blurred_of = layer
        assert self._blurred is not None
        return self._blurred

    def _blur(self, t: np.ndarray) -> np.ndarray:
        """The objective PSF over a transmission image, in place."""
        sigma = self.params.psf_sigma_px
        if sigma > 0:
            cv2.GaussianBlur(t, (0, 0), sigma, dst=t, borderType=cv2.BORDER_REPLICATE)
        return t

    def transmission(self, world: World) -> np.ndarray:
        """Blurred sample transmission ``blur_psf(T)`` for the current world (a view of
        an internal buffer, overwritten by the next call).

        The blurred debris layer is cached; each frame works out the blur again only in
        windows round the sprites (the blur reaches a few pixels), each on the debris
        and the sprites under it, and copies the rest."""
        layer = self.debris_layer(world)
        blurred = self._blurred_debris(world)
        canvas = self._canvas
        if self._canvas_of is not blurred:
            np.copyto(canvas, blurred)
            self._canvas_boxes = []
            self._canvas_of = blurred
        for y0, y1, x0, x1 in self._canvas_boxes:  # undo the last frame's sprites
            canvas[y0:y1, x0:x1] = blurred[y0:y1, x0:x1]
        patches = self._patches(world)
        reach = blur_reach_px(self.params.psf_sigma_px)
        h, w = self.shape
        boxes = []
        for (y0, y1, x0, x1), members in sprite_groups(patches, (h, w), reach):
            # worked on: 2 reaches round the sprites (columns aligned as in lit_boxes);
            # kept: the reach round them, whose blur sees only this window
            sy0, sy1 = max(y0 - 2 * reach, 0), min(y1 + 2 * reach, h)
            sx0 = max(x0 - 2 * reach, 0) // _ALIGN * _ALIGN
            sx1 = min(-(-(x1 + 2 * reach) // _ALIGN) * _ALIGN, w)
            sub = layer[sy0:sy1, sx0:sx1].copy()
            for i in members:
                patch, px, py = patches[i]
                multiply_window(sub, patch, px - sx0, py - sy0)
            self._blur(sub)
            ky0, ky1, kx0, kx1 = max(y0 - reach, 0), min(y1 + reach, h), max(x0 - reach, 0), min(x1 + reach, w)
            canvas[ky0:ky1, kx0:kx1] = sub[ky0 - sy0 : ky1 - sy0, kx0 - sx0 : kx1 - sx0]
            boxes.append((ky0, ky1, kx0, kx1))
        self._canvas_boxes = boxes
        return canvas

    # ------------------------------------------------------------ output
    def render(self, world: World) -> np.ndarray:
        """One camera frame of the world, sensor shape, ADU: uint16 (uint8 for an 8-bit
        camera, see ``CameraNoise.bit_depth``)."""
        cam = self.params.camera
        trans = self.transmission(world)
        illum = self.illumination(world)
        gain = 1.0
        if cam.enabled and cam.flicker > 0:
            gain += cam.flicker * float(self._noise_rng.standard_normal())
        if cam.enabled:
            return self._expose(trans, illum, gain)
        signal = np.multiply(trans, illum, out=self._signal)
        if gain != 1.0:
            signal *= np.float32(gain)
        signal += np.float32(cam.offset_adu + 0.5)
        np.clip(signal, 0, 65535, out=signal)
        self.frame_index += 1
        if cam.bit_depth >= 16:
            return signal.astype(np.uint16)
        # a shallower ADC: the same full scale in coarser steps
        signal *= np.float32((2**cam.bit_depth - 1) / 65535.0)
        return signal.astype(np.uint8 if cam.bit_depth <= 8 else np.uint16)

    def _warm_up(self) -> None:
        """Compile (or load) the frame kernel now, not at the first snap."""
        one = np.ones((1, 1), np.float32)
        out = np.empty((1, 1), np.uint8 if self.params.camera.bit_depth <= 8 else np.uint16)
        f, t = np.float32(1.0), True
        _expose_kernel(one, one, f, t, f, f, one, 0, 0, 0, f, f, t, out)

    def _expose(self, trans: np.ndarray, illum: np.ndarray, gain: float) -> np.ndarray:
        """The noisy, clipped, digitised frame of transmission x illumination x ``gain``
        (:func:`_expose_kernel`: one pass instead of a dozen over the frame)."""
        cam = self.params.camera
        m = self.params.noise_bank_margin_px
        dy, dx, flip = (
            self._noise_rng.integers(0, m + 1),
            self._noise_rng.integers(0, m + 1),
            self._noise_rng.integers(0, 4),
        )
        depth = cam.bit_depth
        out = np.empty(self.shape, np.uint8 if depth <= 8 else np.uint16)
        _expose_kernel(
            trans,
            illum,
            np.float32(gain),
            gain != 1.0,
            np.float32(1.0 / cam.gain_e_per_adu),
            np.float32((cam.read_noise_e / cam.gain_e_per_adu) ** 2),
            self._noise_bank,
            int(dy),
            int(dx),
            int(flip),
            np.float32(cam.offset_adu + 0.5),
            np.float32((2**depth - 1) / 65535.0),
            depth < 16,
            out,
        )
        self.frame_index += 1
        return out

    def render_with_truth(self, world: World) -> tuple[np.ndarray, dict]:
        """A frame and its ground truth (:func:`truth_dict`)."""
        index = self.frame_index
        frame = self.render(world)
        truth = truth_dict(world)
        truth["frame_index"] = index
        truth["render_seed"] = self.seed
        return frame, truth


@nb.njit(cache=True, nogil=True)
def _expose_kernel(
    trans: np.ndarray,
    illum: np.ndarray,
    gain: np.float32,
    apply_gain: bool,
    inv_gain_e: np.float32,
    read_var: np.float32,
    bank: np.ndarray,
    dy: int,
    dx: int,
    flip: int,
    offset: np.float32,
    scale: np.float32,
    apply_scale: bool,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per pixel, in float32 and in this order (as the numpy passes it replaced); the
    variance ``S / g + (σ_read / g)²`` is shot noise (Gaussian) and read noise:
    ``S = T · B (· gain)``, ``S += sqrt(S / g + σ²) · n``, ``+ offset + 0.5``, clipped to
    0..65535 (scaled to a shallower ADC), truncated. ``n`` is the noise bank from
    ``(dy, dx)``, flipped up-down for ``flip & 1`` and left-right for ``flip & 2``."""
    h, w = trans.shape
    lo, hi = np.float32(0.0), np.float32(65535.0)
    for y in range(h):
        by = dy + (h - 1 - y if flip & 1 else y)
        for x in range(w):
            bx = dx + (w - 1 - x if flip & 2 else x)
            s = trans[y, x] * illum[y, x]
            if apply_gain:
                s = s * gain
            sigma = np.sqrt(s * inv_gain_e + read_var) * bank[by, bx]
            s = min(max(s + sigma + offset, lo), hi)
            if apply_scale:
                s = s * scale
            out[y, x] = s


def truth_dict(world: World) -> dict:
    """``world.truth()`` in the detection schema of DESIGN §5 (camera px), with ids, the
    debris kind and the camera geometry added."""
    scene = world.truth()
    out = scene.to_json()
    for rec, r in zip(out["robots"], scene.robots):
        rec["id"] = r.id
        rec.setdefault("cut_by_border", False)
    for rec, t in zip(out["targets"], scene.targets):
        rec["id"] = t.id
    for rec, d in zip(out["debris"], scene.debris):
        rec["id"] = d.id
        rec["kind"] = world.debris[d.id].kind
    cam = world.camera
    out.update(
        {
            "time_s": scene.time_s,
            "world_seed": world.seed,
            "pixel_size_um": cam.pixel_size_um,
            "stage_offset_um": list(cam.stage_offset_um),
            "sensor_shape": list(cam.sensor_shape),
        }
    )
    return out


def preview_image(frame: np.ndarray, size: int = 1024, low_pct: float = 0.5, high_pct: float = 99.8) -> np.ndarray:
    """An 8-bit downscaled, contrast-stretched copy of a frame for viewing."""
    small = cv2.resize(frame.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    lo, hi = np.percentile(small, [low_pct, high_pct])
    out = np.clip((small - lo) / max(hi - lo, 1e-9) * 255, 0, 255)
    return out.astype(np.uint8)


__all__ = [
    "CameraNoise",
    "DebrisLook",
    "Illumination",
    "RenderParams",
    "Renderer",
    "RobotLook",
    "SphereLook",
    "multiply_window",
    "preview_image",
    "truth_dict",
]
