"""Logging of the long-running commands: ``--log-level`` and one configuration.

Events go to the ``atugv.*`` loggers (``atugv.service``: one line per query; ``atugv.agent``:
mode changes; ``atugv.stream``: arm and outcome; ``atugv.gateway``: state changes;
``atugv.sim``: resets and the source of the elbow angles) and to
stderr as ``TIME LEVEL LOGGER: message``. A command's result line stays a plain print.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

LEVELS = ("debug", "info", "warning", "error")
DEFAULT_LEVEL = "info"


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-level", choices=LEVELS, default=DEFAULT_LEVEL,
                        help=f"events logged to stderr from this level up (default {DEFAULT_LEVEL})")


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record comes (as ``logging.lastResort``
    does), not to the stream of the moment it was configured: a command run in-process (a
    test) may replace stderr and close the old one."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def configure_logging(level: str) -> None:
    """Log ``atugv.*`` events from ``level`` up to stderr (UTC times); idempotent."""
    if level not in LEVELS:
        raise ValueError(f"--log-level: one of {', '.join(LEVELS)}, got {level!r}")
    handler = _StderrHandler()
    formatter = logging.Formatter("%(asctime)s.%(msecs)03dZ %(levelname)s %(name)s: %(message)s", "%Y-%m-%dT%H:%M:%S")
    formatter.converter = time.gmtime
    handler.setFormatter(formatter)
    root = logging.getLogger("atugv")
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    root.propagate = False


__all__ = ["LEVELS", "add_log_arguments", "configure_logging"]
