"""Scene records: what the rig knows about robots, targets and obstacles.

Every record carries plain coordinates; the :class:`Scene` that holds them names the
frame they are in (``"camera"``: pixels, x = column, y = row; ``"sample"``: micrometres
on the OET device, x right, y down, origin at the device's top-left corner).
:meth:`pipeline.frames.CameraModel.scene_to_sample` converts a camera-frame scene.

Headings are radians, ``atan2(dy, dx)`` in the scene's frame, pointing from a robot's
centre out through its chamber opening.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

Frame = Literal["camera", "sample"]


@dataclass(frozen=True)
class Robot:
    """A microrobot's pose.

    x, y: centre; radius: outer (tooth-tip) radius; theta: heading in radians.
    ``cut_by_border`` marks a robot only partly inside the image (its pose is then
    an estimate from the visible part). ``score``: the detector's confidence in [0, 1]
    (its template match), None where there is no detector (ground truth, tracking input).
    """

    x: float
    y: float
    radius: float
    theta: float = 0.0
    id: int = -1
    cut_by_border: bool = False
    score: float | None = None

    @property
    def xy(self) -> tuple[float, float]:
        return (self.x, self.y)


@dataclass(frozen=True)
class Target:
    """A target object (microsphere or cell): centre and radius; ``score`` as for
    :class:`Robot` (the ring contrast over the frame's noise, mapped to [0, 1])."""

    x: float
    y: float
    radius: float
    id: int = -1
    score: float | None = None

    @property
    def xy(self) -> tuple[float, float]:
        return (self.x, self.y)


@dataclass(frozen=True)
class Debris:
    """An obstacle region: centroid, area (frame units squared) and bounding box
    ``(x0, y0, x1, y1)`` (inclusive-exclusive in pixels for camera-frame debris)."""

    x: float
    y: float
    area: float
    bbox: tuple[float, float, float, float]
    id: int = -1


@dataclass(frozen=True)
class OccupancyGrid:
    """Blocked cells on a square grid in the sample frame.

    ``blocked[i, j]`` is True when the square ``[j, j+1) x [i, i+1)`` times
    ``resolution_um`` (offset by ``origin_um``) holds an obstacle. Row = y.
    """

    blocked: np.ndarray
    resolution_um: float
    origin_um: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.blocked.ndim != 2:
            raise ValueError(f"occupancy must be 2-D, got shape {self.blocked.shape}")
        if not self.resolution_um > 0:
            raise ValueError(f"resolution_um must be > 0, got {self.resolution_um}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.blocked.shape

    @property
    def extent_um(self) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` covered by the grid, µm."""
        h, w = self.blocked.shape
        x0, y0 = self.origin_um
        return (x0, y0, x0 + w * self.resolution_um, y0 + h * self.resolution_um)

    def cell_of(self, x_um: float, y_um: float) -> tuple[int, int]:
        """Row, column of the cell holding a sample point."""
        j = math.floor((x_um - self.origin_um[0]) / self.resolution_um)
        i = math.floor((y_um - self.origin_um[1]) / self.resolution_um)
        return i, j

    def free_fraction(self) -> float:
        return float(1.0 - self.blocked.mean()) if self.blocked.size else 1.0


def cells_touching_disk(
    shape: tuple[int, int], resolution_um: float, origin_um: tuple[float, float], x_um: float, y_um: float, r_um: float
):
    """The grid cells whose square a disk reaches (closer than ``r_um`` to its centre):
    ``(rows, cols, mask)`` with ``rows``/``cols`` slices of the grid and ``mask`` the
    cells inside that window, or None when the disk misses the grid."""
    h, w = shape
    x, y = (x_um - origin_um[0]) / resolution_um, (y_um - origin_um[1]) / resolution_um
    r = r_um / resolution_um
    i0, i1 = max(0, math.floor(y - r)), min(h, math.floor(y + r) + 1)
    j0, j1 = max(0, math.floor(x - r)), min(w, math.floor(x + r) + 1)
    if i0 >= i1 or j0 >= j1:
        return None
    ii, jj = np.mgrid[i0:i1, j0:j1]
    dx = np.maximum(np.maximum(jj - x, x - (jj + 1)), 0.0)
    dy = np.maximum(np.maximum(ii - y, y - (ii + 1)), 0.0)
    return slice(i0, i1), slice(j0, j1), np.hypot(dx, dy) < r


@dataclass(frozen=True)
class Scene:
    """Everything seen at one instant, in one frame."""

    robots: tuple[Robot, ...] = ()
    targets: tuple[Target, ...] = ()
    debris: tuple[Debris, ...] = ()
    frame: Frame = "camera"
    occupancy: OccupancyGrid | None = None
    time_s: float = 0.0
    extras: dict = field(default_factory=dict)

    def with_(self, **changes) -> Scene:
        """A copy with some fields replaced."""
        return replace(self, **changes)

    def to_json(self) -> dict:
        """The detection schema of DESIGN §5 (without ``seconds``)."""
        return {
            "frame": self.frame,
            "robots": [
                {
                    "x": r.x,
                    "y": r.y,
                    "radius": r.radius,
                    "theta": r.theta,
                    **({"cut_by_border": True} if r.cut_by_border else {}),
                    **({"score": r.score} if r.score is not None else {}),
                }
                for r in self.robots
            ],
            "targets": [
                {"x": t.x, "y": t.y, "radius": t.radius, **({"score": t.score} if t.score is not None else {})}
                for t in self.targets
            ],
            "debris": [{"x": d.x, "y": d.y, "area": d.area, "bbox": list(d.bbox)} for d in self.debris],
        }

    @classmethod
    def from_json(cls, data: dict, frame: Frame | None = None) -> Scene:
        """Inverse of :meth:`to_json`; ids are the list positions."""
        return cls(
            robots=tuple(
                Robot(
                    float(r["x"]),
                    float(r["y"]),
                    float(r["radius"]),
                    float(r.get("theta", 0.0)),
                    id=i,
                    cut_by_border=bool(r.get("cut_by_border", False)),
                    score=None if r.get("score") is None else float(r["score"]),
                )
                for i, r in enumerate(data.get("robots", []))
            ),
            targets=tuple(
                Target(
                    float(t["x"]),
                    float(t["y"]),
                    float(t["radius"]),
                    id=i,
                    score=None if t.get("score") is None else float(t["score"]),
                )
                for i, t in enumerate(data.get("targets", []))
            ),
            debris=tuple(
                Debris(float(d["x"]), float(d["y"]), float(d["area"]), tuple(float(v) for v in d["bbox"]), id=i)  # type: ignore[arg-type]
                for i, d in enumerate(data.get("debris", []))
            ),
            frame=frame or data.get("frame", "camera"),
        )
