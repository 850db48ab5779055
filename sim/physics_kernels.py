"""The physics step's arithmetic on a few robots and spheres, compiled (numba).

A step works on arrays of 3-8 robots and 0-30 free spheres; as numpy expressions each
stage was a dozen calls on tiny arrays, and their overhead was most of a step (about
1 ms, 200 steps a simulated second: a third of a lockstep run's CPU). These kernels do the
same operations in loops; the light is still sampled by :meth:`sim.optics.LightField.sample`
outside them, and everything random is drawn by the world's generator outside them, in
the order the world has always drawn it. Units: µm, s, rad; light intensity in [0, 1].
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _smoothstep(x: float, lo: float, hi: float) -> float:  # pragma: no cover - compiled
    t = min(max((x - lo) / (hi - lo), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@nb.njit(cache=True, nogil=True)
def robot_drive(
    light: np.ndarray,
    w_force: np.ndarray,
    w_torque: np.ndarray,
    w_lit: np.ndarray,
    theta: np.ndarray,
    force_scale: float,
    turn_scale: float,
    lit_lo: float,
    lit_hi: float,
    max_speed: float,
    max_turn: float,
    v_out: np.ndarray,
    omega_out: np.ndarray,
    lit_out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Target velocity ``v_out`` (n, 2) µm/s, turn rate ``omega_out`` (n,) rad/s and lit
    fraction ``lit_out`` (n,) of robots whose body quadrature points see ``light`` (n, k).

    The pull is the body-frame overlap gradient turned into the sample frame, scaled so a
    quarter-radius offset drives at ``max_speed`` (``force_scale``), faded in over the lit
    fraction ``lit_lo``..``lit_hi`` and capped at ``max_speed``; the turn likewise, capped
    at ``max_turn``."""
    n, k = light.shape
    for i in range(n):
        fu = 0.0
        fv = 0.0
        tq = 0.0
        lit = 0.0
        for j in range(k):
            val = float(light[i, j])
            fu += val * w_force[j, 0]
            fv += val * w_force[j, 1]
            tq += val * w_torque[j]
            lit += val * w_lit[j]
        lit_out[i] = lit
        gain = _smoothstep(lit, lit_lo, lit_hi)
        c = math.cos(theta[i])
        s = math.sin(theta[i])
        fx = (c * fu - s * fv) * (force_scale * gain)
        fy = (s * fu + c * fv) * (force_scale * gain)
        speed = math.hypot(fx, fy)
        cap = min(1.0, max_speed / max(speed, 1e-12))
        v_out[i, 0] = fx * cap
        v_out[i, 1] = fy * cap
        omega_out[i] = min(max(tq * turn_scale * gain, -max_turn), max_turn)


@nb.njit(cache=True, nogil=True)
def robot_pairs_in_contact(proposed: np.ndarray, current: np.ndarray, radius: float) -> np.ndarray:  # pragma: no cover
    """Pairs ``(i, j)``, i < j, of robots (discs of ``radius``) that would overlap at
    ``proposed`` while not moving apart from ``current``: an (p, 2) int array."""
    n = proposed.shape[0]
    out = np.empty((n * (n - 1) // 2, 2), np.int64)
    p = 0
    for i in range(n):
        for j in range(i + 1, n):
            d_new = math.hypot(proposed[i, 0] - proposed[j, 0], proposed[i, 1] - proposed[j, 1])
            d_old = math.hypot(current[i, 0] - current[j, 0], current[i, 1] - current[j, 1])
            if d_new < 2 * radius and d_new <= d_old + 1e-9:
                out[p, 0] = i
                out[p, 1] = j
                p += 1
    return out[:p]


@nb.njit(cache=True, nogil=True)
def free_sphere_velocity(
    xy: np.ndarray,
    rob_xy: np.ndarray,
    drift: np.ndarray,
    robot_radius: float,
    sphere_radius: float,
    attraction_range: float,
    attraction_speed: float,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Drift plus the pull towards nearby robots for free spheres at ``xy`` (m, 2):
    ``(velocity (m, 2) µm/s, near_robot (m,))``, ``near_robot`` True within a sphere's
    diameter of a robot's rim (there the robot's own field rules, not its sprite's light).
    The pull falls linearly from ``attraction_speed`` at the rim to 0 at
    ``attraction_range`` beyond it."""
    m = xy.shape[0]
    vel = np.empty((m, 2))
    near = np.zeros(m, np.bool_)
    reach = robot_radius + attraction_range
    for i in range(m):
        vx = drift[0]
        vy = drift[1]
        for r in range(rob_xy.shape[0]):
            dx = xy[i, 0] - rob_xy[r, 0]
            dy = xy[i, 1] - rob_xy[r, 1]
            dist = math.hypot(dx, dy)
            if dist <= reach:
                pull = min(max(1.0 - (dist - robot_radius) / attraction_range, 0.0), 1.0)
                d = max(dist, 1e-9)
                vx -= dx / d * (attraction_speed * pull)
                vy -= dy / d * (attraction_speed * pull)
            if dist < robot_radius + 2 * sphere_radius:
                near[i] = True
        vel[i, 0] = vx
        vel[i, 1] = vy
    return vel, near


@nb.njit(cache=True, nogil=True)
def sphere_robot_contacts(
    idx: np.ndarray,
    sph_xy: np.ndarray,
    sph_carrier: np.ndarray,
    sph_offset: np.ndarray,
    sph_under: np.ndarray,
    sph_caged: np.ndarray,
    rob_xy: np.ndarray,
    rob_theta: np.ndarray,
    outer_radius: float,
    chamber_radius: float,
    slot_half_width: float,
    sphere_radius: float,
    capacity: int,
) -> np.ndarray:  # pragma: no cover - compiled
    """Free spheres ``idx`` against every robot, in robot order: a sphere touching a
    robot, inside its chamber and not caged, is captured (while the chamber has room:
    ``sph_carrier`` and the body-frame ``sph_offset`` set); one touching the body outside
    the chamber and the slot is pushed out to the rim; a sphere slipped under a robot is
    let be until it is clear of it. Updates the arrays in place; returns the captures as
    (c, 2) ``(robot, sphere)`` rows in the order they happened."""
    a = sphere_radius
    caps = np.empty((idx.shape[0], 2), np.int64)
    nc = 0
    for k in range(rob_xy.shape[0]):
        px = rob_xy[k, 0]
        py = rob_xy[k, 1]
        c = math.cos(rob_theta[k])
        s = math.sin(rob_theta[k])
        load = 0
        for i in range(sph_carrier.shape[0]):
            if sph_carrier[i] == k:
                load += 1
        for t in range(idx.shape[0]):
            i = idx[t]
            if sph_carrier[i] >= 0:  # captured by an earlier robot of this step
                continue
            dx = sph_xy[i, 0] - px
            dy = sph_xy[i, 1] - py
            u = c * dx + s * dy
            v = -s * dx + c * dy
            r = math.hypot(u, v)
            under = sph_under[i] == k
            if under:
                if r > outer_radius + a:
                    sph_under[i] = -1
                continue
            if not r < outer_radius + a:
                continue
            in_chamber = r < chamber_radius - a
            in_opening = in_chamber or (u > 0 and abs(v) < slot_half_width - a)
            if in_chamber and not sph_caged[i] and load < capacity:
                sph_carrier[i] = k
                sph_offset[i, 0] = u
                sph_offset[i, 1] = v
                load += 1
                caps[nc, 0] = k
                caps[nc, 1] = i
                nc += 1
            elif not in_opening:
                scale = (outer_radius + a) / max(r, 1e-9)
                sph_xy[i, 0] = px + dx * scale
                sph_xy[i, 1] = py + dy * scale
    return caps[:nc]
