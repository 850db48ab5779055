"""Light patterns in DMD pixels: robot trap sprites and annulus traps.

Shapes are given in the sample frame (µm) and drawn through ``to_dmd``, a function that
maps sample points ``(n, 2)`` to DMD pixels ``(n, 2)`` (from the fitted calibration on
the rig; from the ground truth in simulator scripts). Mapping every outline vertex, not
just the centre, keeps sprites true to shape where the optics distort.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np
from oetdm.pipeline.gridlookup import contiguous_table, grid_lookup
from oetdm.pipeline.shapes import CogwheelShape, place

ToDmd = Callable[[np.ndarray], np.ndarray]
_SHIFT = 4  # fixed-point bits for sub-pixel polygon vertices
_ONE = 1 << _SHIFT


def _fill(image: np.ndarray, polygons_dmd: list[np.ndarray], value: int) -> None:
    pts = [np.round(p * _ONE).astype(np.int32).reshape(-1, 1, 2) for p in polygons_dmd]
    cv2.fillPoly(image, pts, int(value), lineType=cv2.LINE_8, shift=_SHIFT)


def draw_robot_sprite(
    image: np.ndarray,
    shape: CogwheelShape,
    x_um: float,
    y_um: float,
    theta: float,
    to_dmd: ToDmd,
    value: int = 255,
    vertices: int = 360,
) -> None:
    """Light the robot's body at a pose, in place: the outline with the slot cut in and
    the chamber left dark (so a target in the chamber can still be caged by an annulus).
    Light already drawn is kept."""
    outline = to_dmd(place(shape.outline(vertices), x_um, y_um, theta))
    chamber = to_dmd(place(shape.chamber_outline(), x_um, y_um, theta))
    _fill_window(image, outline, [chamber], value)


def _fill_window(image: np.ndarray, outer: np.ndarray, holes: list[np.ndarray], value: int) -> None:
    """Fill ``outer`` minus ``holes`` (DMD px) into ``image`` by maximum, working in the
    outer polygon's bounding window only."""
    h, w = image.shape[:2]
    x0, y0 = np.floor(outer.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(outer.max(axis=0)).astype(int) + 2
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x0c >= x1c or y0c >= y1c:
        return
    local = np.zeros((y1c - y0c, x1c - x0c), image.dtype)
    off = np.array([x0c, y0c], float)
    _fill(local, [outer - off], value)
    for hole in holes:
        _fill(local, [hole - off], 0)
    window = image[y0c:y1c, x0c:x1c]
    np.maximum(window, local, out=window)


def draw_disk(
    image: np.ndarray, x_um: float, y_um: float, radius_um: float, to_dmd: ToDmd, value: int = 255, vertices: int = 96
) -> None:
    """Fill a disk (e.g. a plain trap for a robot of unknown heading), in place."""
    a = np.linspace(0, 2 * math.pi, vertices, endpoint=False)
    circle = np.stack([x_um + radius_um * np.cos(a), y_um + radius_um * np.sin(a)], 1)
    _fill(image, [to_dmd(circle)], value)


def draw_annulus(
    image: np.ndarray,
    x_um: float,
    y_um: float,
    inner_um: float,
    outer_um: float,
    to_dmd: ToDmd,
    value: int = 255,
    vertices: int = 64,
) -> None:
    """Draw a light ring (dark centre) around a point, in place, without erasing light
    already drawn inside its hole."""
    if not 0 <= inner_um < outer_um:
        raise ValueError(f"need 0 <= inner_um < outer_um, got {inner_um}, {outer_um}")
    a = np.linspace(0, 2 * math.pi, vertices, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    centre = np.array([x_um, y_um])
    _fill_window(image, to_dmd(centre + outer_um * ring), [to_dmd(centre + inner_um * ring)], value)


def annulus_radii_um(target_radius_um: float) -> tuple[float, float]:
    """Inner and outer radius of the annulus that holds a target of a given radius:
    the dark core just clears the target, the ring is wide enough to be resolved."""
    return (target_radius_um + 2.0, target_radius_um + 10.0)


class GridMapping:
    """A fast stand-in for a smooth point mapping: ``f`` tabulated on a regular grid of
    input points and interpolated bilinearly. Exact at the grid nodes; for mappings as
    smooth as a lens distortion the error is far below a pixel at an 8 px step.

    ``origin`` and ``step`` are in input units; points outside the table are mapped by
    ``f`` itself.
    """

    def __init__(
        self,
        f: Callable[[np.ndarray], np.ndarray],
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        step: float = 8.0,
    ):
        self.f = f
        self.origin = (float(x_range[0]), float(y_range[0]))
        self.step = float(step)
        xs = np.arange(x_range[0], x_range[1] + step, step)
        ys = np.arange(y_range[0], y_range[1] + step, step)
        gx, gy = np.meshgrid(xs, ys)
        self.table = contiguous_table(f(np.stack([gx, gy], axis=-1)))

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        q = np.asarray(xy, float)
        out, ok = grid_lookup(self.table, self.origin, self.step, q)
        if not np.all(ok):
            out[~ok] = self.f(q[~ok])
        return out


class PatternPainter:
    """Paints whole projector frames: robot sprites and annuli, in DMD pixels.

    ``camera_to_dmd`` is the fitted calibration (camera px -> DMD px); it is tabulated
    once over the camera sensor, so a frame costs only the polygon fills. Sample points
    reach the camera through ``camera`` (a :class:`pipeline.frames.CameraModel`), whose
    stage offset may change between frames (:meth:`set_camera`).
    """

    def __init__(
        self,
        dmd_shape: tuple[int, int],
        camera_to_dmd: Callable[[np.ndarray], np.ndarray],
        camera,
        shape: CogwheelShape,
        target_radius_um: float = 5.0,
    ):
        rows, cols = dmd_shape
        self.dmd_shape = (rows, cols)
        h, w = camera.sensor_shape
        self._cam_to_dmd = GridMapping(camera_to_dmd, (-256.0, w + 256.0), (-256.0, h + 256.0), 8.0)
        self.camera = camera
        self.shape = shape
        self.annulus_um = annulus_radii_um(target_radius_um)
        self._outline = shape.outline(360)
        self._chamber = shape.chamber_outline()
        a = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        self._ring = np.stack([np.cos(a), np.sin(a)], 1)[None]
        self.image = np.zeros(self.dmd_shape, np.uint8)

    def set_camera(self, camera) -> None:
        """Follow a stage move (the DMD is fixed to the camera, not the sample)."""
        self.camera = camera

    def to_dmd(self, xy_um: np.ndarray) -> np.ndarray:
        """Sample µm (..., 2) -> DMD px (..., 2) through the calibration."""
        return self._cam_to_dmd(self.camera.sample_to_camera(xy_um))

    def paint(
        self,
        poses: list[tuple[float, float, float]],
        annuli: Sequence[tuple[float, float]] = (),
        sprite_value: int = 255,
    ) -> np.ndarray:
        """A fresh frame with a sprite at each pose ``(x µm, y µm, θ rad)`` and an annulus
        round each point ``(x µm, y µm)``; sprites lit at ``sprite_value`` (1-255, annuli
        always full). The returned array is reused by the next call."""
        img = self.image
        img[:] = 0
        if len(annuli):
            # All rings in two fills: outer disks lit, then their cores dark. Sprites come
            # after and are merged by maximum, so a core never darkens a robot.
            centres = np.asarray(annuli, float).reshape(-1, 1, 2)
            inner, outer = self.annulus_um
            outer_px = self.to_dmd(centres + outer * self._ring)
            inner_px = self.to_dmd(centres + inner * self._ring)
            _fill(img, list(outer_px), 255)
            _fill(img, list(inner_px), 0)
        for x, y, th in poses:
            outline = self.to_dmd(place(self._outline, x, y, th))
            chamber = self.to_dmd(place(self._chamber, x, y, th))
            _fill_window(img, outline, [chamber], sprite_value)
        return img
