"""The secure router's access control (docs/runtime.md, "Secure configuration"), generated
from the key space (``runtime.keys``) for any number of powered cells.

Default deny; rules are checked at the router on what each client sends it (ingress) and on
what it forwards (egress). Every authenticated identity may subscribe to and receive
``atugv/**``; each identity may publish only its own keys:

- ``streamer``: setpoints, arm, abort, replan records, its token, the queryable of the plans it
  armed (``atugv/stream/plan/**``, ``runtime.streaming.plan_share``); queries the planner and the
  simulator reset; stores its replans in the planner's archive (``atugv/planner/store``); with ``planner``, new corridors for a replanning streamer (``atugv/plan/corridor``);
- ``planner``: the planner's queryables and replies, its token;
- ``gateway``: elbow state and gateway status, its token;
- ``sim``: motion capture, the reset queryable; in the ROS 2 profile every robot's pose and
  the subscriptions to every robot's ``cmd_vel``;
- ``agent<c>`` (per powered cell ``c``): its state, its simulator command and token, and in
  the ROS 2 profile the ``cmd_vel`` of its own robot (put) and its robot's pose (subscribe);
- ``robot<c>``: the robot's own zenoh-bridge-ros2dds (or rmw_zenoh router): its pose (put),
  its ``cmd_vel`` (subscribe), rmw_zenoh graph tokens of any node in its namespace;
- ``monitor``: nothing; may query the planner and the streamer's armed plans (``atugv view``,
  ``atugv record``).

Every identity may ask for the aborts in force (``atugv/control/latch/**``); agents, the gateway
and the planner answer for themselves (``runtime.abort.LatchKeeper``).

ROS 2 keys are covered in both formats: zenoh-bridge-ros2dds (``<ns>/cmd_vel``) and rmw_zenoh
(``<domain>/<ns>/cmd_vel/<type>/<hash>``), with ``<ns>`` from ``namespace_format`` (``{cell}``
substituted). rmw_zenoh's graph tokens (``@ros2_lv/**``) may be watched by everyone; each
agent declares only those of its node ``atugv_agent_<c>`` in its robot's namespace, the
simulator those of ``/atugv_sim``. Subjects bind a user name **and** a certificate common name.
"""

from __future__ import annotations

from typing import Any, Sequence

from planner.errors import BadInput
from runtime import keys
from runtime.keys import topic_key

FIXED_IDENTITIES = ("planner", "streamer", "gateway", "sim", "monitor")
DEFAULT_CELLS = 4
DEFAULT_NAMESPACE_FORMAT = "robot{cell}"  # the ROS 2 namespace of powered cell {cell}


def agent_identity(cell: int) -> str:
    return f"agent{cell}"


def robot_identity(cell: int) -> str:
    """The identity of powered cell ``cell``'s robot-side bridge (zenoh-bridge-ros2dds)."""
    return f"robot{cell}"


def identities(cells: Sequence[int]) -> list[str]:
    """Every client identity of a vehicle with these powered cells."""
    return [*FIXED_IDENTITIES, *(agent_identity(c) for c in cells), *(robot_identity(c) for c in cells)]


def ros2_topic_keys(namespace: str, name: str) -> list[str]:
    """Key expressions of ROS topic ``/<namespace>/<name>`` in both key formats: the bridge's
    ``ns/name`` and rmw_zenoh's ``<domain>/ns/name/<type>/<hash>``."""
    base = topic_key(namespace, name)
    return [base, f"*/{base}/**"]


def namespace_of(namespace_format: str, cell: int) -> str:
    try:
        return namespace_format.format(cell=cell)
    except (KeyError, IndexError, ValueError) as exc:
        raise BadInput(f"--ros2-namespace: '{namespace_format}': only {{cell}} may be substituted ({exc})") from None


GRAPH = "@ros2_lv/**"  # rmw_zenoh's graph liveliness tokens (runtime.vehicle.ros2_graph)


def graph_tokens(namespace: str, node: str = "**") -> list[str]:
    """Key expressions of rmw_zenoh graph tokens of node ``node`` (any: ``**``) in ROS namespace
    ``namespace`` (mangled: ``robot1`` -> ``%robot1``), any domain, session, ids, kind, enclave."""
    parts = [p for p in namespace.split("/") if p]
    mangled = "%" + "%".join(parts) if parts else "%"
    head = f"@ros2_lv/*/*/*/*/*/*/{mangled}"
    return [f"{head}/**"] if node == "**" else [f"{head}/{node}", f"{head}/{node}/**"]


def _rule(rid: str, messages: Sequence[str], key_exprs: Sequence[str], flow: str = "ingress") -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(key_exprs)}


def access_control(cells: Sequence[int], namespace_format: str = DEFAULT_NAMESPACE_FORMAT) -> dict[str, Any]:
    """The ``access_control`` section of the router's configuration for powered cells ``cells``."""
    cells = list(cells)
    if not cells or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cells) or len(set(cells)) != len(cells):
        raise BadInput(f"--cells: powered cell ids must be distinct integers >= 1, got {cells}")
    ns = {c: namespace_of(namespace_format, c) for c in cells}
    cmd_vel = {c: ros2_topic_keys(ns[c], "cmd_vel") for c in cells}
    pose = {c: ros2_topic_keys(ns[c], "pose") for c in cells}
    ros2_all = [k for c in cells for k in (*cmd_vel[c], *pose[c])]
    atugv = f"{keys.PREFIX}/**"
    rules = [
        _rule("subscribe", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], [atugv]),
        _rule("deliver", ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
                          "declare_liveliness_subscriber", "liveliness_query"], [atugv], "egress"),
        _rule("deliver ros2", ["put", "delete", "declare_subscriber"], ros2_all, "egress"),
        _rule("ros2 graph", ["declare_liveliness_subscriber", "liveliness_query"], [GRAPH]),
        _rule("deliver ros2 graph", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query", "reply"], [GRAPH], "egress"),
        _rule("query planner", ["query"], [keys.PLANNER_PLAN, f"{keys.PLANNER_ARCHIVE}/**"]),
        _rule("store plans", ["query"], [keys.PLANNER_STORE]),
        _rule("query latch", ["query"], [f"{keys.ABORT_LATCH}/**"]),
        _rule("planner latch", ["declare_queryable", "reply"], [keys.abort_latch_key("service")]),
        _rule("gateway latch", ["declare_queryable", "reply"], [keys.abort_latch_key("gateway")]),
        _rule("query sim", ["query"], [keys.SIM_RESET]),
        _rule("stream", ["put"], [f"{keys.PREFIX}/setpoint/**", f"{keys.PREFIX}/control/**", keys.REPLAN_EVENTS]),
        _rule("corridor", ["put"], [keys.PLAN_CORRIDOR]),
        _rule("streamer token", ["liveliness_token"], [keys.ALIVE_STREAMER]),
        _rule("stream plan", ["declare_queryable", "reply"], [f"{keys.STREAM_PLAN}/**"]),
        _rule("query stream plan", ["query"], [f"{keys.STREAM_PLAN}/**"]),
        _rule("serve", ["declare_queryable", "reply"], [f"{keys.PREFIX}/planner/**"]),
        _rule("planner token", ["liveliness_token"], [keys.ALIVE_PLANNER]),
        _rule("gateway state", ["put"], [keys.ELBOW_STATE, keys.GATEWAY_STATUS]),
        _rule("gateway token", ["liveliness_token"], [keys.ALIVE_GATEWAY]),
        _rule("mocap", ["put"], [f"{keys.PREFIX}/mocap/**"]),
        _rule("sim reset", ["declare_queryable", "reply"], [keys.SIM_RESET]),
        _rule("sim ros2 poses", ["put"], [k for c in cells for k in pose[c]]),
        _rule("sim ros2 commands", ["declare_subscriber"], [k for c in cells for k in cmd_vel[c]]),
        _rule("sim graph", ["liveliness_token"], graph_tokens("", "atugv_sim")),
    ]
    policies = [
        {"id": "everyone", "rules": ["subscribe", "deliver", "deliver ros2", "ros2 graph", "deliver ros2 graph", "query latch"],
         "subjects": identities(cells)},
        {"id": "planner clients", "rules": ["query planner"], "subjects": ["streamer", "monitor"]},
        {"id": "sim clients", "rules": ["query sim"], "subjects": ["streamer", "monitor"]},
        {"id": "streamer", "rules": ["stream", "streamer token", "stream plan", "store plans"], "subjects": ["streamer"]},
        {"id": "stream plan clients", "rules": ["query stream plan"], "subjects": ["streamer", "monitor"]},
        {"id": "corridor updates", "rules": ["corridor"], "subjects": ["streamer", "planner"]},
        {"id": "planner", "rules": ["serve", "planner token", "planner latch"], "subjects": ["planner"]},
        {"id": "gateway", "rules": ["gateway state", "gateway token", "gateway latch"], "subjects": ["gateway"]},
        {"id": "sim", "rules": ["mocap", "sim reset", "sim ros2 poses", "sim ros2 commands", "sim graph"], "subjects": ["sim"]},
    ]
    for c in cells:
        a, r = agent_identity(c), robot_identity(c)
        rules += [
            _rule(f"{a} own", ["put"], [keys.agent_state_key(c), keys.sim_command_key(c)]),
            _rule(f"{a} latch", ["declare_queryable", "reply"], [keys.abort_latch_key(f"agent/{c}")]),
            _rule(f"{a} token", ["liveliness_token"], [keys.alive_agent_key(c)]),
            _rule(f"{a} ros2 command", ["put"], cmd_vel[c]),
            _rule(f"{a} ros2 pose", ["declare_subscriber"], pose[c]),
            _rule(f"{r} ros2 pose", ["put"], pose[c]),
            _rule(f"{r} ros2 command", ["declare_subscriber"], cmd_vel[c]),
            _rule(f"{a} graph", ["liveliness_token"], graph_tokens(ns[c], f"atugv_agent_{c}")),
            _rule(f"{r} graph", ["liveliness_token"], graph_tokens(ns[c])),
        ]
        policies += [
            {"id": a, "rules": [f"{a} own", f"{a} latch", f"{a} token", f"{a} ros2 command", f"{a} ros2 pose", f"{a} graph"],
             "subjects": [a]},
            {"id": r, "rules": [f"{r} ros2 pose", f"{r} ros2 command", f"{r} graph"], "subjects": [r]},
        ]
    subjects = [{"id": i, "usernames": [i], "cert_common_names": [i]} for i in identities(cells)]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


__all__ = ["DEFAULT_CELLS", "DEFAULT_NAMESPACE_FORMAT", "FIXED_IDENTITIES", "GRAPH", "access_control", "agent_identity",
           "graph_tokens", "identities", "robot_identity", "ros2_topic_keys"]
