"""``atugv record -o RUN.mcap``: record any run from its Zenoh traffic until Ctrl-C or SIGTERM.

The same file as the demo's ``run.mcap`` (``runtime.observe.runlog``): every ``atugv/**`` message in
JSON, the Foxglove scene, and with ``--ros2`` the robots' ROS 2 CDR topics. The plan of the
scene comes from ``--plan`` or, when a plan is armed, from the streamer that armed it or the
service's archive (``runtime.streaming.plan_share``). Written under a temporary name (kill-safe,
``recover_runlog``; ``--recover`` finishes such a file) and renamed on a clean stop; what it
then prints is counted in the finished file (its summary statistics), per scene topic. A write that fails (a full disk) is said at once and stops the
recording: the whole records written so far are ended and put at ``-o`` (exit 2). Exit
codes: 0 recorded (or recovered), 2 bad input (output not writable, bad plan or flags,
nothing to recover) or a failed write.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any


def run_record(args: Any) -> int:
    from planner.atomic import check_writable
    from planner.documents.plan_document import read_plan
    from planner.errors import one_line
    from runtime.observe.runlog import RunLogger
    from runtime.termination import wait_for_termination
    from runtime.vehicle.ros2_profile import settings_from_args as ros2_settings_from_args
    from runtime.zenoh_bridge import observer_settings_from_args, open_session

    out = check_writable(args.out)
    if getattr(args, "recover", False):
        return _recover(out)
    plan = read_plan(args.plan) if args.plan is not None else None
    ros2 = ros2_settings_from_args(args) if args.ros2 else None
    stop = threading.Event()

    def failed(exc: BaseException) -> None:  # the writer thread: say so at once, stop
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else one_line(str(exc))
        print(f"atugv record: error: cannot write {logger.tmp}: {why}; stopping", file=sys.stderr, flush=True)
        stop.set()

    with open_session(observer_settings_from_args(args)) as session:
        logger = RunLogger(session, out, key_expr=args.key_expr, ros2=ros2, on_error=failed)
        logger.start()  # (after the assignment: ``failed`` names its file)
        try:
            if plan is not None:
                logger.set_plan(plan)
            early = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
            try:  # a signal right after the line below (a niced process may wait there) still stops it cleanly
                print(f"atugv record: recording {args.key_expr}{' and the ROS 2 topics' if ros2 else ''} to {out}; Ctrl-C to stop",
                      file=sys.stderr, flush=True)
                wait_for_termination(stop)
            finally:
                for sig, h in early.items():
                    signal.signal(sig, h)
        finally:
            logger.close()
    print(f"atugv record: {file_summary(out)}" + (f" ({logger.skipped} undecodable payloads left out)" if logger.skipped else ""),
          file=sys.stderr, flush=True)
    return 0


def _recover(out: Any) -> int:
    from planner.errors import BadInput
    from runtime.observe.runlog import partial_runlogs, recover_runlog

    kept = recover_runlog(out)
    if kept is None:
        why = "it exists" if out.exists() else f"no partial file .{out.name}.*.tmp beside it"
        if partial_runlogs(out) and out.exists():
            why += " (move it away to recover the partial file beside it)"
        raise BadInput(f"--recover: nothing to recover for {out}: {why}")
    print(f"atugv record: recovered {kept} messages into {out}", file=sys.stderr, flush=True)
    return 0


def file_summary(path: Any) -> str:
    """What the finished run log ``path`` holds: its messages, its scene messages per topic,
    and a note when it has no ``/scene/*`` (no plan was known to draw the vehicle)."""
    from planner.views.scene import TOPIC_SCHEMAS
    from runtime.observe.runlog import channel_counts

    counts = channel_counts(path)
    scene = {t: counts[t] for t in TOPIC_SCHEMAS if counts.get(t)}
    raw = sum(n for t, n in counts.items() if t not in TOPIC_SCHEMAS)
    text = f"{raw} messages and {sum(scene.values())} scene messages in {path}"
    if scene:
        text += " (" + ", ".join(f"{t} {n}" for t, n in scene.items()) + ")"
    if not any(t.startswith("/scene/") for t in scene):
        text += "; no /scene/*: no plan was known (none armed while recording, or its plan could not be fetched: --plan)"
    return text


__all__ = ["file_summary", "run_record"]
