"""``oetdm schema [commands|config|scenario|all] [--out DIR]``: the JSON Schemas of what
oetdm reads, so a client can check a document before it sends it.

``commands``: one schema per verb, for the JSON payload of ``{prefix}/cmd/{verb}``
(the default rig limits; a rig may set tighter ones); ``config``: the rig config (the TOML
file's tables, as JSON); ``scenario``: the ``oetdm plan`` scenario. Printed as one JSON
object (``commands`` as ``{verb: schema}``; ``all`` as ``{"commands": ..., "config": ...,
"scenario": ...}``), or with ``--out DIR`` written as one file per schema
(``command.<verb>.schema.json``, ``config.schema.json``, ``scenario.schema.json``).
Each schema is JSON Schema draft 2020-12, written by the pydantic models that validate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from oetdm.daemon.cli import CommandError

DRAFT = "https://json-schema.org/draft/2020-12/schema"
KINDS = ("commands", "config", "scenario")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "schema",
        help="print the JSON Schemas of the commands, the rig config and the plan scenario",
        description="Print (or write with --out) the JSON Schemas (draft 2020-12) of the command payloads, "
        "the rig config and the plan scenario, so a client can validate before it sends.",
    )
    p.add_argument("kind", nargs="?", choices=(*KINDS, "all"), default="all", help="which schemas (default all)")
    p.add_argument("--out", type=Path, default=None, help="write one FILE.schema.json per schema into this folder")
    p.set_defaults(func=run_schema)


def _document(schema: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": DRAFT, **schema}


def schemas(kind: str) -> dict[str, dict[str, Any]]:
    """File stem -> schema document, for ``kind`` (one of :data:`KINDS`)."""
    if kind == "commands":
        from oetdm.daemon.requests import command_schemas

        return {f"command.{verb}": _document(s) for verb, s in command_schemas().items()}
    if kind == "config":
        from oetdm.devices.config import rig_config_schema

        return {"config": _document(rig_config_schema())}
    from oetdm.daemon.scenario_file import scenario_schema

    return {"scenario": _document(scenario_schema())}


def run_schema(args: argparse.Namespace) -> int:
    kinds = KINDS if args.kind == "all" else (args.kind,)
    found = {kind: schemas(kind) for kind in kinds}
    if args.out is not None:
        try:
            args.out.mkdir(parents=True, exist_ok=True)
            for docs in found.values():
                for stem, doc in docs.items():
                    (args.out / f"{stem}.schema.json").write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as exc:
            raise CommandError(f"cannot write into {args.out}: {exc}") from None
        n = sum(len(d) for d in found.values())
        print(f"wrote {n} schema(s) to {args.out}", file=sys.stderr)
        return 0
    printed = {kind: _printed(kind, docs) for kind, docs in found.items()}
    print(json.dumps(printed if args.kind == "all" else printed[args.kind], indent=2))
    return 0


def _printed(kind: str, docs: dict[str, dict[str, Any]]) -> Any:
    if kind == "commands":
        return {stem.removeprefix("command."): doc for stem, doc in docs.items()}
    return next(iter(docs.values()))
