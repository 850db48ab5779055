"""``oetdm sim snapshot``: one rendered brightfield frame and its ground truth.

Writes ``DIR/frame_<seed>.tif`` (uint16, 2048×2048), ``DIR/truth_<seed>.json`` (camera
pixels, the detection schema of DESIGN §5 plus ids, debris kinds and camera geometry)
and, with ``--preview``, ``DIR/preview_<seed>.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import tifffile
from oetdm.pipeline.patterns import annulus_radii_um, draw_annulus, draw_robot_sprite
from oetdm.sim.layout import DEBRIS_LEVELS, LayoutOptions, debris_density_per_mm2, random_layout
from oetdm.sim.params import WorldParams
from oetdm.sim.render import Illumination, Renderer, RenderParams, preview_image
from oetdm.sim.world import World

LIGHT_CHOICES = ("none", "traps", "dots")


def _count(limit: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not 0 <= value <= limit:
            raise argparse.ArgumentTypeError(f"must be between 0 and {limit}, got {value}")
        return value

    return parse


def _debris_level(text: str) -> str:
    try:
        debris_density_per_mm2(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _contrast(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oetdm sim snapshot``."""
    parser.add_argument("--seed", type=int, default=0, help="world, layout and render seed")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--robots", type=_count(12), default=3, help="number of robots (0-12)")
    parser.add_argument("--spheres", type=_count(500), default=20, help="number of microspheres")
    parser.add_argument(
        "--debris", type=_debris_level, default="low", help=f"{'|'.join(DEBRIS_LEVELS)} or objects per mm²"
    )
    parser.add_argument(
        "--light",
        choices=LIGHT_CHOICES,
        default="traps",
        help="projected pattern: none, trap sprites under the robots (and "
        "annuli round the first spheres), or a calibration dot grid",
    )
    parser.add_argument(
        "--light-contrast",
        type=_contrast,
        default=None,
        help="brightening by full projected light, relative (default 0.04)",
    )
    parser.add_argument("--sphere-pairs", type=_count(20), default=0, help="touching sphere pairs")
    parser.add_argument("--chamber-spheres", type=_count(8), default=0, help="spheres in robot 0's chamber")
    parser.add_argument("--fibre-across-robot", action="store_true", help="lay a fibre across robot 0")
    parser.add_argument("--cut-robot", action="store_true", help="add a robot cut by the left image border")
    parser.add_argument("--debris-on-robots", type=_count(20), default=0, help="debris blobs touching robots' rims")
    parser.add_argument("--preview", action="store_true", help="also write a PNG preview")


def dot_grid(shape: tuple[int, int], pitch: int = 40, radius: int = 3) -> np.ndarray:
    """A calibration pattern (uint8, DMD pixels): dots on a grid, alternate rows offset."""
    img = np.zeros(shape, np.uint8)
    h, w = shape
    for row, y in enumerate(range(pitch // 2, h, pitch)):
        start = pitch // 2 + (pitch // 2 if row % 2 else 0)
        for x in range(start, w - radius, pitch):
            cv2.circle(img, (x, y), radius, 255, -1, lineType=cv2.LINE_8)
    return img


def trap_pattern(world: World, n_annuli: int = 4) -> np.ndarray:
    """Trap sprites under every robot and annuli round the first spheres (DMD pixels)."""
    img = np.zeros(world.params.optics.dmd_shape, np.uint8)
    shape = world.params.robot.shape
    for (x, y), th in zip(world.rob_xy, world.rob_theta):
        draw_robot_sprite(img, shape, float(x), float(y), float(th), world.sample_to_dmd)
    inner, outer = annulus_radii_um(world.params.sphere.radius_um)
    for x, y in world.sph_xy[:n_annuli]:
        draw_annulus(img, float(x), float(y), inner, outer, world.sample_to_dmd)
    return img


def build_world(args: argparse.Namespace, params: WorldParams) -> World:
    options = LayoutOptions(
        sphere_pairs=args.sphere_pairs,
        chamber_spheres=args.chamber_spheres,
        fibre_across_robot=args.fibre_across_robot,
        robot_cut_by_border=args.cut_robot,
        debris_touching_robots=args.debris_on_robots,
    )
    layout = random_layout(args.seed, args.robots, args.spheres, args.debris, params, options=options)
    world = World(layout, params, args.seed)
    if args.light == "traps":
        world.show(trap_pattern(world))
    elif args.light == "dots":
        world.show(dot_grid(params.optics.dmd_shape))
    return world


def run(args: argparse.Namespace) -> int:
    """Render and write one snapshot; 0 on success, 2 on a request that cannot be met."""
    params = WorldParams()
    try:
        world = build_world(args, params)
    except ValueError as exc:
        print(f"oetdm sim snapshot: error: {exc}", file=sys.stderr)
        return 2
    rp = RenderParams()
    if args.light_contrast is not None:
        rp = replace(rp, illumination=replace(Illumination(), light_contrast=args.light_contrast))
    frame, truth = Renderer(world, args.seed, rp).render_with_truth(world)
    truth["light"] = args.light
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"oetdm sim snapshot: error: cannot create {out}: {exc}", file=sys.stderr)
        return 2
    tif = out / f"frame_{args.seed}.tif"
    tifffile.imwrite(tif, frame)
    (out / f"truth_{args.seed}.json").write_text(json.dumps(truth, indent=1))
    written = [tif.name, f"truth_{args.seed}.json"]
    if args.preview:
        cv2.imwrite(str(out / f"preview_{args.seed}.png"), preview_image(frame))
        written.append(f"preview_{args.seed}.png")
    print(
        f"wrote {', '.join(written)} to {out}: {len(truth['robots'])} robots, "
        f"{len(truth['targets'])} spheres, {len(truth['debris'])} debris in view"
    )
    return 0
