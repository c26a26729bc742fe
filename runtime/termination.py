"""Running until told to stop: the long-running commands (agent, sim, serve, view, record)
block their main thread here until SIGTERM, SIGINT (Ctrl-C) or their own stop event."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Any, Iterator


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """From here on (main thread) SIGTERM and SIGINT set ``stop`` instead of ending the process:
    a command that takes it at its start stops cleanly whenever the signal comes (a SIGTERM
    while its session was still opening used to end it with -15 and nothing cleaned up)."""

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def wait_for_termination(stop: threading.Event) -> None:
    """Block the main thread until SIGTERM, SIGINT (Ctrl-C) or ``stop`` is set."""
    with stop_on_signals(stop):
        while not stop.wait(0.5):
            pass


__all__ = ["stop_on_signals", "wait_for_termination"]
