"""Process priorities on a busy ground station: the real-time side ahead of everything else.

A ground station plans, views and records while it streams. Measured on this project's
two-core machine beside two busy loops, ``atugv view`` with a client and ``atugv record``
(bench/busy_bench.py; docs/reliability.md, "Busy ground station"): in the normal class the
simulator's motion capture and the streamer's ticks (a blocking put waits for the session's
own transmit threads) stalled for 0.1–0.4 s (``deadman``, ``agent_lost``); niceness did not
bound that (a 10 ms sleeper at nice -20 overslept up to 0.13 s at a load of 46, one under
``SCHED_RR`` at most 0.3 ms).

So each command runs in its role's class (defaults in ``PrioritySettings``):

- real time (``atugv stream``, ``goto``, ``abort``, ``agent``, ``gateway``, ``sim``, ``demo``):
  ``SCHED_RR`` at ``--rt-priority`` (10; 0: niceness only) on every thread (threads started
  later inherit it; ``SCHED_RESET_ON_FORK`` is not used: it resets new threads too, Zenoh's
  among them); this needs root, ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the
  priority (``ulimit -r 10``, systemd ``LimitRTPRIO=10``, limits.conf ``rtprio 10``); without
  it the command runs at ``--nice`` (-10; needs ``RLIMIT_NICE`` >= 30 likewise) or, failing
  that, as it was, and says so once (log warning). The kernel keeps 5 % of the CPU for the
  normal class (``sched_rt_runtime_us``), so a runaway loop cannot lock the machine;
- observers (``atugv view``, ``record``): the normal class at ``--nice`` 10 (always allowed);
- ``atugv serve`` (which the demo starts): the normal class at ``--nice`` 0, its solver
  workers and a streamer's replanner in the normal class at ``--worker-nice`` /
  ``ReplanSettings.nice`` (10; ``runtime.service.worker.worker_init``): a process started by a
  real-time one would otherwise inherit its class.

The class is set on every thread of the process when it opens its Zenoh session
(``runtime.zenoh_bridge.open_session`` calls ``apply_pending``), after the command has checked
its arguments, so the session's threads and the control loop all run in it (a thread waiting
for the GIL behind a normal-class thread would gain nothing); ``role`` restores the previous
class when the command returns (a command run in-process, as in the tests, leaves its caller as
it was).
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
RT_MAX = 99


@dataclass(frozen=True)
class PrioritySettings:
    """The real-time commands' ``SCHED_RR`` priority (1..99; 0: niceness only) and niceness
    (the fallback), the observers' niceness (-20..19; lower runs first)."""

    realtime_priority: int = 10
    realtime_nice: int = -10
    observer_nice: int = 10
    service_nice: int = 0

    def __post_init__(self) -> None:
        check_rt(self.realtime_priority)
        check_nice(self.realtime_nice)
        check_nice(self.observer_nice)
        check_nice(self.service_nice)


@dataclass(frozen=True)
class Role:
    """What a command asks for: a ``SCHED_RR`` priority (0: none) and a niceness."""

    rt_priority: int
    nice: int


def check_nice(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not NICE_MIN <= n <= NICE_MAX:
        raise BadInput(f"--nice: must be an integer in {NICE_MIN}..{NICE_MAX}, got {n!r}")
    return n


def check_rt(p: object) -> int:
    if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p <= RT_MAX:
        raise BadInput(f"--rt-priority: must be an integer in 0..{RT_MAX} (0: niceness only), got {p!r}")
    return p


_pending: list[Role] = []  # what the running command asked for, applied when its session opens
_applied: list[tuple[tuple[int, int, int], str]] = []  # (policy, rt priority, nice) before, and what was applied


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: the calling thread only
        return [0]


def current() -> tuple[int, int, int]:
    """(scheduling policy, its priority, niceness) of the calling thread."""
    return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0)


def set_process(policy: int, rt_priority: int, nice: int) -> None:
    """Every thread of this process in ``policy`` at ``rt_priority``, niceness ``nice`` (on Linux
    both are per thread; threads started later inherit their creator's). ``PermissionError``
    when not allowed."""
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(rt_priority))
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except ProcessLookupError:  # the thread ended meanwhile
            pass


def _try(policy: int, rt_priority: int, nice: int, before: tuple[int, int, int]) -> bool:
    try:
        set_process(policy, rt_priority, nice)
        return True
    except PermissionError:
        try:
            set_process(*before)  # threads already changed go back: one class for the whole process
        except PermissionError:
            pass
        return False


def apply_pending() -> None:
    """Apply what the running command asked for (once; see the module doc)."""
    if not _pending or _applied:
        return
    want = _pending[-1]
    before = current()
    if want.rt_priority and _try(os.SCHED_RR, want.rt_priority, 0, before):
        _applied.append((before, f"SCHED_RR {want.rt_priority}"))
        return
    if before[:2] == (os.SCHED_OTHER, 0) and want.nice == before[2] or _try(os.SCHED_OTHER, 0, want.nice, before):
        _applied.append((before, f"nice {want.nice}"))
        if want.rt_priority:
            log.warning("cannot run in SCHED_RR %d (needs root, CAP_SYS_NICE or `ulimit -r %d`): running at nice %d; "
                        "on a busy machine other programs may delay it", want.rt_priority, want.rt_priority, want.nice)
        return
    log.warning("cannot run %sat nice %d (needs root, CAP_SYS_NICE or `ulimit -r %d` / `ulimit -e %d`): running as it was "
                "(nice %d); on a busy machine other programs may delay it",
                f"in SCHED_RR {want.rt_priority} or " if want.rt_priority else "", want.nice, max(want.rt_priority, 1),
                20 - want.nice, before[2])
    _applied.append((before, "unchanged"))


@contextmanager
def role(rt_priority: int, nice: int) -> Iterator[None]:
    """Run a command in ``SCHED_RR`` at ``rt_priority`` (0: none) or else at niceness ``nice``
    from the moment it opens its Zenoh session; its previous class is restored when it returns."""
    _pending.append(Role(check_rt(rt_priority), check_nice(nice)))
    try:
        yield
    finally:
        _pending.pop()
        if _applied:
            before, _ = _applied.pop()
            try:
                set_process(*before)
            except PermissionError:  # an unprivileged process cannot lower its niceness again
                log.debug("cannot return to %s", before)


def add_priority_arguments(parser: Any, settings: PrioritySettings, kind: str) -> None:
    """``--nice`` (and for a real-time command ``--rt-priority``) with the defaults of the role
    ``kind``: "realtime", "observer" or "service"."""
    if kind == "realtime":
        parser.add_argument("--rt-priority", type=int, default=settings.realtime_priority, metavar="P",
                            help=f"run every thread in SCHED_RR at this priority, 1..{RT_MAX}, ahead of observers and "
                                 f"solvers (default {settings.realtime_priority}; 0: niceness only; needs root, "
                                 "CAP_SYS_NICE or `ulimit -r P`, otherwise --nice)")
        nice, what = settings.realtime_nice, "without --rt-priority"
    elif kind == "observer":
        nice, what = settings.observer_nice, "an observer: behind the real-time side"
    else:
        nice, what = settings.service_nice, "the normal class, its solver workers at --worker-nice"
    parser.add_argument("--nice", type=int, default=nice, metavar="N",
                        help=f"niceness while running, {NICE_MIN}..{NICE_MAX} ({what}; default {nice}; below 0 needs "
                             "root, CAP_SYS_NICE or RLIMIT_NICE, otherwise it warns and runs as it was)")


def run_as(handler: Callable[[Any], int]) -> Callable[[Any], int]:
    """``handler(args)`` under ``role(args.rt_priority, args.nice)``: a command's CLI entry."""

    def run(args: Any) -> int:
        with role(getattr(args, "rt_priority", 0), args.nice):
            return handler(args)

    run.__name__ = getattr(handler, "__name__", "run")
    return run


__all__ = ["PrioritySettings", "Role", "add_priority_arguments", "apply_pending", "check_nice", "check_rt", "current", "role",
           "run_as", "set_process"]
