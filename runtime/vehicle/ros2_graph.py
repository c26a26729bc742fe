"""rmw_zenoh's ROS 2 graph liveliness tokens for atugv's ROS 2 endpoints (``--ros2-keys rmw_zenoh``),
so that ``ros2 node list`` / ``ros2 topic list`` / ``ros2 topic info`` over rmw_zenoh show them.

The format is that of rmw_zenoh's design document (``ros2/rmw_zenoh:docs/design.md``, "Graph
Cache", read at commit ``2feea92b2e423b74ae2a4c0171c56ac851db45af``; ``DESIGN_DOC``)::

    @ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/NN/<mangled_enclave>/<mangled_namespace>/<node_name>
    @ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<MP|MS>/<mangled_enclave>/<mangled_namespace>/<node_name>/
        <mangled_qualified_name>/<type_name>/<type_hash>/<qos>

A mangled name has each ``/`` replaced by ``%`` (the root namespace and an unset enclave: ``%``);
``<session_id>`` is the Zenoh session id; node and entity ids are one counter per process (a
context) from 0; ``<type_name>`` is the DDS name (``geometry_msgs::msg::dds_::Twist_``),
``<type_hash>`` the REP-2016 ``RIHS01_`` hash, ``<qos>`` rmw_zenoh's compact QoS
(``qos_to_keyexpr``): ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan
s>,<ns>:<liveliness>,<lease s>,<ns>``, each value left empty where it equals rmw_zenoh's default
(reliable, volatile, keep last 42, infinite durations, automatic liveliness). Ours are reliable,
volatile, keep last 10: ``::,10:,:,:,,`` (the document's own examples).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Literal

from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, Ros2Settings, dds_type_name, type_hash

DESIGN_DOC = "ros2/rmw_zenoh:docs/design.md @ 2feea92b2e423b74ae2a4c0171c56ac851db45af"
ADMIN_SPACE = "@ros2_lv"

# rmw/types.h enum values
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
# rmw_zenoh_cpp's default profile (src/detail/qos.cpp): what the compact QoS leaves out
_DEFAULT = {"reliability": RELIABLE, "durability": VOLATILE, "history": KEEP_LAST, "depth": 42}

_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class Qos:
    """The QoS an endpoint announces (rmw/types.h enum values; depth in messages)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's compact form; deadline, lifespan and lease are the defaults (infinite)."""
        def f(name: str) -> str:
            v = getattr(self, name)
            return "" if v == _DEFAULT[name] else str(v)

        return f"{f('reliability')}:{f('durability')}:{f('history')},{f('depth')}:,:,:,,"


def mangle(name: str) -> str:
    """``/robot1/cmd_vel`` -> ``%robot1%cmd_vel``; the root ``/`` and the empty name -> ``%``."""
    return name.replace("/", "%") if name not in ("", "/") else "%"


@dataclass(frozen=True)
class Endpoint:
    """A publisher (``MP``) or subscription (``MS``) of the fully qualified ``topic``."""

    kind: Literal["MP", "MS"]
    topic: str
    msgtype: str
    qos: Qos = Qos()


@dataclass(frozen=True)
class GraphNode:
    """One ROS 2 node of a process: its namespace (``/robot1``, or ``/``), name and endpoints.
    Ids: the node ``node_id``, its endpoints the next ones, in order."""

    name: str
    namespace: str
    endpoints: tuple[Endpoint, ...]
    node_id: int = 0
    enclave: str = "/"

    def __post_init__(self) -> None:
        if not _NODE_NAME.fullmatch(self.name):
            raise ValueError(f"ros2 node name {self.name!r}: letters, digits and '_', not starting with a digit")
        if not self.namespace.startswith("/"):
            raise ValueError(f"ros2 namespace {self.namespace!r}: must start with '/'")

    def tokens(self, domain_id: int, session_id: str) -> list[str]:
        """The node's token, then one per endpoint."""
        head = f"{ADMIN_SPACE}/{domain_id}/{session_id}/{self.node_id}"
        tail = f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}"
        out = [f"{head}/{self.node_id}/NN/{tail}"]
        for k, ep in enumerate(self.endpoints, start=self.node_id + 1):
            out.append(f"{head}/{k}/{ep.kind}/{tail}/{mangle(ep.topic)}/{dds_type_name(ep.msgtype)}/"
                       f"{type_hash(ep.msgtype)}/{ep.qos.keyexpr()}")
        return out


def _qualified(namespace: str, name: str) -> str:
    return "/" + "/".join(p for p in f"{namespace}/{name}".split("/") if p)


def agent_node(settings: Ros2Settings, cell: int) -> GraphNode:
    """The agent of ``cell``: node ``atugv_agent_<cell>`` in the robot's namespace, publishing
    its ``cmd_vel`` (Twist) and subscribing its ``pose`` (PoseStamped)."""
    ns = settings.namespace(cell)
    return GraphNode(f"atugv_agent_{cell}", _qualified(ns, ""),
                     (Endpoint("MP", _qualified(ns, "cmd_vel"), TWIST), Endpoint("MS", _qualified(ns, "pose"), POSE_STAMPED)))


def sim_node(settings: Ros2Settings, cells: tuple[int, ...]) -> GraphNode:
    """The simulator, standing in for the robots' drivers: node ``/atugv_sim`` publishing each
    robot's ``pose`` and subscribing its ``cmd_vel``."""
    eps: list[Endpoint] = []
    for c in cells:
        ns = settings.namespace(c)
        eps += [Endpoint("MP", _qualified(ns, "pose"), POSE_STAMPED), Endpoint("MS", _qualified(ns, "cmd_vel"), TWIST)]
    return GraphNode("atugv_sim", "/", tuple(eps))


class GraphTokens:
    """The tokens of ``node`` declared on ``session`` (domain from ``settings``); ``close()``."""

    def __init__(self, session: Any, settings: Ros2Settings, node: GraphNode) -> None:
        self.keys = node.tokens(settings.domain_id, str(session.info.zid()))
        self._tokens = [session.liveliness().declare_token(k) for k in self.keys]

    def close(self) -> None:
        for t in self._tokens:
            t.undeclare()
        self._tokens = []


def declare_graph(session: Any, settings: Ros2Settings | None, node: GraphNode) -> GraphTokens | None:
    """The graph tokens of ``node`` with ``--ros2-keys rmw_zenoh``; None otherwise (with
    zenoh-bridge-ros2dds the bridge announces the ROS graph on DDS itself)."""
    if settings is None or settings.key_format != "rmw_zenoh":
        return None
    return GraphTokens(session, settings, node)


__all__ = ["ADMIN_SPACE", "DESIGN_DOC", "Endpoint", "GraphNode", "GraphTokens", "Qos", "agent_node", "declare_graph",
           "mangle", "sim_node"]
