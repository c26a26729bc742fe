"""``atugv abort``: its command line alone, light to import (the abort module, Zenoh and the
priority flags; no numpy, no planner), so that the stop starts within a few tenths of a second
of the operator's Enter. ``atugv_cli`` builds only this parser when the command is ``abort``.

Exit codes (docs/runtime.md): 0 every live party confirmed, 5 nobody alive to confirm, 9 some
did not confirm (named), 2 bad flags, 69 no Zenoh router reached.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from runtime.abort import DEFAULT_CONFIRM_TIMEOUT_S, AbortReport, AbortStatus, send_abort
from runtime.priority import PrioritySettings, add_priority_arguments, run_as
from runtime.zenoh_bridge import add_zenoh_arguments

ABORT_EXIT_CODES = {AbortStatus.CONFIRMED: 0, AbortStatus.NOBODY: 5, AbortStatus.UNCONFIRMED: 9}


def abort_line(report: AbortReport) -> str:
    """The one line ``atugv abort`` prints about its abort."""
    reason = report.abort.reason or "no reason given"
    if report.status is AbortStatus.CONFIRMED:
        return f"atugv abort: confirmed ({reason}): {report.summary()}"
    if report.status is AbortStatus.NOBODY:
        return (f"atugv abort: published ({reason}), but {report.summary()}: is any agent or gateway running on this "
                "Zenoh network?")
    return f"atugv abort: NOT CONFIRMED by everyone ({reason}): {report.summary()}"


def run_abort(args: argparse.Namespace) -> int:
    """``atugv abort [--reason TEXT] [--confirm-timeout S]``: send an abort until every live agent
    and the gateway confirm it; exit 0 all confirmed, 9 some did not (named), 5 nobody alive."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    with open_session(settings_from_args(args)) as session:
        report = send_abort(session, args.reason, timeout_s=args.confirm_timeout)
    print(abort_line(report), file=sys.stderr, flush=True)
    return ABORT_EXIT_CODES[report.status]


def register(subparsers: Any, pr: PrioritySettings | None = None) -> None:
    """The ``abort`` subcommand (``pr``: the priority defaults, made once by the caller)."""
    pr = pr or PrioritySettings()
    p = subparsers.add_parser(
        "abort", help="stop every agent and the gateway now, and wait until each has confirmed it",
        description="Send an abort (repeated until confirmed) to every robot agent and the servo gateway: each stops at "
                    "once, keeps the abort until the next arm and confirms it by echoing the abort's id in its state. "
                    "Exit 0: every live agent and the gateway confirmed; 9: some did not within --confirm-timeout "
                    "(named); 5: no agent or gateway alive to confirm it; 2 bad flags; 69 no Zenoh router reached.")
    p.add_argument("--reason", default="operator abort", metavar="TEXT", help="why, as the agents report it")
    p.add_argument("--confirm-timeout", type=float, default=DEFAULT_CONFIRM_TIMEOUT_S, metavar="SECONDS",
                   help=f"how long to wait for every confirmation (default {DEFAULT_CONFIRM_TIMEOUT_S:g})")
    add_zenoh_arguments(p, one_shot=True)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(run_abort))


__all__ = ["ABORT_EXIT_CODES", "abort_line", "register", "run_abort"]
