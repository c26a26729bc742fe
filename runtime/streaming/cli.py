"""``atugv stream`` and ``atugv check``: the streamer's command lines (``atugv abort``'s is
``runtime.abort_cli``).

Exit codes (docs/runtime.md): stream 0 completed, 2 bad plan or pre-flight refused, 4 own link
lost, 5 a party missing, lost while streaming or not confirming an arm, 6 preempted, 7 an operator's abort, 8 fell
behind, 10 stopped for a corridor update the plan leaves, 130 Ctrl-C/SIGTERM.
"""

from __future__ import annotations

import re
import signal
import sys
from pathlib import Path
from typing import Any

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput
from runtime.streaming.outcome import StreamOutcome, StreamResult, StreamSettings
from runtime.streaming.preflight import PreflightSettings, preflight
from runtime.streaming.replanning import ReplanSettings
from runtime.streaming.schedule import build_schedule, check_agents_alive, check_plan
from runtime.streaming.streamer import Streamer
from runtime.streaming.time_scaling import ScalingSettings

PLAN_ID_RE = re.compile(r"^[0-9a-f]{16}$")

OUTCOME_EXIT_CODES = {StreamOutcome.COMPLETED: 0, StreamOutcome.PREEMPTED: 6, StreamOutcome.ABORTED: 130,
                      StreamOutcome.AGENT_LOST: 5, StreamOutcome.LINK_LOST: 4, StreamOutcome.OPERATOR_ABORT: 7,
                      StreamOutcome.FELL_BEHIND: 8, StreamOutcome.CORRIDOR_STOP: 10, StreamOutcome.NOT_ARMED: 5}


def load_plan_arg(session: Any, arg: str) -> PlanDocument:
    """A plan from a file path, or by id (16 hex digits) from the service's archive."""
    from planner.documents.plan_document import read_plan
    from runtime.client import fetch_plan

    path = Path(arg)
    if path.suffix == ".json" or path.exists():
        return read_plan(path)
    if PLAN_ID_RE.match(arg):
        return PlanDocument.of(fetch_plan(session, arg), f"plan {arg}")
    raise BadInput(f"plan: '{arg}' is neither a plan file nor a plan id (16 hex digits)")


def preflight_settings_from_args(args: Any) -> PreflightSettings:
    return PreflightSettings(start_tolerance_m=args.start_tolerance, wait_s=args.alive_timeout)


def run_check(args: Any) -> int:
    """``atugv check PLAN.json|PLAN_ID [--start-tolerance M] [--alive-timeout S]``: verify the
    plan and run the pre-flight on the live vehicle; arms nothing. Exit 0 ready, 2 bad plan or
    not ready (every cause named), 5 a required agent is not alive."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    pf = preflight_settings_from_args(args)
    with open_session(settings_from_args(args)) as session:
        doc = check_plan(load_plan_arg(session, args.plan))
        check_agents_alive(session, build_schedule(doc), args.alive_timeout)
        report = preflight(session, doc, pf)
    print(f"atugv check: plan {doc.id} ready: {report.summary()}", file=sys.stderr, flush=True)
    return 0


def run_until_signalled(streamer: Streamer, who: str) -> StreamResult:
    """``streamer.run()`` with SIGINT/SIGTERM turned into ``streamer.stop`` (an abort is
    published); the previous handlers are restored afterwards. Main thread only."""
    previous = {}

    def handler(signum: int, frame: Any) -> None:
        streamer.stop(f"{who} interrupted ({signal.Signals(signum).name})")

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        return streamer.run()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def replan_settings_from_args(args: Any) -> ReplanSettings | None:
    if not getattr(args, "replan", False):
        return None
    return ReplanSettings(error_m=args.replan_error, lead_s=args.replan_lead, max_replans=args.replan_max,
                          measured_offset=not args.replan_from_plan, allow_wider=getattr(args, "replan_allow_wider", False))


def print_result(result: StreamResult, who: str = "atugv stream") -> None:
    """The replan records, the corridor checks and the outcome line of a stream, on stderr."""
    for r in result.replans:
        print(f"{who}: replan ({r['reason']}) at tick {r['k_switch']} of plan {r['replaces']}: {r['outcome']}"
              + (f" to plan {r['plan_id']}" if r["plan_id"] else "")
              + (f", ready after {r['latency_s']:.3f} s" if r["latency_s"] is not None else "")
              + (f" ({r['message']})" if r["message"] else "")
              + (f"; {r['archived']}" if r.get("archived") else ""), file=sys.stderr, flush=True)
    for c in result.corridors:
        verdict = ("ignored: " + c["error"] if c["error"] else "the plan fits it" if c["fits"]
                   else f"the plan leaves it at t = {c['t_exit']:.2f} s (cell {c['cell']})")
        print(f"{who}: corridor update {c['version']} checked against plan {c['plan_id']} in {c['check_s']:.3f} s: {verdict}",
              file=sys.stderr, flush=True)
    print(f"{who}: {result.outcome.value}: plan {result.plan_id}, {result.published} ticks published, "
          f"{result.skipped} skipped{': ' + result.message if result.message else ''}", file=sys.stderr, flush=True)


def run_stream(args: Any) -> int:
    """``atugv stream PLAN.json|PLAN_ID [--start-in S] [--rate HZ] [--lead S] ...``; exit codes
    in ``OUTCOME_EXIT_CODES``."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    settings = StreamSettings(start_in=args.start_in, rate_hz=args.rate, lead=args.lead,
                              alive_timeout=args.alive_timeout,
                              preflight=None if args.no_preflight else preflight_settings_from_args(args),
                              scaling=ScalingSettings() if getattr(args, "time_scaling", False) else None,
                              replan=replan_settings_from_args(args), abort_confirm_s=args.confirm_timeout,
                              arm_confirm_s=args.arm_timeout)
    with open_session(settings_from_args(args)) as session:
        doc = load_plan_arg(session, args.plan)
        streamer = Streamer(session, doc, settings)
        print(f"atugv stream: plan {streamer.plan_id}, {len(streamer.schedule.t)} ticks at "
              f"{streamer.schedule.rate_hz:g} Hz, {len(streamer.schedule.cells)} cells, "
              f"{len(streamer.schedule.links)} elbows", file=sys.stderr, flush=True)
        result = run_until_signalled(streamer, "streamer")
    print_result(result)
    return OUTCOME_EXIT_CODES[result.outcome]


__all__ = ["OUTCOME_EXIT_CODES", "PLAN_ID_RE", "load_plan_arg", "preflight_settings_from_args",
           "print_result", "replan_settings_from_args", "run_check", "run_stream", "run_until_signalled"]
