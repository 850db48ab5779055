"""The cargo check: is a carried target still in its robot's chamber?

While a robot carries a target, each tracking frame is searched in a small window about
the robot's tracked pose: the window is divided by its own background (the median of its
outer ring, clear substrate round the robot), bright cores inside the chamber and the
slot are taken as candidates, and each must pass the microsphere ring test of
:mod:`pipeline.detect_spheres`. A target is *held* when one passes deep in the chamber,
*at the mouth* when the only ones lie in the slot or at the chamber's rim on the slot's
side (it is on its way out), and *gone* when none is seen. The chamber is brighter than
the substrate and unevenly so, so a candidate core is judged against the dark ring a
sphere draws round itself (its own surround), not against a fixed level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from oetdm.pipeline.detect_prep import window
from oetdm.pipeline.detect_spheres import SphereDetectionParams, ring_test
from oetdm.pipeline.frames import DEFAULT_PIXEL_SIZE_UM
from oetdm.pipeline.scene import Robot
from oetdm.pipeline.shapes import CogwheelShape


@dataclass(frozen=True)
class CargoParams:
    """Geometry of the check (µm unless marked) and the sphere test's own parameters."""

    shape: CogwheelShape = field(default_factory=CogwheelShape)
    pixel_size_um: float = DEFAULT_PIXEL_SIZE_UM
    #: a sphere centre this near the chamber wall (µm), on the slot side, is at the mouth. A
    #: sphere is taken in when its centre passes a radius inside the wall (the simulated
    #: world's capture rule), so a freshly caught one sits about that deep: not at the mouth.
    mouth_um: float = 3.0
    mouth_half_angle_rad: float = 0.9  # the slot side: within this of the heading
    min_core_rise: float = 0.12  # a candidate core is this much brighter than the ring round it
    spheres: SphereDetectionParams = field(default_factory=SphereDetectionParams)


@dataclass(frozen=True)
class CargoSeen:
    """What one frame shows in one robot's chamber: ``state`` is ``"held"``, ``"mouth"``
    or ``"gone"``; ``spheres`` are the centres found (camera px) and ``local_um`` the
    same in the robot's frame (µm, u along the heading, out through the slot)."""

    robot: int
    state: str
    spheres: tuple[tuple[float, float], ...] = ()
    local_um: tuple[tuple[float, float], ...] = ()


def _normalised(frame: np.ndarray, x: float, y: float, half: int) -> tuple[np.ndarray, int, int]:
    """The window divided by the median of its 4-pixel outer ring (float32)."""
    win, x0, y0 = window(frame, x, y, half, fill=0)
    win = win.astype(np.float32)
    ring = np.concatenate([win[:4].ravel(), win[-4:].ravel(), win[:, :4].ravel(), win[:, -4:].ravel()])
    ring = ring[ring > 0]
    level = float(np.median(ring)) if len(ring) else 1.0
    win /= max(level, 1e-6)
    win[win == 0] = 1.0
    return win, x0, y0


def chamber_spheres(frame: np.ndarray, robot: Robot, params: CargoParams = CargoParams()) -> CargoSeen:
    """The spheres in ``robot``'s chamber and slot in ``frame`` (camera px), and the
    verdict on its cargo."""
    sh = params.shape
    px = params.pixel_size_um
    half = int(math.ceil(sh.outer_radius / px)) + 8
    norm, x0, y0 = _normalised(frame, robot.x, robot.y, half)
    g = cv2.GaussianBlur(norm, (0, 0), params.spheres.gauss_sigma)
    yy, xx = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    c, s = math.cos(robot.theta), math.sin(robot.theta)
    du, dv = (xx + x0 - robot.x) * px, (yy + y0 - robot.y) * px
    u, v = c * du + s * dv, -s * du + c * dv
    a = params.spheres.radius_um
    inside = sh.in_slot_or_chamber(u, v, margin=0.5 * a) & (np.hypot(u, v) < sh.outer_radius)
    rise = g - cv2.filter2D(g, -1, _ring_kernel(params.spheres.radius_px))
    peaks = (rise >= cv2.dilate(rise, np.ones((3, 3), np.uint8))) & inside & (rise > params.min_core_rise)
    found: list[tuple[float, float]] = []
    local: list[tuple[float, float]] = []
    for py, pxx in zip(*np.nonzero(peaks)):
        ok, sx, sy = ring_test(norm, float(pxx), float(py), params.spheres)
        if not ok:
            continue
        wx, wy = x0 + sx, y0 + sy
        if any(math.hypot(wx - fx, wy - fy) < 2 * a / px for fx, fy in found):
            continue
        du, dv = (wx - robot.x) * px, (wy - robot.y) * px
        found.append((float(wx), float(wy)))
        local.append((float(c * du + s * dv), float(-s * du + c * dv)))
    if not found:
        return CargoSeen(robot.id, "gone")
    deep = [p for p in local if not _at_mouth(p, sh, params)]
    return CargoSeen(robot.id, "held" if deep else "mouth", tuple(found), tuple(local))


def _ring_kernel(radius_px: float) -> np.ndarray:
    """A normalised ring at a sphere's dark rim (0.6-1.05 of its radius, px)."""
    n = int(math.ceil(1.1 * radius_px))
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1]
    rr = np.hypot(xx, yy)
    k = ((rr >= 0.6 * radius_px) & (rr <= 1.05 * radius_px)).astype(np.float32)
    return k / k.sum()


def _at_mouth(local_um: tuple[float, float], sh: CogwheelShape, params: CargoParams) -> bool:
    """A sphere centre in the slot, or at the chamber's wall on the slot's side."""
    u, v = local_um
    r = math.hypot(u, v)
    if r >= sh.chamber_radius:
        return True
    return r > sh.chamber_radius - params.mouth_um and abs(math.atan2(v, u)) < params.mouth_half_angle_rad


@dataclass
class CargoWatch:
    """Turns per-frame verdicts into events: a robot whose target is not held for
    ``frames`` frames in a row has lost it (at 8 Hz tracking, 3 frames ≈ 0.4 s)."""

    frames: int = 3
    misses: dict[int, int] = field(default_factory=dict)  # robot id -> frames in a row not held
    last: dict[int, CargoSeen] = field(default_factory=dict)

    def see(self, seen: CargoSeen) -> bool:
        """Book one frame's verdict; True when the robot has lost its target."""
        self.last[seen.robot] = seen
        if seen.state == "held":
            self.misses.pop(seen.robot, None)
            return False
        self.misses[seen.robot] = self.misses.get(seen.robot, 0) + 1
        return self.misses[seen.robot] >= self.frames

    def reset(self) -> None:
        self.misses.clear()
        self.last.clear()
