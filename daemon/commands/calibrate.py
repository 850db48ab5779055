"""``oetdm calibrate --sim [--seed S] [--out calib.json]``: camera <-> DMD calibration.

With ``--sim`` the simulated rig (world with its ground-truth, distorted optics, and the
brightfield renderer) shows the dot sequence and returns frames; the fit's residuals and
the error against the world's ground truth are printed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="camera <-> projector calibration (dot sequence)")
    p.add_argument("--sim", action="store_true", help="calibrate the simulated rig")
    p.add_argument("--seed", type=int, default=0, help="simulated world and render seed")
    p.add_argument("--debris", default="low", help="debris level of the simulated sample")
    p.add_argument("--out", type=Path, default=None, help="write the calibration JSON here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def simulated_rig(seed: int, debris: str = "low"):
    """``(world, renderer)`` of a simulated rig with robots, spheres and debris."""
    from oetdm.sim.layout import random_layout
    from oetdm.sim.render import Renderer
    from oetdm.sim.world import World

    layout = random_layout(seed, n_robots=3, n_spheres=20, debris=debris)
    world = World(layout, seed=seed)
    return world, Renderer(world, seed)


def run(args: argparse.Namespace) -> int:
    from oetdm.daemon.cli import CommandError
    from oetdm.pipeline.calibration import ground_truth_error, run_calibration

    if not args.sim:
        raise CommandError(
            "only --sim is available from the command line; the service "
            "calibrates its devices through pipeline.calibration.run_calibration"
        )
    try:
        world, renderer = simulated_rig(args.seed, args.debris)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    dmd_shape = tuple(world.params.optics.dmd_shape)
    try:
        cal = run_calibration(world.show, lambda: renderer.render(world), dmd_shape)
    except ValueError as exc:
        raise CommandError(f"calibration failed: {exc}") from None
    gt_rms, gt_max = ground_truth_error(
        cal, world.optics.dmd_to_camera, dmd_shape, camera_shape=tuple(world.params.sensor_shape)
    )
    cal.extras["ground_truth_rms_dmd_px"] = gt_rms
    cal.extras["ground_truth_max_dmd_px"] = gt_max
    if args.out is not None:
        try:
            cal.save(args.out)
        except OSError as exc:
            raise CommandError(f"cannot write {args.out}: {exc}") from None
    summary = {
        "ok": gt_rms <= 0.5,
        "seed": args.seed,
        "dots": cal.n_dots,
        "rejected": cal.n_rejected,
        "fit_rms_dmd_px": cal.rms_px,
        "fit_max_dmd_px": cal.max_px,
        "holdout_rms_dmd_px": cal.holdout_rms_px,
        "holdout_max_dmd_px": cal.holdout_max_px,
        "truth_rms_dmd_px": gt_rms,
        "truth_max_dmd_px": gt_max,
        "fit_seconds": cal.fit_seconds,
        "procedure_seconds": cal.extras.get("procedure_seconds"),
        "out": str(args.out) if args.out else None,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"calibration (sim seed {args.seed}): {cal.n_dots} dots fitted, {cal.n_rejected} rejected, "
            f"{cal.extras.get('n_holdout', 0)} held out"
        )
        print(f"  fit residual      rms {cal.rms_px:.3f}  max {cal.max_px:.3f} DMD px")
        print(f"  held-out residual rms {cal.holdout_rms_px:.3f}  max {cal.holdout_max_px:.3f} DMD px")
        print(f"  vs ground truth   rms {gt_rms:.3f}  max {gt_max:.3f} DMD px (dense grid)")
        print(
            f"  fit {cal.fit_seconds * 1e3:.1f} ms, procedure {summary['procedure_seconds']:.1f} s"
            + (f"; wrote {args.out}" if args.out else "")
        )
    return 0 if summary["ok"] else 1
