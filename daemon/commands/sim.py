"""``oetdm sim ...``: the simulated rig from the command line."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("sim", help="the simulated rig: snapshots, scripted drives")
    group = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    _register_snapshot(group)
    _register_drive(group)
    _register_tissue(group)
    _register_harvest(group)


def _register_snapshot(group: argparse._SubParsersAction) -> None:
    """``oetdm sim snapshot``: one rendered frame and its ground truth."""
    from oetdm.sim.snapshot import add_arguments, run

    p = group.add_parser("snapshot", help="render one frame (TIFF) with its ground truth (JSON)")
    add_arguments(p)
    p.set_defaults(func=run)


def _register_drive(group: argparse._SubParsersAction) -> None:
    """``oetdm sim drive``: a scripted run of three robots along waypoints."""
    from oetdm.sim.drive import add_arguments, run

    p = group.add_parser("drive", help="scripted run: hand-drawn traps move robots along waypoints")
    add_arguments(p)
    p.set_defaults(func=run)


def _register_tissue(group: argparse._SubParsersAction) -> None:
    """``oetdm sim tissue fit|generate``: the tissue generative model."""
    from oetdm.sim.tissue.cli import add_fit_arguments, add_generate_arguments, run_fit, run_generate

    p = group.add_parser("tissue", help="tissue generative model: fit on frames, generate synthetic frames")
    sub = p.add_subparsers(dest="tissue_command", metavar="TISSUE_COMMAND", required=True)
    fit = sub.add_parser("fit", help="segment brightfield frames and fit a tissue model (JSON)")
    add_fit_arguments(fit)
    fit.set_defaults(func=run_fit)
    gen = sub.add_parser("generate", help="synthetic frames, labels and occupancy at one concentration")
    add_generate_arguments(gen)
    gen.set_defaults(func=run_generate)


def _register_harvest(group: argparse._SubParsersAction) -> None:
    """``oetdm sim harvest``: journey success against free space (seed paper Fig. 5);
    with ``--physics``, the daemon's harvest executed on the lockstep world."""
    from oetdm.sim.harvest import add_arguments

    p = group.add_parser("harvest", help="cell-harvesting study: journey success vs free space, CSV and plot")
    add_arguments(p)
    physics = p.add_argument_group("with --physics (the daemon's harvest executed on the lockstep world)")
    physics.add_argument(
        "--physics",
        action="store_true",
        help="execute harvests (robots, traps, slips, tracking) instead of planning only; "
        "writes physics.csv and prints planned vs executed per debris density and robot count",
    )
    physics.add_argument(
        "--debris",
        type=float,
        nargs="+",
        default=[0.0, 3.0, 10.0],
        help="debris objects per mm² (0 3 10: none, low, medium; at 25 no robot fits near a target)",
    )
    physics.add_argument("--seeds", type=int, default=2, help="layouts per density and robot count (2)")
    physics.add_argument("--spheres", type=int, default=6, help="spheres in the field of view (6)")
    p.set_defaults(func=_harvest)


def _harvest(args: argparse.Namespace) -> int:
    if args.physics:
        from oetdm.daemon.harvest_physics import run_command

        return run_command(args)
    from oetdm.sim.harvest import run

    return run(args)
