"""Process priorities on a busy ground station: the real-time side ahead of the observers.

A ground station plans, views and records while it streams. Measured on two cores with two
busy loops, ``atugv view`` (with a client) and ``atugv record`` beside a door run
(bench/busy_bench.py, docs/reliability.md "Busy ground station"): at the default niceness the
simulator's motion capture and an agent's loop stalled for 0.3 s and more (deadman,
``agent_lost``); niced observers without the real-time side raised starved the observers
until their Zenoh links backed up into the streamer's setpoint puts (up to 0.1 s blocked).

So each command runs at its role's niceness (``--nice``, defaults in ``PrioritySettings``):

- real time (``atugv stream``, ``goto``, ``abort``, ``agent``, ``gateway``, ``sim``, ``demo``):
  nice -10, which needs root, ``CAP_SYS_NICE`` or an ``RLIMIT_NICE`` of at least 30
  (``ulimit -e 30``, systemd ``LimitNICE=-10``, limits.conf ``nice -10``); without it the
  command says so once (log warning) and runs at its niceness as it was;
- observers (``atugv view``, ``record``): nice +10 (always allowed);
- the planner's solver workers: ``atugv serve --worker-nice`` (10), a streamer's replanner
  ``ReplanSettings.nice`` (10).

The niceness is set on every thread of the process when it opens its Zenoh session
(``runtime.zenoh_bridge.open_session`` calls ``apply_pending``), after the command has checked
its arguments, so the session's threads and the control loop all run at it; ``role`` restores
the previous niceness when the command returns (a command run in-process, as in the tests,
leaves its caller as it was).
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from planner.errors import BadInput

log = logging.getLogger("atugv.priority")

NICE_MIN, NICE_MAX = -20, 19


@dataclass(frozen=True)
class PrioritySettings:
    """Niceness of the real-time commands and of the observers (-20..19; lower runs first)."""

    realtime_nice: int = -10
    observer_nice: int = 10

    def __post_init__(self) -> None:
        check_nice(self.realtime_nice)
        check_nice(self.observer_nice)


def check_nice(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not NICE_MIN <= n <= NICE_MAX:
        raise BadInput(f"--nice: must be an integer in {NICE_MIN}..{NICE_MAX}, got {n!r}")
    return n


_pending: list[int] = []  # the niceness the running command asked for, applied when its session opens
_applied: list[tuple[int, int]] = []  # (previous, new) niceness once applied


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: the calling thread only
        return [0]


def set_process_nice(n: int) -> None:
    """Set every thread of this process to niceness ``n`` (on Linux niceness is per thread;
    threads started later inherit their creator's). ``PermissionError`` when not allowed."""
    for tid in _threads():
        try:
            os.setpriority(os.PRIO_PROCESS, tid, n)
        except ProcessLookupError:  # the thread ended meanwhile
            pass


def apply_pending() -> None:
    """Apply the niceness the running command asked for (once; see the module doc)."""
    if not _pending or _applied:
        return
    want = _pending[-1]
    before = os.getpriority(os.PRIO_PROCESS, 0)
    if want == before:
        _applied.append((before, want))
        return
    try:
        set_process_nice(want)
    except PermissionError:
        log.warning("cannot run at nice %d (needs root, CAP_SYS_NICE or RLIMIT_NICE >= %d, e.g. `ulimit -e %d`): running at "
                    "nice %d; on a busy machine other programs may starve it", want, 20 - want, 20 - want, before)
        try:
            set_process_nice(before)  # threads already changed go back: one niceness for the whole process
        except PermissionError:
            pass
        _applied.append((before, before))
        return
    log.debug("running at nice %d (was %d)", want, before)
    _applied.append((before, want))


@contextmanager
def role(nice: int) -> Iterator[None]:
    """Run a command at niceness ``nice`` from the moment it opens its Zenoh session; the
    previous niceness is restored when it returns."""
    check_nice(nice)
    _pending.append(nice)
    try:
        yield
    finally:
        _pending.pop()
        if _applied:
            before, now = _applied.pop()
            if now != before:
                try:
                    set_process_nice(before)
                except PermissionError:  # an unprivileged process cannot lower its niceness again
                    log.debug("stays at nice %d (cannot return to %d)", now, before)


def add_nice_argument(parser: object, nice: int, what: str) -> None:
    """``--nice N`` of a command whose role runs at ``nice`` by default."""
    parser.add_argument("--nice", type=int, default=nice, metavar="N",  # type: ignore[attr-defined]
                        help=f"niceness while running, -20..19 ({what}; default {nice}; below 0 needs root, "
                             "CAP_SYS_NICE or RLIMIT_NICE, otherwise it warns and runs as it was)")


def run_as(handler: Callable[[Any], int]) -> Callable[[Any], int]:
    """``handler(args)`` under ``role(args.nice)``: the command's CLI entry point."""

    def run(args: Any) -> int:
        with role(check_nice(args.nice)):
            return handler(args)

    run.__name__ = getattr(handler, "__name__", "run")
    return run


__all__ = ["PrioritySettings", "add_nice_argument", "apply_pending", "check_nice", "role", "run_as", "set_process_nice"]
