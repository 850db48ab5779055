"""``oetdm demo``: the whole autonomous task on the simulated rig (see :mod:`daemon.demo`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole autonomous swap on the simulated rig",
        description="Calibrate, detect, plan and swap microspheres with robots on the "
        "simulated rig; record to Rerun; serve Zenoh on loopback.",
    )
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--robots", type=int, default=3, help="robots, 1-6 (default 3)")
    p.add_argument("--record", type=Path, default=None, help="Rerun file (default runs/demo_SEED.rrd)")
    p.add_argument(
        "--mode",
        choices=["both", "closed", "open"],
        default="both",
        help="closed loop (visual feedback), open loop (the seed paper's mode), or both "
        "one after the other on the same seed, compared (default)",
    )
    p.add_argument("--open-loop", action="store_true", help="the same as --mode open")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.add_argument(
        "--gl",
        choices=["auto", "egl", "display", "none"],
        default="auto",
        help="projector twin: headless EGL, $DISPLAY, or none (direct hand-over)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated time: the world steps with the daemon's clock, as fast as the CPU allows, "
        "the same for a seed at any load (no projector window)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oetdm.daemon.cli import CommandError

    if not 1 <= args.robots <= 6:
        raise CommandError(f"--robots must be 1 to 6, got {args.robots}")
    import anyio
    from oetdm.daemon.demo import (
        DemoOptions,
        print_comparison,
        print_summary,
        run_comparison,
        run_demo,
        run_lockstep_demo,
    )
    from oetdm.daemon.logs import configure_logging

    configure_logging(level="warning")
    mode = "open" if args.open_loop else args.mode
    opts = DemoOptions(
        seed=args.seed,
        robots=args.robots,
        record=args.record,
        open_loop=mode == "open",
        gl=args.gl,
        lockstep=args.lockstep,
    )
    from oetdm.daemon.scheduler import tune_interpreter_for_ticks

    tune_interpreter_for_ticks()  # before any thread starts
    if opts.lockstep:
        summary = run_lockstep_demo(opts, both=mode == "both")
    else:
        summary = anyio.run(run_comparison if mode == "both" else run_demo, opts)
    if args.json:
        print(json.dumps(summary))
    elif mode == "both":
        print_comparison(summary)
    else:
        print_summary(summary)
    return 0 if summary["ok"] else 1
