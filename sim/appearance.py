"""Seeded appearance model of the simulated brightfield camera: named families and
random draws over what real rigs vary in (the geometry of the objects stays fixed).

Every axis and where it comes from physically:

* ``body_gain`` — SU-8 body transmission relative to the substrate. A thin, in-focus body
  is slightly brighter (1.02–1.08, weak lensing); a thick body or a focus below the
  sample plane makes it darker (0.80–0.97): the absorption and scattering of a 20–50 µm
  SU-8 layer, and the sign change of the phase contrast through focus.
* ``chamber_gain`` — the semi-enclosed chamber (bare substrate inside a thick wall) acts
  as a weak lens on the condenser light: brighter than the substrate (1.00–1.30).
* ``edge_darkness`` — the refractive outline of the wall: dark in focus (positive), bright
  just above focus (negative: a Becke line), nearly absent when the index mismatch is
  small.
* ``light_contrast`` and ``glow_sigma_px`` / ``glow`` — the projected light seen by the
  camera: the seed paper records the illumination through the beamsplitter with an ND
  filter, so the lit patterns show as a brightening, spread by the scattering of the
  a-Si:H layer and defocus of the projector path into a glow round the patterns.
* ``vignetting``, ``tilt``, ``unevenness`` — Köhler illumination misalignment, condenser
  aperture, objective field curvature.
* ``psf_sigma_px`` — defocus of the objective (a 4× objective has ~50 µm depth of field;
  the stage or the sample tilts out of it): the blur of every edge.
* ``exposure`` (fraction of full scale at the clear substrate), ``read_noise_e``,
  ``gain_e_per_adu`` — shot and read noise at several exposures and cameras.
* ``bit_depth`` — 8-bit (USB cameras, video grabbers), 12-bit (most CMOS), 16-bit (sCMOS).
* ``pixel_scale`` — the true pixel size over the nominal one of the rig config (another
  objective, camera adapter or camera: ±15 %).
* ``sphere_core``, ``sphere_ring``, ``sphere_defocus_um`` — silica spheres are strong lenses
  in focus (bright core, dark ring) and fade to a weak grey ring out of focus.
* ``debris_absorption``, ``debris_edge`` — dust, cell debris and fibres range from faint
  (thin, transparent) to opaque; the mix of compact blobs and fibres is the layout's.

``FAMILIES`` names fixed parameter sets; :func:`random_appearance` draws every axis.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from oetdm.sim.params import WorldParams
from oetdm.sim.render import RenderParams


@dataclass(frozen=True)
class Appearance:
    """One rig's look (see the module docstring for each axis' physical source)."""

    name: str = "paper"
    # robot
    body_gain: float = 1.06
    chamber_gain: float = 1.22
    edge_darkness: float = 0.62
    inner_line_darkness: float = 0.22
    halo: float = 0.10
    # projected light
    light_contrast: float = 0.04
    glow: float = 0.0  # amplitude of the spread glow, relative to the background
    glow_sigma_px: float = 0.0
    # illumination
    vignetting: float = 0.18
    tilt: float = 0.04
    unevenness: float = 0.03
    # optics
    psf_sigma_px: float = 0.8
    # sensor
    exposure: float = 20000.0 / 65535.0
    read_noise_e: float = 1.6
    gain_e_per_adu: float = 0.46
    bit_depth: int = 16
    # geometry seen by the camera
    pixel_scale: float = 1.0
    # spheres
    sphere_core: float = 0.75
    sphere_ring: float = 0.7
    sphere_defocus_um: float = 0.0
    # debris
    debris_absorption: float = 0.55
    debris_edge: float = 0.3

    def __post_init__(self) -> None:
        if self.bit_depth not in (8, 10, 12, 14, 16):
            raise ValueError(f"bit_depth must be 8, 10, 12, 14 or 16, got {self.bit_depth}")
        if not 0.5 <= self.pixel_scale <= 2.0:
            raise ValueError(f"pixel_scale must be in [0.5, 2], got {self.pixel_scale}")
        if not 0.0 < self.exposure <= 1.0:
            raise ValueError(f"exposure must be in (0, 1], got {self.exposure}")

    def render_params(self, base: RenderParams | None = None) -> RenderParams:
        """The renderer's parameters for this look (``base`` for the rest)."""
        b = base or RenderParams()
        robot = replace(
            b.robot,
            body_gain=self.body_gain,
            chamber_gain=self.chamber_gain,
            edge_darkness=self.edge_darkness,
            inner_line_darkness=self.inner_line_darkness,
            halo=self.halo,
        )
        ring_sigma = float(np.hypot(b.sphere.ring_sigma_um, self.sphere_defocus_um))
        core_sigma = float(np.hypot(b.sphere.core_sigma_um, self.sphere_defocus_um))
        sphere = replace(
            b.sphere,
            core_gain=self.sphere_core,
            ring_darkness=self.sphere_ring,
            ring_sigma_um=ring_sigma,
            core_sigma_um=core_sigma,
        )
        debris = replace(b.debris, absorption=self.debris_absorption, edge_darkness=self.debris_edge)
        ill = replace(
            b.illumination,
            light_contrast=self.light_contrast,
            vignetting=self.vignetting,
            tilt=self.tilt,
            unevenness=self.unevenness,
            glow=self.glow,
            glow_sigma_px=self.glow_sigma_px,
        )
        cam = replace(
            b.camera,
            background_adu=self.exposure * 65535.0,
            read_noise_e=self.read_noise_e,
            gain_e_per_adu=self.gain_e_per_adu,
            bit_depth=self.bit_depth,
        )
        return replace(
            b, psf_sigma_px=self.psf_sigma_px, robot=robot, sphere=sphere, debris=debris, illumination=ill, camera=cam
        )

    def world_params(self, base: WorldParams | None = None) -> WorldParams:
        """World parameters with this look's true pixel size (nominal x ``pixel_scale``)."""
        b = base or WorldParams()
        return replace(b, pixel_size_um=b.pixel_size_um * self.pixel_scale)

    def to_dict(self) -> dict:
        return asdict(self)


PAPER = Appearance()

#: Named families (fixed parameter sets). ``paper`` is the renderer's default look.
FAMILIES: dict[str, Appearance] = {
    "paper": PAPER,
    # thick SU-8 / focus below the sample: darker body, still a brighter chamber
    "dark_body": replace(
        PAPER,
        name="dark_body",
        body_gain=0.86,
        chamber_gain=1.12,
        edge_darkness=0.45,
        inner_line_darkness=0.1,
        halo=0.04,
    ),
    # just above focus: body like the substrate, bright Becke-line outline
    "bright_outline": replace(
        PAPER,
        name="bright_outline",
        body_gain=0.99,
        chamber_gain=1.08,
        edge_darkness=-0.35,
        inner_line_darkness=-0.1,
        halo=-0.05,
        sphere_core=0.45,
        sphere_ring=0.45,
    ),
    # strong projector light through a weak ND filter, spread into a glow
    "glow": replace(
        PAPER, name="glow", light_contrast=0.35, glow=0.25, glow_sigma_px=25.0, body_gain=1.03, chamber_gain=1.15
    ),
    # out of focus, 12-bit camera
    "defocus_12bit": replace(
        PAPER,
        name="defocus_12bit",
        psf_sigma_px=2.4,
        bit_depth=12,
        edge_darkness=0.5,
        sphere_defocus_um=1.5,
        sphere_ring=0.5,
        sphere_core=0.4,
        exposure=0.55,
        gain_e_per_adu=1.0,
        read_noise_e=2.5,
    ),
    # USB camera: 8 bits, short exposure, strong vignetting, dark body
    "usb_8bit": replace(
        PAPER,
        name="usb_8bit",
        bit_depth=8,
        exposure=0.45,
        read_noise_e=6.0,
        gain_e_per_adu=0.3,
        vignetting=0.35,
        tilt=0.1,
        body_gain=0.93,
        chamber_gain=1.1,
        edge_darkness=0.55,
        sphere_core=0.5,
        debris_absorption=0.4,
    ),
    # a 10 % longer focal length / smaller camera pixels: objects 15 % larger in px
    "small_pixels": replace(
        PAPER,
        name="small_pixels",
        pixel_scale=0.87,
        body_gain=0.95,
        chamber_gain=1.18,
        edge_darkness=0.4,
        psf_sigma_px=1.2,
    ),
    # larger pixels, faint debris, weak sphere rings
    "large_pixels_faint": replace(
        PAPER,
        name="large_pixels_faint",
        pixel_scale=1.15,
        debris_absorption=0.25,
        debris_edge=0.15,
        sphere_ring=0.35,
        sphere_core=0.3,
        edge_darkness=0.35,
        body_gain=1.02,
        chamber_gain=1.1,
    ),
}

#: Families the detector's parameters may be tuned on; the others are held out.
TUNING_FAMILIES = ("paper", "dark_body", "glow", "defocus_12bit")
HELDOUT_FAMILIES = ("bright_outline", "usb_8bit", "small_pixels", "large_pixels_faint")


def random_appearance(rng: np.random.Generator, name: str = "random") -> Appearance:
    """Every axis drawn at random over its plausible range (seeded by ``rng``)."""
    u = rng.uniform
    return Appearance(
        name=name,
        body_gain=float(u(0.82, 1.08)),
        chamber_gain=float(u(1.05, 1.28)),
        edge_darkness=float(rng.choice([u(0.25, 0.7), u(-0.4, -0.15)], p=[0.75, 0.25])),
        inner_line_darkness=float(u(-0.1, 0.25)),
        halo=float(u(-0.05, 0.12)),
        light_contrast=float(u(0.0, 0.4)),
        glow=float(u(0.0, 0.25)),
        glow_sigma_px=float(u(5.0, 40.0)),
        vignetting=float(u(0.0, 0.4)),
        tilt=float(u(0.0, 0.12)),
        unevenness=float(u(0.0, 0.05)),
        psf_sigma_px=float(u(0.6, 2.6)),
        exposure=float(u(0.2, 0.8)),
        read_noise_e=float(u(1.0, 8.0)),
        gain_e_per_adu=float(u(0.3, 1.0)),
        bit_depth=int(rng.choice([8, 12, 16])),
        pixel_scale=float(u(0.85, 1.15)),
        sphere_core=float(u(0.25, 0.8)),
        sphere_ring=float(u(0.3, 0.8)),
        sphere_defocus_um=float(u(0.0, 1.5)),
        debris_absorption=float(u(0.2, 0.7)),
        debris_edge=float(u(0.1, 0.4)),
    )


def family(name: str) -> Appearance:
    """A named family; ``ValueError`` listing the names for an unknown one."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown appearance family {name!r}; known: {', '.join(FAMILIES)}") from None


__all__ = ["Appearance", "FAMILIES", "HELDOUT_FAMILIES", "TUNING_FAMILIES", "family", "random_appearance"]
