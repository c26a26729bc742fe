"""``atugv sim --reset SCENARIO|POSE``: put the running simulator's vehicle at rest at a pose, and
confirm that it is there.

1. The query is sent once this session knows the simulator's reset queryable (a querier's
   matching status on ``keys.SIM_RESET``, waited up to ``wait_s``): a fresh session does not
   know the remote queryables at once, and a query sent then went unanswered ("no reply", 1
   of 3 tries in issue 20).
2. The simulator applies the reset between two physics steps (``Simulator.reset``), publishes
   the motion capture of the new positions and replies with every cell's true position (the
   unpowered cells where the gateway's elbows place them when a gateway is alive).
3. Then every cell's motion capture received after the reply must be within ``tolerance_m``
   of its replied position (the mean of ``CONFIRM_SAMPLES`` poses): the answer means the
   vehicle is where the next command (a pre-flight, a goto) will measure it.

Every failure is a ``SimResetFailed`` (exit 4) naming the simulator; a bad pose is the
simulator's ``bad_request`` (exit 2). Units: m, s.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.errors import SolverFailure
from planner.formats.tables import PoseTable
from runtime import keys

CONFIRM_SAMPLES = 3  # poses of each cell, received after the reply, whose mean must be there


class SimResetFailed(SolverFailure):
    """No simulator answered the reset, or the vehicle was not measured there (exit code 4)."""


@dataclass(frozen=True)
class ResetSettings:
    """``wait_s``: how long to wait for the simulator's queryable to be known and for its
    reply; ``confirm_s``: for the motion capture to show the vehicle there; ``tolerance_m``:
    how far (m) a cell's measured mean may be from its replied position (the pre-flight's
    default start tolerance)."""

    wait_s: float = 5.0
    confirm_s: float = 3.0
    tolerance_m: float = 0.05


HINT = "is `atugv sim` running and reachable?"


def request_reset(session: Any, pose: Any, *, timeout: float = 5.0) -> Any:
    """Ask the running simulator to put its vehicle at rest at ``pose`` (a ``PoseTable``), once
    its queryable is known here; its ``SimResetReply``, or the typed error it answered."""
    from runtime.client import one_reply
    from runtime.wire import SimReset, SimResetReply
    from runtime.zenoh_bridge import wait_matched

    querier = session.declare_querier(keys.SIM_RESET, timeout=timeout)
    try:
        if not wait_matched(querier, timeout):
            raise SimResetFailed(f"simulator: no reset queryable ({keys.SIM_RESET}) seen within {timeout:g} s ({HINT})")
        replies = querier.get(payload=SimReset(pose).to_bytes())
        return SimResetReply.from_bytes(one_reply(replies, "simulator", HINT))
    finally:
        querier.undeclare()


def reset_and_confirm(session: Any, pose: Any, settings: ResetSettings = ResetSettings()) -> Any:
    """``request_reset``, then wait until the motion capture shows every cell at its replied
    position (``SimResetFailed`` naming the farthest cell otherwise); the reply."""
    from runtime.vehicle.measured_state import MocapCache

    with MocapCache(session) as mocap:  # subscribed before the query: it hears the first poses after the reply
        reply = request_reset(session, pose, timeout=settings.wait_s)
        replied = mocap.now()
        want = {int(c): p for c, p in reply.positions.items()}

        def off() -> dict[int, float | None]:
            out: dict[int, float | None] = {}
            for c, (x, y) in want.items():
                after = [p.p for t, p in mocap.history(c) if t >= replied][-CONFIRM_SAMPLES:]
                if len(after) < CONFIRM_SAMPLES:
                    out[c] = None
                else:
                    out[c] = math.dist((sum(q[0] for q in after) / len(after), sum(q[1] for q in after) / len(after)), (x, y))
            return out

        if not mocap.wait(lambda: all(d is not None and d <= settings.tolerance_m for d in off().values()), settings.confirm_s):
            dist = off()
            silent = [c for c, d in dist.items() if d is None]
            if silent:
                raise SimResetFailed(f"simulator: reset answered, but no motion capture of cell {silent[0]} "
                                     f"({keys.mocap_pose_key(silent[0])}) within {settings.confirm_s:g} s after it")
            c = max(dist, key=lambda k: dist[k] or 0.0)
            raise SimResetFailed(f"simulator: reset answered, but cell {c} is measured {dist[c]:.3f} m from its reset "
                                 f"position ({want[c][0]:.3f}, {want[c][1]:.3f}) {settings.confirm_s:g} s later "
                                 f"(tolerance {settings.tolerance_m:g} m)")
    return reply


def reset_pose_of(spec: str) -> PoseTable:
    """The pose a ``--reset`` SPEC names: a scenario's (or request file's) start, or a pose file."""
    from planner.configs import scenario_path
    from planner.formats.schema import load_table_file
    from planner.request.parse import load_request
    from planner.typed import convert

    path = Path(spec)
    if not path.exists():
        path = scenario_path(spec)
    table = load_table_file(path)
    if isinstance(table, dict) and ("corridor" in table or "vehicle" in table):
        return convert(load_request(path).start.to_dict(), PoseTable, f"scenario {spec}: start", root_only=True)
    return convert(table, PoseTable, f"pose {spec}", root_only=True)


def run_reset(args: Any) -> int:
    """``atugv sim --reset SCENARIO|POSE``: 0 reset and measured there; 2 a bad pose; 4 no
    simulator answered or the vehicle was not measured there."""
    import dataclasses

    from runtime.zenoh_bridge import DEFAULT_CONNECT_TIMEOUT_S, open_session, settings_from_args

    pose = reset_pose_of(args.reset)
    zs = settings_from_args(args)  # a one-shot command: bounded connect by default
    if zs.connect_timeout_s is None:
        zs = dataclasses.replace(zs, connect_timeout_s=DEFAULT_CONNECT_TIMEOUT_S)
    t0 = time.monotonic()
    with open_session(zs) as session:
        reply = reset_and_confirm(session, pose)
    where = ", ".join(f"{c}: ({x:.3f}, {y:.3f})" for c, (x, y) in reply.positions.items())
    print(f"atugv sim: reset to {args.reset} (elbows: {reply.elbows}), measured there after {time.monotonic() - t0:.2f} s: "
          f"{where}", file=sys.stderr, flush=True)
    return 0


__all__ = ["CONFIRM_SAMPLES", "ResetSettings", "SimResetFailed", "request_reset", "reset_and_confirm", "run_reset"]
