"""Physical constants and model parameters of the simulated rig, with units and sources.

Sources are named per field: "paper" is the seed paper (Bendkowski et al., autonomous
object harvesting with OET-driven microrobots); "calibrated" means chosen so the model
reproduces a behaviour the paper reports; "assumed" is a plausible value with no
measurement behind it, to be replaced by rig data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from oetdm.pipeline.shapes import CogwheelShape

BOLTZMANN_J_K = 1.380649e-23


@dataclass(frozen=True)
class RobotPhysics:
    """How a cogwheel robot answers the light that traps it."""

    shape: CogwheelShape = field(default_factory=CogwheelShape)  # paper: 200 µm, 6 teeth
    max_speed_um_s: float = 1100.0  # paper: maximum translation speed
    lag_s: float = 0.03  # assumed: velocity relaxation time (drag + DEP build-up)
    edge_softness_um: float = 6.0  # assumed: width over which the DEP force acts at a light edge
    capture_lit_fraction: tuple[float, float] = (0.2, 0.45)  # calibrated: capture range ≈ 1 radius
    max_turn_rad_s: float = 2.0  # assumed: top rotation rate of a trapped robot
    turn_gain_rad_s_per_rad: float = 8.0  # assumed: rotation rate per radian of misalignment


@dataclass(frozen=True)
class SpherePhysics:
    """10 µm silica microspheres resting on the a-Si:H surface."""

    radius_um: float = 5.0  # paper: 10 µm diameter
    temperature_k: float = 295.0  # assumed: room temperature
    viscosity_pa_s: float = 0.95e-3  # water at 22 °C
    wall_mobility_factor: float = 0.4  # Goldman–Cox–Brenner: sphere resting on a wall
    drift_um_s: tuple[float, float] = (0.25, 0.1)  # paper: spheres "drift across the substrate"
    attraction_range_um: float = 60.0  # paper: spheres attracted to approaching robots
    attraction_speed_um_s: float = 4.0  # assumed: speed of that attraction at contact
    light_mobility_um2_s: float = 400.0  # assumed: negative-DEP speed per unit intensity gradient
    slip_rate_at_ref_per_s: float = 0.35  # calibrated: >= 500 µm/s loses spheres often
    slip_ref_speed_um_s: float = 500.0
    slip_exponent: float = 4.0  # calibrated: 65 µm/s reliable (paper)
    chamber_capacity: int = 8  # paper: Q = 8 microspheres per robot

    @property
    def diffusion_um2_s(self) -> float:
        """Stokes–Einstein diffusion coefficient near the wall, µm²/s."""
        r_m = self.radius_um * 1e-6
        d0 = BOLTZMANN_J_K * self.temperature_k / (6 * math.pi * self.viscosity_pa_s * r_m)
        return d0 * self.wall_mobility_factor * 1e12

    def slip_rate_per_s(self, speed_um_s: float) -> float:
        """Rate at which a carried sphere slips under its robot at a given speed, 1/s."""
        return self.slip_rate_at_ref_per_s * (speed_um_s / self.slip_ref_speed_um_s) ** self.slip_exponent


@dataclass(frozen=True)
class ProjectorOptics:
    """Ground truth of how the DMD image lands on the sample (unknown to the controller)."""

    dmd_shape: tuple[int, int] = (800, 1280)  # paper: ViewSonic LS800HD, 1280 x 800
    camera_px_per_dmd_px: float = 1.5  # assumed: DMD footprint inside the camera field
    rotation_rad_max: float = 0.01  # assumed: mounting rotation, seeded in ±this
    offset_px_max: float = 20.0  # assumed: centring error, camera px, seeded in ±this
    radial_k1_range: tuple[float, float] = (0.008, 0.02)  # assumed: barrel/pincushion, per (r/1024 px)^2
    radial_k2_max: float = 0.003
    blur_dmd_px: float = 1.0  # assumed: projector PSF sigma, DMD px
    falloff: float = 0.15  # paper: intensity varies across the working area; 15 % at the corners
    black_level: float = 0.02  # assumed: light from "off" mirrors


@dataclass(frozen=True)
class WorldParams:
    """Everything the simulated world needs, in one place."""

    device_size_um: tuple[float, float] = (10_000.0, 10_000.0)  # paper: 1 cm x 1 cm
    pixel_size_um: float = 1.61  # paper/DESIGN: 4x objective, 2048 px, 3.3 mm
    sensor_shape: tuple[int, int] = (2048, 2048)
    robot: RobotPhysics = field(default_factory=RobotPhysics)
    sphere: SpherePhysics = field(default_factory=SpherePhysics)
    optics: ProjectorOptics = field(default_factory=ProjectorOptics)
    brownian: bool = True
