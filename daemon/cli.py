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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oetdm",
        description="Autonomous control of optoelectronic-tweezer microrobots.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        try:
            module = importlib.import_module(f"oetdm.daemon.commands.{info.name}")
            module.register(sub)
        except ImportError as exc:  # one broken group must not take the others down
            _register_broken(sub, info.name, exc)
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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"oetdm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
