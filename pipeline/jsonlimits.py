"""JSON with a nesting limit: deep input is an error that says so, not a RecursionError.

Python's ``json`` decodes recursively: 100,000 nested ``[`` end in a ``RecursionError``
traceback (or worse, near the C stack's end). :func:`loads_limited` counts the nesting
first, on the brackets outside strings only (one regular-expression scan, no recursion),
and refuses anything deeper than ``max_depth`` before decoding.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from typing import Any

#: Deeper than any scenario or command needs (a scenario is 4 levels deep).
MAX_DEPTH = 64
# strings (with their escapes) are skipped whole; only brackets outside them count
_TOKENS = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]', re.DOTALL)


class JSONDepthError(ValueError):
    """The document nests deeper than allowed."""


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in ``text`` (0 for a scalar)."""
    depth = deepest = 0
    for match in _TOKENS.finditer(text):
        token = match.group()
        if token in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif token in "]}":
            depth -= 1
    return deepest


def loads_limited(
    text: str | bytes, max_depth: int = MAX_DEPTH, parse_constant: Callable[[str], Any] | None = None
) -> Any:
    """``json.loads`` that raises :class:`JSONDepthError` for nesting beyond ``max_depth``
    (bytes are decoded as UTF-8 first; errors as ``json.loads`` gives them)."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8")
    depth = json_depth(text)
    if depth > max_depth:
        raise JSONDepthError(f"nested {depth} levels deep, at most {max_depth} allowed")
    return json.loads(text, parse_constant=parse_constant)
