"""Paths into JSON documents and their JSON Schemas, for error messages.

A validation error names where it happened as a location, a tuple of object keys and
array indices (``("depots", 1, 0)``). :func:`loc_path` writes it as people read it
(``depots[1][0]``) and :func:`schema_at` finds the part of a JSON Schema (draft 2020-12,
as pydantic writes it) that describes that location, so a message can say what was
expected there. Plain dictionaries only: the validating models live in the rooms that
read the documents (``daemon.requests``, ``devices.config``, ``daemon.scenario_file``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

Loc = Sequence[str | int]


def loc_path(loc: Loc) -> str:
    """``("set", "speed_um_s")`` -> ``set.speed_um_s``; ``("depots", 1, 0)`` -> ``depots[1][0]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _resolve(schema: Mapping[str, Any], node: Mapping[str, Any]) -> Mapping[str, Any]:
    """Follow ``$ref`` and drop the ``null`` branch of an optional value."""
    for _ in range(32):  # refs chain a few levels at most; a cycle must not hang
        if "$ref" in node:
            name = str(node["$ref"]).rsplit("/", 1)[-1]
            node = schema.get("$defs", {}).get(name, {})
            continue
        options = [o for o in node.get("anyOf", ()) if o.get("type") != "null"]
        if len(options) == 1:
            node = {**{k: v for k, v in node.items() if k != "anyOf"}, **options[0]}
            continue
        return node
    return node


def schema_at(schema: Mapping[str, Any], loc: Loc) -> Mapping[str, Any]:
    """The (resolved) schema of the value at ``loc``; ``{}`` where the schema says nothing."""
    node = _resolve(schema, schema)
    for part in loc:
        if isinstance(part, int):
            prefix = node.get("prefixItems", ())
            nxt = prefix[part] if part < len(prefix) else node.get("items", {})
        else:
            nxt = node.get("properties", {}).get(part)
            if nxt is None:
                extra = node.get("additionalProperties")
                nxt = extra if isinstance(extra, Mapping) else {}
        node = _resolve(schema, nxt)
    return node


def interval(node: Mapping[str, Any], show: Callable[[Any], str] = str) -> str | None:
    """The allowed range of a number node as ``[lo, hi]``, ``(lo, hi]``..., or None when
    unbounded; ``show`` writes each bound."""
    if "minimum" in node:
        lo = f"[{show(node['minimum'])}"
    elif "exclusiveMinimum" in node:
        lo = f"({show(node['exclusiveMinimum'])}"
    else:
        lo = None
    if "maximum" in node:
        hi = f"{show(node['maximum'])}]"
    elif "exclusiveMaximum" in node:
        hi = f"{show(node['exclusiveMaximum'])})"
    else:
        hi = None
    if lo is None and hi is None:
        return None
    return f"{lo or '(-inf'}, {hi or 'inf)'}"
