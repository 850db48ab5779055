"""Geometry of the cogwheel microrobot, shared by trap sprites and the simulator.

The robot is an SU-8 cogwheel (seed paper Fig. 1): outer (tooth-tip) diameter 200 µm,
six teeth, and a semi-enclosed chamber at the centre that opens to the rim through one
slot. Its heading points from the centre out through the slot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class CogwheelShape:
    """Cogwheel outline in the robot's own frame (lengths in µm, angles in radians).

    Angles ``phi`` are measured from the heading. Teeth are centred half a pitch away
    from the heading so the slot opens through a gap between two teeth.
    """

    outer_radius: float = 100.0
    root_radius: float = 80.0
    teeth: int = 6
    tooth_fraction: float = 0.5
    chamber_radius: float = 42.0
    slot_half_width: float = 16.0

    def __post_init__(self) -> None:
        if not 0 < self.chamber_radius < self.root_radius < self.outer_radius:
            raise ValueError("need 0 < chamber_radius < root_radius < outer_radius")
        if not 0 < self.slot_half_width < self.chamber_radius:
            raise ValueError("need 0 < slot_half_width < chamber_radius")
        if self.teeth < 1 or not 0 < self.tooth_fraction < 1:
            raise ValueError("need teeth >= 1 and 0 < tooth_fraction < 1")

    def scaled(self, factor: float) -> CogwheelShape:
        """The same shape with every length multiplied by ``factor``."""
        return CogwheelShape(
            self.outer_radius * factor,
            self.root_radius * factor,
            self.teeth,
            self.tooth_fraction,
            self.chamber_radius * factor,
            self.slot_half_width * factor,
        )

    def is_tooth(self, phi: np.ndarray) -> np.ndarray:
        """True where angle ``phi`` (from the heading) falls on a tooth."""
        pitch = 2 * math.pi / self.teeth
        # Angle from the nearest tooth centre (teeth are centred at pitch/2 + k*pitch).
        rel = np.mod(np.asarray(phi, float), pitch) - pitch / 2
        return np.abs(rel) < self.tooth_fraction * pitch / 2

    def rim_radius(self, phi: np.ndarray) -> np.ndarray:
        """Radius of the outer outline (teeth and root, not the slot) at ``phi``."""
        return np.where(self.is_tooth(phi), self.outer_radius, self.root_radius)

    def outline(self, n: int = 720) -> np.ndarray:
        """Outer outline as an ``(n, 2)`` polygon in the robot frame (heading along +x),
        the slot cut in: follows the rim, then into the slot to the chamber."""
        phi = np.linspace(-math.pi, math.pi, n, endpoint=False)
        r = self.rim_radius(phi)
        pts = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
        slot = np.abs(pts[:, 1]) < self.slot_half_width
        front = pts[:, 0] > 0
        cut = slot & front
        pts[cut, 1] = np.sign(pts[cut, 1]) * self.slot_half_width
        pts[cut, 0] = np.sqrt(max(self.chamber_radius**2 - self.slot_half_width**2, 0.0))
        return pts

    def chamber_outline(self, n: int = 180) -> np.ndarray:
        """The chamber and its slot as one ``(m, 2)`` polygon in the robot frame."""
        h = self.slot_half_width
        a = math.asin(h / self.chamber_radius)
        phi = np.linspace(a, 2 * math.pi - a, n)
        arc = np.stack([self.chamber_radius * np.cos(phi), self.chamber_radius * np.sin(phi)], 1)
        x_out = self.outer_radius + 1.0
        x_in = self.chamber_radius * math.cos(a)
        slot = np.array([[x_in, -h], [x_out, -h], [x_out, h], [x_in, h]])
        return np.concatenate([slot[2:], arc, slot[:2]])[::-1]

    def in_slot_or_chamber(self, u: np.ndarray, v: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True for robot-frame points (u along the heading) inside the chamber or the
        slot, shrunk by ``margin`` (e.g. a sphere's radius)."""
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        in_chamber = np.hypot(u, v) < self.chamber_radius - margin
        in_slot = (u > 0) & (np.abs(v) < self.slot_half_width - margin)
        return in_chamber | in_slot

    @cached_property
    def area(self) -> float:
        """Area of the filled outer outline, µm²."""
        p = self.outline()
        x, y = p[:, 0], p[:, 1]
        return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def place(points: np.ndarray, x: float, y: float, theta: float) -> np.ndarray:
    """Robot-frame points ``(n, 2)`` rotated by ``theta`` and moved to ``(x, y)``."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return points @ rot.T + np.array([x, y])
