"""The simulated world: robots and microspheres moved by the light the projector shows.

Physics, in short (parameters and sources in :mod:`sim.params`):

* The projector image (DMD pixels) lands on the sample through the ground-truth optics
  (:mod:`sim.optics`): blurred, with intensity fall-off, fixed to the camera, so it moves
  over the sample with the stage.
* A robot feels the overlap ``U = ∫ I(q) S(q)`` of the light ``I`` with its soft body
  ``S`` (the cogwheel outline, edges softened over ``edge_softness_um``). It is pulled
  along ``∂U/∂p`` and turned along ``∂U/∂θ``, so it seeks the pose where a sprite of its
  own shape covers it. The pull is scaled to reach ``max_speed_um_s`` and is switched off
  smoothly when less than ``capture_lit_fraction`` of the body is lit: a trap that jumps
  or runs away by more than about a radius loses its robot. Velocity follows the pull with
  a first-order lag (exact exponential update, so results converge as ``dt`` shrinks).
* Robots are stopped by contact with debris, each other and the device edge; each
  contact is recorded once when it starts.
* Spheres diffuse (Stokes–Einstein near a wall), drift, are pushed down light gradients
  (negative DEP: an annulus around a sphere cages it), and are drawn towards a nearby
  robot. A sphere that enters a robot's chamber through the slot rides with it (up to the
  chamber's capacity), slips under the robot at a rate that grows steeply with speed, and
  is let go when an annulus cages it. Robot bodies push spheres aside.

Everything random comes from one seeded generator: the same seed and the same sequence
of images and steps give the same world.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.scene import Debris, Robot, Scene, Target
from oetdm.pipeline.shapes import CogwheelShape
from oetdm.sim import physics_kernels as kernels
from oetdm.sim.optics import LightField, OpticalMapping, projector_gain
from oetdm.sim.params import WorldParams


@dataclass(frozen=True)
class DebrisShape:
    """An obstacle on the sample: a polygon in µm, its kind and optical density (0..1)."""

    polygon_um: np.ndarray
    kind: str = "blob"  # "blob" or "fibre"
    density: float = 0.6

    @property
    def centroid_um(self) -> tuple[float, float]:
        m = cv2.moments(self.polygon_um.astype(np.float32))
        if m["m00"] == 0:
            c = self.polygon_um.mean(axis=0)
            return float(c[0]), float(c[1])
        return m["m10"] / m["m00"], m["m01"] / m["m00"]

    @property
    def area_um2(self) -> float:
        return float(abs(cv2.contourArea(self.polygon_um.astype(np.float32))))


@dataclass(frozen=True)
class RobotState:
    """A robot's true state: centre µm, heading rad, velocity µm/s, turn rate rad/s."""

    id: int
    x_um: float
    y_um: float
    theta: float
    vx_um_s: float = 0.0
    vy_um_s: float = 0.0
    omega_rad_s: float = 0.0
    lit_fraction: float = 0.0


@dataclass(frozen=True)
class SphereState:
    """A microsphere's true state. ``carried_by`` is a robot id or -1."""

    id: int
    x_um: float
    y_um: float
    carried_by: int = -1
    caged: bool = False


@dataclass(frozen=True)
class WorldEvent:
    """Something that happened: ``kind`` in {"contact_debris", "contact_robot",
    "contact_edge", "captured", "slipped", "released"}."""

    t_s: float
    kind: str
    robot: int
    other: int = -1
    x_um: float = 0.0
    y_um: float = 0.0


@dataclass
class Layout:
    """Initial positions: robots ``(x, y, theta)`` µm/rad, spheres ``(x, y)`` µm, debris."""

    robots: list[tuple[float, float, float]] = field(default_factory=list)
    spheres: list[tuple[float, float]] = field(default_factory=list)
    debris: list[DebrisShape] = field(default_factory=list)
    stage_offset_um: tuple[float, float] = (0.0, 0.0)


class _BodyQuadrature:
    """Fixed quadrature points in a robot's frame with the force and torque weights of
    its soft body: ``F_body = w_force.T @ I``, ``torque = w_torque @ I``."""

    def __init__(self, shape: CogwheelShape, softness_um: float):
        w = softness_um
        r_in = max(shape.chamber_radius - 3 * w, 0.0)
        r_out = shape.outer_radius + 3 * w
        coarse = np.arange(2.5, r_in, 8.0)
        fine = np.arange(r_in, r_out, 2.5)
        radii = np.concatenate([coarse, fine])
        edges = np.concatenate([[0.0], (radii[1:] + radii[:-1]) / 2, [r_out]])
        dr = np.diff(edges)
        n_phi = 144
        phi = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
        rr, pp = np.meshgrid(radii, phi, indexing="ij")
        da = (rr * dr[:, None] * (2 * math.pi / n_phi)).ravel()
        u = (rr * np.cos(pp)).ravel()
        v = (rr * np.sin(pp)).ravel()
        self.points = np.stack([u, v], axis=1)
        self.shape = shape
        self.softness = w
        s = self.body(u, v)
        h = 0.25
        su = (self.body(u + h, v) - self.body(u - h, v)) / (2 * h)
        sv = (self.body(u, v + h) - self.body(u, v - h)) / (2 * h)
        # Overlap U(p, θ) = Σ I(q_k) S(q_k) dA; moving the robot by dp moves its body, so
        # ∂U/∂p = Σ I (-∇S) dA in the body frame; ∂U/∂θ = Σ I (S_u v - S_v u) dA.
        self.w_force = np.stack([-su * da, -sv * da], axis=1)
        self.w_torque = (su * v - sv * u) * da
        self.w_lit = s * da / float(np.sum(s * da))

    def body(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Soft indicator of the filled outline (slot cut in), in [0, 1]."""
        sh = self.shape
        w = self.softness
        r = np.hypot(u, v)
        phi = np.arctan2(v, u)
        pitch = 2 * math.pi / sh.teeth
        rel = np.abs(np.mod(phi, pitch) - pitch / 2)  # angle from the nearest tooth centre
        half = sh.tooth_fraction * pitch / 2
        tooth = _sigmoid((half - rel) * sh.outer_radius / w)
        rim = sh.root_radius + (sh.outer_radius - sh.root_radius) * tooth
        inside = _sigmoid((rim - r) / w)
        x_in = math.sqrt(sh.chamber_radius**2 - sh.slot_half_width**2)
        slot = _sigmoid((sh.slot_half_width - np.abs(v)) / w) * _sigmoid((u - x_in) / w)
        return inside * (1 - slot)


@intrinsic
def _fma(typingctx, a, b, c):  # pragma: no cover - compiled
    """``a * b + c`` rounded once (LLVM's ``fma``), float64."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


@nb.njit(cache=True, nogil=True)
def _affine_points(points: np.ndarray, lin: np.ndarray, shift: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """``out[i, j] = float32(lin[i] @ points[j] + shift[i])`` for points (k, 2) and maps
    ``lin`` (n, 2, 2), ``shift`` (n, 2). The product is rounded as the BLAS ``matmul``
    it replaces rounds it (``fma(p1, m1, p0 * m0)``: bit for bit the same here), without
    its (n, k, 2) float64 temporaries."""
    for i in range(lin.shape[0]):
        for j in range(points.shape[0]):
            p0, p1 = points[j, 0], points[j, 1]
            for c in range(2):
                # an intrinsic takes the typing context first: compiled, it is called with three
                out[i, j, c] = _fma(p1, lin[i, c, 1], p0 * lin[i, c, 0]) + shift[i, c]  # type: ignore[call-arg]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.tanh(0.5 * np.asarray(x)))


def _cage_ring() -> np.ndarray:
    """Where :meth:`World._caged` looks for a ring of light round a sphere: 12 points on
    each of three circles (µm from its centre)."""
    ang = np.arange(12) * (2 * math.pi / 12)
    return np.concatenate([rad * np.stack([np.cos(ang), np.sin(ang)], 1) for rad in (9.0, 12.0, 15.0)])


_CAGE_RING = _cage_ring()
#: Half the step (µm) of the central differences of the light round a free sphere
_GRADIENT_STEP_UM = 1.0
#: Where a physics step looks up the light round each sphere (µm from its centre): the
#: cage ring, then ±x and ±y by :data:`_GRADIENT_STEP_UM`
_SPHERE_PROBES = np.concatenate([_CAGE_RING, _GRADIENT_STEP_UM * np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]])])


def _ring_of_light(light: np.ndarray) -> np.ndarray:
    """Caged, from the light (m, 37) at each sphere's centre and on its :data:`_CAGE_RING`:
    a dark centre with at least 10 of the 12 directions lit on some circle."""
    lum = light[:, 1:].reshape(len(light), 3, 12).max(axis=1)
    return (light[:, 0] < 0.3) & (np.sum(lum > 0.5, axis=1) >= 10)


class World:
    """The simulated rig's sample, stage and light.

    Drive it with :meth:`show` (the projector image, DMD pixels) and :meth:`step`;
    read it with :attr:`robots`, :attr:`spheres`, :attr:`debris`, :meth:`truth`.
    """

    def __init__(self, layout: Layout, params: WorldParams | None = None, seed: int = 0):
        self.params = params or WorldParams()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        optics_rng = np.random.default_rng([seed, 1])
        self.optics = OpticalMapping.random(self.params.optics, self.params.sensor_shape, optics_rng)
        self._gain = projector_gain(self.params.optics)
        self._light = LightField(np.zeros(self.params.optics.dmd_shape, np.uint8), self.params.optics, self._gain)
        self._last_shown: tuple[np.ndarray, LightField] | None = None  # (image, its light)
        self._pending_light: deque[tuple[float, LightField]] = deque()  # (world time s, light) still to come
        #: where :meth:`show` reads the world time an image is shown at (s); set while a
        #: :class:`sim.clock.RealTimeWorld` runs the world, None when the caller steps it
        self.time_source: Callable[[], float] | None = None
        #: brings the world up to :attr:`time_source`'s now (a camera calls it before it
        #: looks); set with it
        self.catch_up: Callable[[], None] | None = None
        self.t_s = 0.0
        self.stage_offset_um = (float(layout.stage_offset_um[0]), float(layout.stage_offset_um[1]))
        self._quad = _BodyQuadrature(self.params.robot.shape, self.params.robot.edge_softness_um)
        _affine_points(self._quad.points[:1], np.eye(2)[None], np.zeros((1, 2)), np.empty((1, 1, 2), np.float32))
        self._force_scale, self._turn_scale = self._reference_gains()

        n = len(layout.robots)
        self.rob_xy = np.array([r[:2] for r in layout.robots], float).reshape(n, 2)
        self.rob_theta = np.array([r[2] for r in layout.robots], float).reshape(n)
        self.rob_v = np.zeros((n, 2))
        self.rob_omega = np.zeros(n)
        self.rob_lit = np.zeros(n)
        m = len(layout.spheres)
        self.sph_xy = np.array(layout.spheres, float).reshape(m, 2)
        self.sph_carrier = np.full(m, -1, int)
        self.sph_offset = np.zeros((m, 2))  # body-frame offset while carried
        self.sph_under = np.full(m, -1, int)  # robot a slipped sphere is under
        self.sph_caged = np.zeros(m, bool)

        self.debris = list(layout.debris)
        self._debris_centre = np.array([d.polygon_um.mean(axis=0) for d in self.debris]).reshape(-1, 2)
        self._debris_reach = np.array(
            [np.max(np.hypot(*(d.polygon_um - d.polygon_um.mean(axis=0)).T)) for d in self.debris]
        ).reshape(-1)
        self._debris_poly = [d.polygon_um.astype(np.float32).reshape(-1, 1, 2) for d in self.debris]
        self.events: list[WorldEvent] = []
        self._in_contact: set[tuple[str, int, int]] = set()
        self._check_layout()

    # ------------------------------------------------------------------ set-up
    def _check_layout(self) -> None:
        r = self.params.robot.shape.outer_radius
        w, h = self.params.device_size_um
        for i, (x, y) in enumerate(self.rob_xy):
            if not (r <= x <= w - r and r <= y <= h - r):
                raise ValueError(f"robot {i} at ({x:.0f}, {y:.0f}) µm is not inside the device")
        if len(self.rob_xy) > 1:
            d = np.hypot(*(self.rob_xy[:, None] - self.rob_xy[None]).transpose(2, 0, 1))
            np.fill_diagonal(d, np.inf)
            if d.min() < 2 * r:
                i, j = (int(v) for v in np.unravel_index(np.argmin(d), d.shape))
                raise ValueError(f"robots {i} and {j} overlap at the start")

    def _reference_gains(self) -> tuple[float, float]:
        """Scale the pull so a full-intensity sprite of the robot's own shape, offset by a
        quarter radius, drives it at the maximum speed; and the turn so a 0.1 rad
        misalignment turns it at ``turn_gain * 0.1``."""
        q = self._quad
        u, v = q.points[:, 0], q.points[:, 1]
        d = 0.25 * self.params.robot.shape.outer_radius
        f = q.w_force.T @ q.body(u - d, v)
        a = 0.1
        c, s = math.cos(a), math.sin(a)
        t = q.w_torque @ q.body(c * u + s * v, -s * u + c * v)
        rp = self.params.robot
        return rp.max_speed_um_s / float(np.hypot(*f)), rp.turn_gain_rad_s_per_rad * a / abs(float(t))

    # ------------------------------------------------------------- properties
    @property
    def camera(self) -> CameraModel:
        return CameraModel(self.params.pixel_size_um, self.stage_offset_um, self.params.sensor_shape)

    @property
    def light(self) -> LightField:
        """The light shown last (DMD coordinates): what a camera sees now. The physics may
        still be stepping through the time before it took effect (:meth:`show`)."""
        try:
            return self._pending_light[-1][1]
        except IndexError:  # none pending (or the physics took the last one just now)
            return self._light

    def frozen(self) -> World:
        """The world as it is now, for reading outside its lock (a camera renders from
        this): the moving parts copied, the rest (parameters, optics, debris shapes, the
        light fields, which are never changed in place) shared. Not to be stepped."""
        view = copy.copy(self)
        view.rob_xy = self.rob_xy.copy()
        view.rob_theta = self.rob_theta.copy()
        view.sph_xy = self.sph_xy.copy()
        view.debris = list(self.debris)
        view._light = self.light
        view._pending_light = deque()
        view.events = []
        return view

    def settle_light(self) -> None:
        """Put the light shown last in force now (a time source is going away)."""
        while self._pending_light:
            self._light = self._pending_light.popleft()[1]

    @property
    def robots(self) -> tuple[RobotState, ...]:
        return tuple(
            RobotState(i, float(x), float(y), float(t), float(v[0]), float(v[1]), float(w), float(lit))
            for i, ((x, y), t, v, w, lit) in enumerate(
                zip(self.rob_xy, self.rob_theta, self.rob_v, self.rob_omega, self.rob_lit)
            )
        )

    @property
    def spheres(self) -> tuple[SphereState, ...]:
        return tuple(
            SphereState(i, float(p[0]), float(p[1]), int(c), bool(g))
            for i, (p, c, g) in enumerate(zip(self.sph_xy, self.sph_carrier, self.sph_caged))
        )

    def working_area_um(self, margin_px: float = 0.0) -> tuple[float, float, float, float]:
        """Sample rectangle ``(x0, y0, x1, y1)`` that the DMD reaches and the camera sees,
        at the current stage position (inner bound of the distorted footprint)."""
        dh, dw = self.params.optics.dmd_shape
        edge = np.concatenate(
            [
                np.stack([np.linspace(0, dw - 1, 64), np.zeros(64)], 1),
                np.stack([np.linspace(0, dw - 1, 64), np.full(64, dh - 1)], 1),
                np.stack([np.zeros(64), np.linspace(0, dh - 1, 64)], 1),
                np.stack([np.full(64, dw - 1), np.linspace(0, dh - 1, 64)], 1),
            ]
        )
        cam = self.optics.dmd_to_camera(edge)
        top, bottom, left, right = np.split(cam, 4)
        ch, cw = self.params.sensor_shape
        x0 = max(left[:, 0].max(), 0) + margin_px
        x1 = min(right[:, 0].min(), cw - 1) - margin_px
        y0 = max(top[:, 1].max(), 0) + margin_px
        y1 = min(bottom[:, 1].min(), ch - 1) - margin_px
        a = self.camera.camera_to_sample(np.array([x0, y0]))
        b = self.camera.camera_to_sample(np.array([x1, y1]))
        return (float(a[0]), float(a[1]), float(b[0]), float(b[1]))

    # ----------------------------------------------------------------- inputs
    def show(self, image: np.ndarray, at_s: float | None = None) -> None:
        """Project an image (DMD pixels: uint8, bool, or float in [0, 1]) from world time
        ``at_s`` (s; by default :attr:`time_source`'s now, or at once when there is none).

        An image shown ahead of the world's time acts from ``at_s`` on, at the first step
        that starts there: a world stepped in chunks (a busy machine) still sees every image
        for the time it was up, as a sample sees each frame of a projector. With a time
        source set this may be called from any thread without the world's lock."""
        light = self._light_for(image)
        if at_s is None and self.time_source is not None:
            at_s = self.time_source()
        if at_s is None or (at_s <= self.t_s and not self._pending_light):
            self._light = light
        else:
            self._pending_light.append((float(at_s), light))

    def _light_for(self, image: np.ndarray) -> LightField:
        """The light of an image: the last image's light again when the image is the same
        (a pattern held still is handed over again every tick; light fields are never
        changed in place, so one may stand for both)."""
        img = np.asarray(image)
        last = self._last_shown
        if last is not None and last[0].dtype == img.dtype and np.array_equal(last[0], img):
            return last[1]
        light = LightField(img, self.params.optics, self._gain)
        self._last_shown = (img.copy(), light)
        return light

    def set_stage_offset_um(self, xy: tuple[float, float]) -> None:
        """Place the stage so camera pixel (0, 0) sees sample point ``xy`` (µm)."""
        self.stage_offset_um = (float(xy[0]), float(xy[1]))

    def sample_to_dmd(self, xy_um: np.ndarray) -> np.ndarray:
        """Ground truth: where on the DMD a sample point's light comes from."""
        return self.optics.camera_to_dmd_fast(self.camera.sample_to_camera(xy_um))

    def light_at(self, xy_um: np.ndarray) -> np.ndarray:
        """Light intensity (0..1) at sample points (..., 2)."""
        return self._light.sample(self.sample_to_dmd(np.asarray(xy_um, float)))

    # ------------------------------------------------------------------ steps
    def advance(self, duration_s: float, dt_s: float = 0.005) -> None:
        """Step for ``duration_s`` seconds with steps of at most ``dt_s``; a step also ends
        where a pending image's time falls, so each image acts from its own time however
        long the steps (a busy machine's catch-up takes long ones)."""
        end = self.t_s + duration_s
        while end - self.t_s > 1e-9:
            left = end - self.t_s
            n = max(1, int(math.ceil(left / dt_s - 1e-9)))
            step = left / n
            if self._pending_light:
                nxt = self._pending_light[0][0] - self.t_s
                if 1e-9 < nxt < step:
                    step = nxt
            self.step(step)

    def step(self, dt_s: float) -> None:
        """Advance the world by ``dt_s`` seconds under the current light."""
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        pending = self._pending_light
        while pending and pending[0][0] <= self.t_s + 1e-9:
            self._light = pending.popleft()[1]
        old_xy = self.rob_xy.copy()
        self._step_robots(dt_s)
        self._step_spheres(dt_s, old_xy)
        self.t_s += dt_s

    def _robot_drive(self) -> tuple[np.ndarray, np.ndarray]:
        """Target velocity (n, 2) µm/s and turn rate (n,) rad/s from the light
        (:func:`sim.physics_kernels.robot_drive`)."""
        n = len(self.rob_xy)
        if n == 0 or self._light.is_dark:
            self.rob_lit[:] = 0.0
            return np.zeros((n, 2)), np.zeros(n)
        rp = self.params.robot
        q = self._quad
        c, s = np.cos(self.rob_theta), np.sin(self.rob_theta)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)
        light = self._light.sample(self._body_points_on_dmd(rot))  # (n, k)
        v, omega = np.empty((n, 2)), np.empty(n)
        lo, hi = rp.capture_lit_fraction
        kernels.robot_drive(
            light, q.w_force, q.w_torque, q.w_lit, self.rob_theta, self._force_scale, self._turn_scale,
            lo, hi, rp.max_speed_um_s, rp.max_turn_rad_s, v, omega, self.rob_lit,
        )  # fmt: skip
        return v, omega

    def _body_points_on_dmd(self, rot: np.ndarray) -> np.ndarray:
        """The DMD positions (n, k, 2; float32, as the light is sampled) of every robot's
        quadrature points (:func:`_affine_points`). Over one robot
        (a few hundred µm) the sample-to-DMD map is its first-order expansion at the robot's
        centre (the optics' distortion bends it by under 0.1 DMD px there); mapping ~6000
        points per robot exactly took three quarters of the physics step, and a physics
        thread that cannot keep real time starves every other thread of the rig."""
        h = 0.5 * self.params.robot.shape.outer_radius
        centres = self.rob_xy
        probes = np.concatenate(
            [centres, centres + (h, 0.0), centres - (h, 0.0), centres + (0.0, h), centres - (0.0, h)]
        )
        d = self.sample_to_dmd(probes).reshape(5, len(centres), 2)
        jac = np.stack([(d[1] - d[2]) / (2 * h), (d[3] - d[4]) / (2 * h)], axis=-1)  # (n, 2, 2)
        body_to_dmd = jac @ rot  # robot frame µm -> DMD px
        out = np.empty((len(centres), len(self._quad.points), 2), np.float32)
        _affine_points(self._quad.points, body_to_dmd, d[0], out)
        return out

    def _step_robots(self, dt: float) -> None:
        if len(self.rob_xy) == 0:
            return
        v_target, w_target = self._robot_drive()
        tau = self.params.robot.lag_s
        k = 1 - math.exp(-dt / tau)
        # Exact first-order lag for a target held over the step: v(t) = v* + (v0 - v*) e^(-t/τ),
        # so the step's displacement is v* dt + (v0 - v*) τ k.
        dxy = v_target * dt + (self.rob_v - v_target) * tau * k
        dtheta = w_target * dt + (self.rob_omega - w_target) * tau * k
        self.rob_v += (v_target - self.rob_v) * k
        self.rob_omega += (w_target - self.rob_omega) * k
        proposed = self.rob_xy + dxy
        blocked = self._contacts(proposed)
        proposed[blocked] = self.rob_xy[blocked]
        self.rob_v[blocked] = 0.0
        self.rob_xy = proposed
        self.rob_theta = np.mod(self.rob_theta + dtheta + math.pi, 2 * math.pi) - math.pi

    def _contacts(self, proposed: np.ndarray) -> np.ndarray:
        """Which robots may not move to ``proposed``; records contacts as they start."""
        r = self.params.robot.shape.outer_radius
        n = len(proposed)
        blocked = np.zeros(n, bool)
        now: set[tuple[str, int, int]] = set()
        w, h = self.params.device_size_um
        near_debris = np.zeros((n, 0), bool)
        if len(self._debris_centre):  # (n, m): which debris could be within a radius
            gap = proposed[:, None, :] - self._debris_centre[None]
            near_debris = np.hypot(gap[..., 0], gap[..., 1]) < r + self._debris_reach + 1.0
        for i, (x, y) in enumerate(proposed.tolist()):
            if not (r <= x <= w - r and r <= y <= h - r):
                blocked[i] = True
                now.add(("contact_edge", i, -1))
            if near_debris.shape[1]:
                for j in np.flatnonzero(near_debris[i]).tolist():
                    dist = cv2.pointPolygonTest(self._debris_poly[j], (float(x), float(y)), True)
                    if dist > -r:  # inside (positive) or closer than a radius
                        blocked[i] = True
                        now.add(("contact_debris", i, int(j)))
        for i, j in kernels.robot_pairs_in_contact(proposed, self.rob_xy, r).tolist():
            blocked[i] = blocked[j] = True
            now.add(("contact_robot", i, j))
        for kind, i, j in sorted(now - self._in_contact):
            x, y = proposed[i]
            self.events.append(WorldEvent(self.t_s, kind, i, j, float(x), float(y)))
        self._in_contact = now
        return blocked

    def _step_spheres(self, dt: float, old_rob_xy: np.ndarray) -> None:
        m = len(self.sph_xy)
        if m == 0:
            return
        sp = self.params.sphere
        shape = self.params.robot.shape
        carried = self.sph_carrier >= 0
        # The light round every sphere in one look-up: the cage ring (:meth:`_caged`) and
        # the four gradient probes (free spheres do not move before they are used).
        h = _GRADIENT_STEP_UM
        light = self.light_at(
            np.concatenate([self.sph_xy[:, None, :], self.sph_xy[:, None, :] + _SPHERE_PROBES], axis=1)
        )
        ring = 1 + len(_CAGE_RING)
        self.sph_caged = np.zeros(m, bool) if self._light.is_dark else _ring_of_light(light[:, :ring])
        lum = light[:, ring:]

        # Carried spheres ride with their robot, slip under it, or are let go by a cage.
        for i in np.flatnonzero(carried).tolist():
            k = int(self.sph_carrier[i])
            speed = math.hypot(*(self.rob_xy[k] - old_rob_xy[k])) / dt
            if self.sph_caged[i]:
                self._release(i, "released")
            elif self.rng.random() < 1 - math.exp(-sp.slip_rate_per_s(speed) * dt):
                self._release(i, "slipped")
                self.sph_under[i] = k
            else:
                c, s = math.cos(self.rob_theta[k]), math.sin(self.rob_theta[k])
                u, v = self.sph_offset[i]
                self.sph_xy[i] = self.rob_xy[k] + (c * u - s * v, s * u + c * v)

        free = self.sph_carrier < 0
        if not free.any():
            return
        idx = np.flatnonzero(free)
        xy = self.sph_xy[idx]
        vel, near_robot = kernels.free_sphere_velocity(
            xy, self.rob_xy.reshape(-1, 2), np.asarray(sp.drift_um_s, float), shape.outer_radius, sp.radius_um,
            sp.attraction_range_um, sp.attraction_speed_um_s,
        )  # fmt: skip
        # Negative DEP: pushed down the light gradient. Next to a robot its own field rules and
        # its sprite's light is ignored, unless an annulus cages the sphere.
        near_robot &= ~self.sph_caged[idx]
        g = lum[idx]
        grad = np.stack([(g[:, 0] - g[:, 1]) / (2 * h), (g[:, 2] - g[:, 3]) / (2 * h)], 1)
        vel -= sp.light_mobility_um2_s * grad * (~near_robot)[:, None]
        step = vel * dt
        if self.params.brownian:
            step += self.rng.normal(0.0, math.sqrt(2 * sp.diffusion_um2_s * dt), xy.shape)
        self.sph_xy[idx] = xy + step
        self._sphere_robot_contacts(idx)

    def _sphere_robot_contacts(self, idx: np.ndarray) -> None:
        """Spheres in a chamber are captured; spheres in a body are pushed out
        (:func:`sim.physics_kernels.sphere_robot_contacts`)."""
        if len(self.rob_xy) == 0:
            return
        sp = self.params.sphere
        shape = self.params.robot.shape
        captures = kernels.sphere_robot_contacts(
            idx, self.sph_xy, self.sph_carrier, self.sph_offset, self.sph_under, self.sph_caged, self.rob_xy,
            self.rob_theta, shape.outer_radius, shape.chamber_radius, shape.slot_half_width, sp.radius_um,
            sp.chamber_capacity,
        )  # fmt: skip
        for k, i in captures.tolist():
            self.events.append(WorldEvent(self.t_s, "captured", k, i, *map(float, self.sph_xy[i])))

    def _release(self, i: int | np.integer, kind: str) -> None:
        k = int(self.sph_carrier[i])
        self.sph_carrier[i] = -1
        self.events.append(WorldEvent(self.t_s, kind, k, int(i), *map(float, self.sph_xy[i])))

    def _caged(self, xy: np.ndarray) -> np.ndarray:
        """True for spheres sitting in a dark spot ringed by light (an annulus trap)."""
        if len(xy) == 0 or self._light.is_dark:
            return np.zeros(len(xy), bool)
        # the centres and their rings in one look-up (each point's value is its own)
        pts = np.concatenate([xy[:, None, :], xy[:, None, :] + _CAGE_RING[None]], axis=1)
        return _ring_of_light(self.light_at(pts))

    # ---------------------------------------------------------------- outputs
    def truth(self, frame: str = "camera") -> Scene:
        """Ground truth as a scene (camera pixels by default, or the sample frame).

        In the camera frame only what the camera sees is included; robots partly outside
        are marked ``cut_by_border``.
        """
        r = self.params.robot.shape.outer_radius
        robots = [
            Robot(float(x), float(y), r, float(t), id=i)
            for i, ((x, y), t) in enumerate(zip(self.rob_xy, self.rob_theta))
        ]
        targets = [
            Target(float(x), float(y), self.params.sphere.radius_um, id=i) for i, (x, y) in enumerate(self.sph_xy)
        ]
        debris = []
        for i, d in enumerate(self.debris):
            x0, y0 = d.polygon_um.min(axis=0)
            x1, y1 = d.polygon_um.max(axis=0)
            cx, cy = d.centroid_um
            debris.append(Debris(cx, cy, d.area_um2, (float(x0), float(y0), float(x1), float(y1)), id=i))
        scene = Scene(tuple(robots), tuple(targets), tuple(debris), frame="sample", time_s=self.t_s)
        if frame == "sample":
            return scene
        cam = self.camera
        scene = cam.scene_to_camera(scene)
        h, w = self.params.sensor_shape
        rp = r / cam.pixel_size_um

        def inside(x: float, y: float, m: float) -> bool:
            return -m <= x <= w - 1 + m and -m <= y <= h - 1 + m

        seen_robots = tuple(
            Robot(b.x, b.y, b.radius, b.theta, b.id, cut_by_border=not inside(b.x, b.y, -rp))
            for b in scene.robots
            if inside(b.x, b.y, rp)
        )
        seen_targets = tuple(t for t in scene.targets if inside(t.x, t.y, -t.radius))
        seen_debris = tuple(
            d for d in scene.debris if d.bbox[2] >= 0 and d.bbox[3] >= 0 and d.bbox[0] <= w - 1 and d.bbox[1] <= h - 1
        )
        return scene.with_(robots=seen_robots, targets=seen_targets, debris=seen_debris)


_physics_compiled = False


def compile_physics() -> None:
    """Compile the physics step's numba kernels (or load them from numba's cache) by
    stepping a throwaway world once: two robots side by side, a sphere beside them, light on
    one robot. Once per process; later calls return at once. A world stepped in real time
    calls this before its clock starts (:meth:`sim.clock.RealTimeWorld.start`): compiling
    inside the first step took seconds that the world then dropped as lost time."""
    global _physics_compiled
    if _physics_compiled:
        return
    world = World(Layout(robots=[(2000.0, 2000.0, 0.0), (2205.0, 2000.0, 0.0)], spheres=[(2000.0, 2120.0)]), seed=0)
    image = np.zeros(world.params.optics.dmd_shape, np.uint8)
    image[380:420, 620:660] = 255
    world.show(image)
    world.advance(0.02)
    _physics_compiled = True
