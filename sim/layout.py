"""Seeded random layouts for :class:`sim.world.World`: robots, microspheres and debris.

Everything is in the sample frame (µm). A layout is drawn for one world seed because the
working area (where the DMD reaches inside the camera field) depends on the seeded
optics: build the world with ``World(layout, params, seed)`` using the same seed and
params as :func:`random_layout`.

Debris comes in two kinds (seed paper Fig. 2, 4): irregular *blobs* (star-shaped random
polygons 5–60 µm across) and *fibres* (smooth random curves 50–400 µm long, 2–6 µm wide,
as closed polygons). Debris is spread over the camera field and a margin around it (the
stage may move); it never covers a robot centre or a sphere and, unless asked, keeps
clear of robots altogether (a robot touching debris cannot move in the world).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from oetdm.sim.params import WorldParams
from oetdm.sim.world import DebrisShape, Layout, World

#: Debris objects per mm² for the named levels.
DEBRIS_LEVELS: dict[str, float] = {"none": 0.0, "low": 3.0, "medium": 10.0, "high": 25.0}


@dataclass(frozen=True)
class LayoutOptions:
    """Knobs of :func:`random_layout` beyond the counts (lengths in µm).

    ``near_robot_fraction``: share of spheres dropped 5–60 µm from a robot's rim.
    ``sphere_pairs``: pairs of spheres touching each other. ``chamber_spheres``: spheres
    placed in robot 0's chamber. ``fibre_across_robot``: one fibre laid across robot 0's
    body (off its centre). ``robot_cut_by_border``: one extra robot whose centre lies
    within a radius of the left image border (outside the working area).
    ``debris_touching_robots``: blobs placed against robots' rims.
    ``debris_margin_um``: how far debris spreads beyond the camera field.
    ``fibre_fraction``: share of the debris that is fibres.
    ``spheres_in``: ``"working"`` (inside the working area) or ``"field"`` (camera field).
    """

    near_robot_fraction: float = 0.3
    sphere_pairs: int = 0
    chamber_spheres: int = 0
    fibre_across_robot: bool = False
    robot_cut_by_border: bool = False
    debris_touching_robots: int = 0
    debris_margin_um: float = 600.0
    fibre_fraction: float = 0.2
    spheres_in: str = "working"
    robot_clearance_um: float = 30.0


def default_stage_offset_um(params: WorldParams) -> tuple[float, float]:
    """Stage offset that centres the camera field on the device, µm."""
    fw = params.sensor_shape[1] * params.pixel_size_um
    fh = params.sensor_shape[0] * params.pixel_size_um
    w, h = params.device_size_um
    return ((w - fw) / 2, (h - fh) / 2)


def working_area_for(
    seed: int, params: WorldParams, stage_offset_um: tuple[float, float]
) -> tuple[float, float, float, float]:
    """Working area ``(x0, y0, x1, y1)`` µm of the world built with this seed and params."""
    return World(Layout(stage_offset_um=stage_offset_um), params, seed).working_area_um()


def debris_density_per_mm2(debris: str | float) -> float:
    """Debris objects per mm² for a level name or a number."""
    if isinstance(debris, str):
        key = debris.strip().lower()
        if key in DEBRIS_LEVELS:
            return DEBRIS_LEVELS[key]
        try:
            value = float(key)
        except ValueError:
            raise ValueError(
                f"debris level must be one of {sorted(DEBRIS_LEVELS)} or a number (objects per mm²), got {debris!r}"
            ) from None
    else:
        value = float(debris)
    if not (value >= 0 and math.isfinite(value)):
        raise ValueError(f"debris density must be a finite number >= 0, got {debris!r}")
    return value


# ------------------------------------------------------------------ shapes
def blob_polygon(
    rng: np.random.Generator, centre: tuple[float, float], diameter_um: float, vertices: int = 28
) -> np.ndarray:
    """A star-shaped irregular polygon ``(n, 2)`` µm of about ``diameter_um`` across."""
    phi = np.linspace(0, 2 * math.pi, vertices, endpoint=False)
    r = np.ones(vertices)
    for k in range(1, 6):
        amp = rng.uniform(0, 0.28 / k)
        r += amp * np.cos(k * phi + rng.uniform(0, 2 * math.pi))
    r = np.clip(r * rng.uniform(0.9, 1.1, vertices), 0.35, None)
    r *= 0.5 * diameter_um / r.max()
    return np.stack([centre[0] + r * np.cos(phi), centre[1] + r * np.sin(phi)], 1)


def fibre_polygon(
    rng: np.random.Generator,
    start: tuple[float, float],
    heading: float,
    length_um: float,
    width_um: float,
    step_um: float = 3.0,
) -> np.ndarray:
    """A smooth random curve ``length_um`` long and ``width_um`` wide as a closed polygon."""
    n = max(int(length_um / step_um), 4)
    # Curvature (1/µm): a constant bend plus smooth wiggles; radii mostly > 150 µm.
    wiggle = cv2.GaussianBlur(rng.normal(0, 0.03, n).reshape(1, -1), (0, 0), 8, borderType=cv2.BORDER_REFLECT).ravel()
    curvature = rng.uniform(-1 / 300, 1 / 300) + wiggle
    ang = heading + np.cumsum(curvature * step_um)
    pts = np.asarray(start, float) + np.cumsum(np.stack([np.cos(ang), np.sin(ang)], 1) * step_um, axis=0)
    normal = np.stack([-np.sin(ang), np.cos(ang)], 1)
    taper = np.clip(np.minimum(np.arange(n), np.arange(n)[::-1]) / 3.0, 0.3, 1.0)
    half = 0.5 * width_um * (1 + 0.15 * np.sin(np.linspace(0, rng.uniform(2, 8), n))) * taper
    left = pts + normal * half[:, None]
    right = pts - normal * half[:, None]
    return np.concatenate([left, right[::-1]])


def random_blob_diameter(rng: np.random.Generator) -> float:
    """Blob size, log-uniform in 5–60 µm (small debris is the most common)."""
    return float(math.exp(rng.uniform(math.log(5.0), math.log(60.0))))


# ----------------------------------------------------------------- checks
def _distance_to_polygon(poly: np.ndarray, xy: tuple[float, float]) -> float:
    """Signed distance µm from a point to a polygon's edge (positive inside)."""
    return cv2.pointPolygonTest(poly.astype(np.float32).reshape(-1, 1, 2), (float(xy[0]), float(xy[1])), True)


def _polygon_clear_of(poly: np.ndarray, points: np.ndarray, clearance: np.ndarray) -> bool:
    """True when every point is outside ``poly`` by more than its clearance (µm)."""
    if len(points) == 0:
        return True
    c = poly.mean(axis=0)
    reach = float(np.max(np.hypot(*(poly - c).T)))
    near = np.hypot(*(points - c).T) < reach + clearance
    return all(_distance_to_polygon(poly, tuple(p)) < -cl for p, cl in zip(points[near], clearance[near]))


class _Builder:
    """Accumulates a layout while checking every placement against what is already there."""

    def __init__(
        self,
        rng: np.random.Generator,
        params: WorldParams,
        options: LayoutOptions,
        working: tuple[float, float, float, float],
        field: tuple[float, float, float, float],
    ):
        self.rng = rng
        self.params = params
        self.opt = options
        self.working = working
        self.field = field
        self.R = params.robot.shape.outer_radius
        self.a = params.sphere.radius_um
        self.robots: list[tuple[float, float, float]] = []
        self.spheres: list[tuple[float, float]] = []
        self.debris: list[DebrisShape] = []

    # robots
    def robot_fits(self, x: float, y: float) -> bool:
        w, h = self.params.device_size_um
        if not (self.R <= x <= w - self.R and self.R <= y <= h - self.R):
            return False
        gap = 2 * self.R + self.opt.robot_clearance_um
        return all(math.hypot(x - rx, y - ry) >= gap for rx, ry, _ in self.robots)

    def add_robots(self, n: int) -> None:
        x0, y0, x1, y1 = self.working
        m = self.R + 5.0
        if x1 - x0 < 2 * m or y1 - y0 < 2 * m:
            raise ValueError("working area too small for a robot")
        for i in range(n):
            for _ in range(2000):
                x, y = self.rng.uniform(x0 + m, x1 - m), self.rng.uniform(y0 + m, y1 - m)
                if self.robot_fits(x, y):
                    self.robots.append((x, y, float(self.rng.uniform(-math.pi, math.pi))))
                    break
            else:
                raise ValueError(f"could not place {n} robots without overlap in the working area (placed {i})")

    def add_robot_cut_by_border(self) -> None:
        fx0, fy0, fx1, fy1 = self.field
        for _ in range(2000):
            x = fx0 + self.rng.uniform(-0.4, 0.6) * self.R
            y = self.rng.uniform(fy0 + self.R, fy1 - self.R)
            if self.robot_fits(x, y):
                self.robots.append((x, y, float(self.rng.uniform(-math.pi, math.pi))))
                return
        raise ValueError("could not place a robot on the image border")

    # spheres
    def sphere_fits(self, x: float, y: float, allow_touch: bool = False) -> bool:
        min_gap = 2 * self.a + (0.0 if allow_touch else 1.0)
        for rx, ry, _ in self.robots:
            if math.hypot(x - rx, y - ry) < self.R + self.a + 1.0:
                return False
        return all(math.hypot(x - sx, y - sy) >= min_gap for sx, sy in self.spheres)

    def sphere_region(self) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = self.working if self.opt.spheres_in == "working" else self.field
        m = 3 * self.a
        return (x0 + m, y0 + m, x1 - m, y1 - m)

    def add_sphere_near_robot(self) -> bool:
        if not self.robots:
            return False
        rx, ry, _ = self.robots[int(self.rng.integers(len(self.robots)))]
        x0, y0, x1, y1 = self.sphere_region()
        for _ in range(200):
            r = self.R + self.a + self.rng.uniform(5.0, 60.0)
            p = self.rng.uniform(0, 2 * math.pi)
            x, y = rx + r * math.cos(p), ry + r * math.sin(p)
            if x0 <= x <= x1 and y0 <= y <= y1 and self.sphere_fits(x, y):
                self.spheres.append((x, y))
                return True
        return False

    def add_sphere_anywhere(self) -> None:
        x0, y0, x1, y1 = self.sphere_region()
        for _ in range(2000):
            x, y = self.rng.uniform(x0, x1), self.rng.uniform(y0, y1)
            if self.sphere_fits(x, y):
                self.spheres.append((x, y))
                return
        raise ValueError("could not place a sphere: field too crowded")

    def add_touching_pair(self) -> None:
        x0, y0, x1, y1 = self.sphere_region()
        for _ in range(2000):
            x, y = self.rng.uniform(x0, x1), self.rng.uniform(y0, y1)
            p = self.rng.uniform(0, 2 * math.pi)
            d = 2 * self.a + 0.2
            x2, y2 = x + d * math.cos(p), y + d * math.sin(p)
            if self.sphere_fits(x, y) and self.sphere_fits(x2, y2):
                self.spheres += [(x, y), (x2, y2)]
                return
        raise ValueError("could not place a touching sphere pair")

    def add_chamber_spheres(self, n: int) -> None:
        if not self.robots:
            raise ValueError("chamber spheres need at least one robot")
        shape = self.params.robot.shape
        rx, ry, th = self.robots[0]
        c, s = math.cos(th), math.sin(th)
        limit = shape.chamber_radius - self.a - 1.0
        placed = 0
        for _ in range(5000):
            if placed == n:
                return
            u, v = self.rng.uniform(-limit, limit, 2)
            if math.hypot(u, v) > limit:
                continue
            x, y = rx + c * u - s * v, ry + s * u + c * v
            if all(math.hypot(x - sx, y - sy) >= 2 * self.a + 0.5 for sx, sy in self.spheres):
                self.spheres.append((x, y))
                placed += 1
        raise ValueError(f"could not fit {n} spheres in a chamber")

    # debris
    def debris_ok(self, poly: np.ndarray, touch_robots: bool = False, allow_robot_body: bool = False) -> bool:
        sph = np.asarray(self.spheres, float).reshape(-1, 2)
        if not _polygon_clear_of(poly, sph, np.full(len(sph), self.a + 2.0)):
            return False
        rob = np.asarray([r[:2] for r in self.robots], float).reshape(-1, 2)
        if allow_robot_body:
            clear = np.full(len(rob), 0.3 * self.R)  # off the centre and the chamber
        elif touch_robots:
            clear = np.full(len(rob), self.R - 12.0)  # may overlap the rim by ~12 µm
        else:
            clear = np.full(len(rob), self.R + 15.0)
        return _polygon_clear_of(poly, rob, clear)

    def debris_region(self) -> tuple[float, float, float, float]:
        m = self.opt.debris_margin_um
        x0, y0, x1, y1 = self.field
        w, h = self.params.device_size_um
        return (max(x0 - m, 0.0), max(y0 - m, 0.0), min(x1 + m, w), min(y1 + m, h))

    def random_debris(self, xy: tuple[float, float]) -> DebrisShape:
        if self.rng.random() < self.opt.fibre_fraction:
            poly = fibre_polygon(
                self.rng, xy, self.rng.uniform(0, 2 * math.pi), self.rng.uniform(50, 400), self.rng.uniform(2, 6)
            )
            return DebrisShape(poly, "fibre", float(self.rng.uniform(0.4, 0.9)))
        poly = blob_polygon(self.rng, xy, random_blob_diameter(self.rng))
        return DebrisShape(poly, "blob", float(self.rng.uniform(0.3, 0.95)))

    def add_debris(self, density_per_mm2: float) -> None:
        x0, y0, x1, y1 = self.debris_region()
        n = int(round(density_per_mm2 * (x1 - x0) * (y1 - y0) * 1e-6))
        for _ in range(n):
            for _ in range(30):
                d = self.random_debris((self.rng.uniform(x0, x1), self.rng.uniform(y0, y1)))
                if self.debris_ok(d.polygon_um):
                    self.debris.append(d)
                    break

    def add_debris_touching_robots(self, n: int) -> None:
        if not self.robots and n:
            raise ValueError("debris touching robots needs at least one robot")
        for i in range(n):
            rx, ry, _ = self.robots[i % len(self.robots)]
            for _ in range(500):
                diam = self.rng.uniform(15, 45)
                p = self.rng.uniform(0, 2 * math.pi)
                r = self.R + 0.5 * diam - self.rng.uniform(2, 8)
                poly = blob_polygon(self.rng, (rx + r * math.cos(p), ry + r * math.sin(p)), diam)
                if self.debris_ok(poly, touch_robots=True):
                    self.debris.append(DebrisShape(poly, "blob", float(self.rng.uniform(0.5, 0.9))))
                    break
            else:
                raise ValueError("could not place debris against a robot")

    def add_fibre_across_robot(self) -> None:
        if not self.robots:
            raise ValueError("a fibre across a robot needs at least one robot")
        rx, ry, _ = self.robots[0]
        for _ in range(500):
            p = self.rng.uniform(0, 2 * math.pi)  # direction of the fibre
            off = self.rng.uniform(0.5, 0.8) * self.R * self.rng.choice([-1.0, 1.0])
            length = self.rng.uniform(250, 400)
            cx, cy = rx - off * math.sin(p), ry + off * math.cos(p)
            start = (cx - 0.5 * length * math.cos(p), cy - 0.5 * length * math.sin(p))
            poly = fibre_polygon(self.rng, start, p, length, self.rng.uniform(3, 6))
            gap = -_distance_to_polygon(poly, (rx, ry))  # centre to the fibre's edge
            if 0.3 * self.R < gap < 0.85 * self.R and self.debris_ok(poly, allow_robot_body=True):
                self.debris.append(DebrisShape(poly, "fibre", float(self.rng.uniform(0.6, 0.9))))
                return
        raise ValueError("could not lay a fibre across a robot")


def random_layout(
    seed: int,
    n_robots: int = 3,
    n_spheres: int = 20,
    debris: str | float = "low",
    params: WorldParams | None = None,
    stage_offset_um: tuple[float, float] | None = None,
    options: LayoutOptions | None = None,
    **option_overrides,
) -> Layout:
    """A seeded random layout for ``World(layout, params, seed)``.

    ``debris``: ``"none" | "low" | "medium" | "high"`` or objects per mm². Extra keyword
    arguments override fields of :class:`LayoutOptions` (e.g. ``sphere_pairs=1``).
    Raises ``ValueError`` when the request cannot be met (too many robots, bad level).
    """
    params = params or WorldParams()
    opt = options or LayoutOptions()
    if option_overrides:
        opt = LayoutOptions(**{**opt.__dict__, **option_overrides})
    if n_robots < 0 or n_spheres < 0:
        raise ValueError("n_robots and n_spheres must be >= 0")
    if opt.spheres_in not in ("working", "field"):
        raise ValueError(f"spheres_in must be 'working' or 'field', got {opt.spheres_in!r}")
    density = debris_density_per_mm2(debris)
    offset = stage_offset_um if stage_offset_um is not None else default_stage_offset_um(params)
    offset = (float(offset[0]), float(offset[1]))
    working = working_area_for(seed, params, offset)
    world_cam = World(Layout(stage_offset_um=offset), params, seed).camera
    field = world_cam.field_rect_um

    b = _Builder(np.random.default_rng([seed, 7]), params, opt, working, field)
    b.add_robots(n_robots)
    if opt.robot_cut_by_border:
        b.add_robot_cut_by_border()
    if opt.chamber_spheres:
        b.add_chamber_spheres(opt.chamber_spheres)
    for _ in range(opt.sphere_pairs):
        b.add_touching_pair()
    free = max(n_spheres - opt.chamber_spheres - 2 * opt.sphere_pairs, 0)
    n_near = int(round(free * opt.near_robot_fraction))
    for i in range(free):
        if not (i < n_near and b.add_sphere_near_robot()):
            b.add_sphere_anywhere()
    if opt.fibre_across_robot:
        b.add_fibre_across_robot()
    b.add_debris_touching_robots(opt.debris_touching_robots)
    b.add_debris(density)
    return Layout(robots=b.robots, spheres=b.spheres, debris=b.debris, stage_offset_um=offset)


__all__ = [
    "DEBRIS_LEVELS",
    "LayoutOptions",
    "blob_polygon",
    "debris_density_per_mm2",
    "default_stage_offset_um",
    "fibre_polygon",
    "random_layout",
    "working_area_for",
]
