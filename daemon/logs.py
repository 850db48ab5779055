"""structlog setup: JSON lines under systemd (or when asked), a readable console otherwise.

Context bound with ``structlog.contextvars.bind_contextvars`` (run id, task name, ...) is
merged into every line (``merge_contextvars``) and stays within the anyio task that bound it.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

import structlog
import structlog.tracebacks

LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}


def under_systemd(env: Mapping[str, str] | None = None) -> bool:
    """True when started by systemd (``JOURNAL_STREAM`` or ``INVOCATION_ID`` set)."""
    env = os.environ if env is None else env
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


def configure_logging(json: bool | None = None, level: str = "info", stream: TextIO | None = None) -> None:
    """Configure structlog for the process. ``json=None``: JSON lines under systemd,
    console otherwise. Lines go to ``stream`` (default stderr)."""
    if level not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)}, got {level!r}")
    use_json = under_systemd() if json is None else json
    processors: list = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    # Tracebacks without the frames' local variables: a run's locals hold camera frames and
    # occupancy maps, hundreds of lines per error in the journal.
    if use_json:
        no_locals = structlog.tracebacks.ExceptionDictTransformer(show_locals=False)
        processors += [
            structlog.processors.ExceptionRenderer(no_locals),
            structlog.processors.JSONRenderer(sort_keys=False),
        ]
    else:
        processors += [
            structlog.dev.ConsoleRenderer(
                colors=(stream or sys.stderr).isatty(), exception_formatter=structlog.dev.plain_traceback
            )
        ]
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(stream or sys.stderr),
        cache_logger_on_first_use=False,
    )
