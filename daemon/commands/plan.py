"""``oetdm plan SCENARIO.json [--out PLAN.json] [--allow-partial]``: plan collision-free
paths (DESIGN §5).

Exit codes: 0 every robot planned (or some unplanned with ``--allow-partial``);
1 internal error (the plan failed the independent check; nothing written);
2 a scenario it cannot read or a bad option (nothing written);
3 (``EXIT_PARTIAL``) at least one robot unplanned: the answer is still written, with the
reasons under ``failed``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from oetdm.daemon.cli import CommandError
from oetdm.daemon.scenario_file import load_scenario
from oetdm.pipeline.scenario import ScenarioError, check_answer, plan_scenario

EXIT_PARTIAL = 3


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plan",
        help="plan collision-free paths for the robots of a scenario",
        description="Plan collision-free paths (PBS and AA-SIPP(m)) for the robots of "
        "SCENARIO.json and print or write the answer: paths, failed robots, seconds, "
        "sum_of_costs, makespan (µm, s). Exit 0 when every robot is planned, "
        f"{EXIT_PARTIAL} when any is not (unless --allow-partial), 2 for a scenario "
        "it cannot read, 1 if the plan failed the independent check.",
    )
    p.add_argument("scenario", type=Path, help="scenario JSON (DESIGN §5)")
    p.add_argument("--out", type=Path, default=None, help="write the answer here instead of stdout")
    p.add_argument(
        "--time-limit",
        type=float,
        default=10.0,
        help="wall-clock guard on planning, s (default 10; compilation not counted)",
    )
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help=f"exit 0 even when some robots are unplanned (else exit {EXIT_PARTIAL})",
    )
    p.set_defaults(func=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    if not args.time_limit > 0:
        raise CommandError("--time-limit must be > 0")
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise CommandError(str(exc)) from None
    answer, result = plan_scenario(scenario, args.time_limit)
    violations = check_answer(scenario, answer)
    if violations:
        details = "; ".join(f"{v.kind} {v.robots} at {v.time_s:.3f} s: {v.detail}" for v in violations[:5])
        print(f"oetdm plan: internal error: the plan failed the independent check: {details}", file=sys.stderr)
        return 1
    text = json.dumps(answer)
    if args.out is None:
        print(text)
    else:
        try:
            args.out.write_text(text + "\n")
        except OSError as exc:
            raise CommandError(f"cannot write {args.out}: {exc}") from None
        n_ok, n_failed = len(answer["paths"]), len(answer["failed"])
        print(f"planned {n_ok} robot(s), {n_failed} failed, {answer['seconds']:.3f} s -> {args.out}", file=sys.stderr)
    if result.guard_fired:
        print(
            f"oetdm plan: the {args.time_limit:g} s wall-clock guard fired before the work budget was spent",
            file=sys.stderr,
        )
    if answer["failed"] and not args.allow_partial:
        print(
            f"oetdm plan: {len(answer['failed'])} robot(s) unplanned: "
            + "; ".join(f"{k}: {v}" for k, v in answer["failed"].items()),
            file=sys.stderr,
        )
        return EXIT_PARTIAL
    return 0
