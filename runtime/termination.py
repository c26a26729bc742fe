"""Running until told to stop: the long-running commands (agent, sim, serve, view, record)
block their main thread here until SIGTERM, SIGINT (Ctrl-C) or their own stop event."""

from __future__ import annotations

import signal
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterator


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """From here on (main thread) SIGTERM and SIGINT set ``stop`` instead of ending the process
    (the main thread must then never ``stop.wait()``: ``sleep_unless``):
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


def sleep_unless(stop: threading.Event, seconds: float) -> bool:
    """Sleep up to ``seconds`` (s) in short naps unless ``stop`` is set; whether it is. For the
    main thread: ``stop.wait()`` there holds the event's lock, which a signal handler's
    ``stop.set()`` needs, and a SIGTERM arriving at that moment deadlocked the process (seen once:
    an ``atugv sim`` that never exited)."""
    deadline = time.monotonic() + seconds
    while not stop.is_set():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        time.sleep(min(0.05, left))
    return True


def wait_for_termination(stop: threading.Event) -> None:
    """Block the main thread until SIGTERM, SIGINT (Ctrl-C) or ``stop`` is set."""
    with stop_on_signals(stop):
        while not sleep_unless(stop, 0.5):
            pass


__all__ = ["sleep_unless", "stop_on_signals", "wait_for_termination"]
