"""The Zenoh key space of the product, in one place. Documented in ``docs/runtime.md``.

Payloads are JSON (UTF-8) unless a key says otherwise; times are UNIX seconds (float) carried
in the payload, never taken from Zenoh timestamps.
"""

from __future__ import annotations

from planner.errors import BadInput

PREFIX = "atugv"

# Planner service (queryables).
PLANNER_PLAN = f"{PREFIX}/planner/plan"  # query payload: request JSON; reply: plan JSON or {"error": ...}
PLANNER_ARCHIVE = f"{PREFIX}/planner/archive"  # get f"{PLANNER_ARCHIVE}/<plan_id>" -> archived plan
PLANNER_STORE = f"{PREFIX}/planner/store"  # query payload: a streamer's verified replan (plan JSON); reply: PlanStored


def archive_key(plan_id: str) -> str:
    return f"{PLANNER_ARCHIVE}/{plan_id}"


# Streaming (published by the streamer).
CONTROL_ARM = f"{PREFIX}/control/arm"  # {"plan_id", "t_start"}
CONTROL_ABORT = f"{PREFIX}/control/abort"  # {"reason", "abort_id", "t"}
ABORT_LATCH = f"{PREFIX}/control/latch"  # queryables: get f"{ABORT_LATCH}/**" -> each party's AbortLatch
PLAN_CORRIDOR = f"{PREFIX}/plan/corridor"  # {"corridor": [{"vertices": [[x, y], ...]}, ...]}: a streamer with --replan replans in it
REPLAN_EVENTS = f"{PREFIX}/state/replan"  # streamer: one record per replan attempt (reason, switch sample, outcome, latency)
ELBOW_SETPOINTS = f"{PREFIX}/setpoint/elbows"  # {"plan_id", "seq", "t_exec", "angles": {"i-j": rad}}
STREAM_PLAN = f"{PREFIX}/stream/plan"  # queryable of a streamer while it streams: get f"{STREAM_PLAN}/<plan_id>" -> plan JSON


def stream_plan_key(plan_id: str) -> str:
    """The plan ``plan_id`` as served by the streamer that armed it (``runtime.streaming.plan_share``)."""
    return f"{STREAM_PLAN}/{plan_id}"


def abort_latch_key(who: str) -> str:
    """The queryable of one party's abort in force: ``who`` is ``agent/<cell>``, ``gateway`` or ``service``."""
    return f"{ABORT_LATCH}/{who}"


def cell_setpoint_key(cell: int) -> str:
    """Setpoint of one powered cell: {"plan_id", "seq", "t_exec", "p", "v", "a"} (m, m/s, m/s^2)."""
    return f"{PREFIX}/setpoint/cell/{cell}"


# Measurements and states.
SIM_RESET = f"{PREFIX}/sim/reset"  # query: {"pose": {...}} -> {"positions": {"cell": [x, y]}, "elbows": ...}
ELBOW_STATE = f"{PREFIX}/state/elbows"  # gateway: {"t", "angles": {"i-j": rad}, "ok": bool}
GATEWAY_STATUS = f"{PREFIX}/state/gateway"  # gateway: {"t", "state", "message"}


def agent_state_key(cell: int) -> str:
    return f"{PREFIX}/state/agent/{cell}"


def mocap_pose_key(cell: int) -> str:
    """Motion-capture pose of one cell (simulator profile): {"t", "p": [x, y], "yaw"}."""
    return f"{PREFIX}/mocap/cell/{cell}"


def sim_command_key(cell: int) -> str:
    """Velocity command to the simulated robot of one cell: {"t", "v": [vx, vy]} (world frame)."""
    return f"{PREFIX}/sim/cmd/{cell}"


# Liveliness tokens.
ALIVE_PREFIX = f"{PREFIX}/alive"
ALIVE_GATEWAY = f"{ALIVE_PREFIX}/gateway"
ALIVE_PLANNER = f"{ALIVE_PREFIX}/planner"  # the planner service, declared once it is ready to serve
ALIVE_STREAMER = f"{ALIVE_PREFIX}/streamer"  # a streamer while it runs a plan


def alive_agent_key(cell: int) -> str:
    return f"{ALIVE_PREFIX}/agent/{cell}"


def link_name(i: int, j: int) -> str:
    """Name of the link from interior cell ``i`` to its neighbour ``j``, as in plan files."""
    return f"{i}-{j}"


# ROS 2 topics (zenoh-bridge-ros2dds key format; rmw_zenoh adds domain, type and hash: runtime.vehicle.ros2_profile)
def topic_key(namespace: str, name: str) -> str:
    """Zenoh key of the ROS topic ``/<namespace>/<name>`` under zenoh-bridge-ros2dds."""
    parts = [p for p in f"{namespace}/{name}".split("/") if p]
    if not parts:
        raise BadInput(f"ros2 topic: empty name (namespace '{namespace}', topic '{name}')")
    for p in parts:
        if any(ch in p for ch in "*$?#"):
            raise BadInput(f"ros2 topic: '{namespace}/{name}': '{p}' is not a valid name segment")
    return "/".join(parts)
