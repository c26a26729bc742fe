"""Running until told to stop: the long-running commands (agent, sim, serve, view, record)
block their main thread here until SIGTERM, SIGINT (Ctrl-C) or their own stop event."""

from __future__ import annotations

import signal
import threading
from typing import Any


def wait_for_termination(stop: threading.Event) -> None:
    """Block the main thread until SIGTERM, SIGINT (Ctrl-C) or ``stop`` is set."""

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


__all__ = ["wait_for_termination"]
