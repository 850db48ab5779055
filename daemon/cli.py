"""The ``oetdm`` command line.

Each group of subcommands lives in its own ``daemon.commands.<name>`` module with a
``register(subparsers)`` function that adds its parsers and sets ``func`` on them; a
``func`` takes the parsed arguments and returns the exit code.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from oetdm.daemon import commands


class CommandError(Exception):
    """A user-facing error: printed without a traceback, exit code 2."""


def command_names() -> list[str]:
    """The command groups, one per module of ``daemon.commands`` (named as the command)."""
    return sorted(m.name for m in pkgutil.iter_modules(commands.__path__))


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line, or with ``only`` just that command group: a client's
    command then starts without importing the planner, the simulator or numba
    (about 0.2 s instead of 1.2 s)."""
    parser = argparse.ArgumentParser(
        prog="oetdm",
        description="Autonomous control of optoelectronic-tweezer microrobots.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in command_names():
        if only is not None and name != only:
            continue
        try:
            module = importlib.import_module(f"oetdm.daemon.commands.{name}")
            module.register(sub)
        except ImportError as exc:  # one broken group must not take the others down
            _register_broken(sub, name, exc)
    return parser


def _register_broken(sub: argparse._SubParsersAction, name: str, exc: ImportError) -> None:
    """A placeholder for a command group that failed to import: says why when used."""
    if name in sub.choices:
        return

    def fail(_args: argparse.Namespace) -> int:
        raise CommandError(f"this command is unavailable: {exc}")

    p = sub.add_parser(name, help=f"(unavailable: {exc})", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=fail)


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    first = args_in[0] if args_in else None
    parser = build_parser(first if first in command_names() else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"oetdm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
