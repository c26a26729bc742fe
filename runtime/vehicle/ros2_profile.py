"""The ROS 2 I/O profile (agent and simulator): CDR-encoded ``geometry_msgs`` over Zenoh.

A ROSMASTER X3 running its stock ROS 2 driver is driven with ``geometry_msgs/msg/Twist`` on
``/<namespace>/cmd_vel`` (body frame: x forward, y left, m/s) and its measured pose is read as
``geometry_msgs/msg/PoseStamped`` on ``/<namespace>/pose`` (world frame, m; yaw from the
quaternion; stamp in UNIX s). The namespace of cell ``c`` is ``Ros2Settings.namespace_format``
with ``{cell}`` replaced (default ``robot{cell}``). Two Zenoh key formats (``--ros2-keys``):

- ``bridge`` (zenoh-bridge-ros2dds, any ROS 2 distribution on DDS): the topic ``/ns/cmd_vel``
  is the key ``ns/cmd_vel`` (no leading or trailing slash); the bridge's own ``namespace``
  option (``-n robot1``) prefixes every key of that robot, so a robot whose driver publishes
  ``/cmd_vel`` gets ``robot1/cmd_vel``;
- ``rmw_zenoh`` (ROS 2 Jazzy/Kilted with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``, no bridge): the
  key is ``<domain>/<ns>/cmd_vel/geometry_msgs::msg::dds_::Twist_/<RIHS01 type hash>``, and
  every publication carries rmw_zenoh's attachment (sequence number, source time stamp in ns,
  a 16-byte publisher gid). Subscriptions match any type hash. The agents and the simulator
  declare rmw_zenoh's graph liveliness tokens (``runtime.vehicle.ros2_graph``), so ``ros2 node
  list`` / ``ros2 topic list`` over rmw_zenoh show these endpoints.

Both carry the CDR bytes (with their 4-byte encapsulation header) as the payload. Messages are
(de)serialized with ``rosbags`` (``Stores.ROS2_HUMBLE``; Twist and PoseStamped are the same in
Jazzy and Kilted).
"""

from __future__ import annotations

import itertools
import math
import os
import re
import struct
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from planner.errors import BadInput
from runtime.keys import topic_key

TWIST = "geometry_msgs/msg/Twist"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Humble type store of ``rosbags`` (built once per process, read-only)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


KEY_FORMATS = ("bridge", "rmw_zenoh")


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh's key segment)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@lru_cache(maxsize=8)
def type_hash(msgtype: str) -> str:
    """The REP-2016 type hash (``RIHS01_<sha256>``) of ``msgtype``."""
    return str(typestore().hash_rihs01(msgtype))


@lru_cache(maxsize=8)
def msg_definition(msgtype: str) -> str:
    """The ``ros2msg`` schema text of ``msgtype`` with its dependencies (MCAP's format)."""
    return str(typestore().generate_msgdef(msgtype, ros_version=2)[0])


@dataclass(frozen=True)
class Ros2Settings:
    """ROS 2 profile settings shared by ``atugv agent``, ``sim``, ``record`` and ``view`` (the only
    source of their defaults): the namespace of cell ``{cell}``, the key format (one of
    ``KEY_FORMATS``) and, for ``rmw_zenoh``, the ROS domain id."""

    namespace_format: str = "robot{cell}"
    key_format: str = "bridge"
    domain_id: int = 0

    def __post_init__(self) -> None:
        if self.key_format not in KEY_FORMATS:
            raise BadInput(f"--ros2-keys: '{self.key_format}' is not one of: {', '.join(KEY_FORMATS)}")
        if not (isinstance(self.domain_id, int) and 0 <= self.domain_id <= 232):
            raise BadInput(f"--ros-domain-id: must be an integer in 0..232, got {self.domain_id!r}")
        try:
            self.namespace_format.format(cell=1)
        except (KeyError, IndexError, ValueError) as exc:
            raise BadInput(f"--namespace: '{self.namespace_format}': only {{cell}} may be substituted ({exc})") from None

    def namespace(self, cell: int) -> str:
        return self.namespace_format.format(cell=cell)

    def key(self, namespace: str, name: str, msgtype: str) -> str:
        """The Zenoh key of topic ``/<namespace>/<name>`` of type ``msgtype``."""
        base = topic_key(namespace, name)
        if self.key_format == "bridge":
            return base
        return f"{self.domain_id}/{base}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"

    def subscription(self, namespace: str, name: str, msgtype: str) -> str:
        """The key expression to subscribe to that topic (rmw_zenoh: any type hash)."""
        base = topic_key(namespace, name)
        if self.key_format == "bridge":
            return base
        return f"{self.domain_id}/{base}/{dds_type_name(msgtype)}/*"

    def any_namespace(self, name: str, msgtype: str) -> str:
        """A key expression matching topic ``name`` in every namespace (the recorder's)."""
        if self.key_format == "bridge":
            return f"**/{name}"
        return f"{self.domain_id}/**/{name}/{dds_type_name(msgtype)}/*"

    def namespace_of(self, key: str, name: str, msgtype: str) -> str | None:
        """The namespace of key ``key`` of topic ``name`` (``msgtype``), or None if it is not one."""
        if self.key_format == "rmw_zenoh":
            prefix, suffix = f"{self.domain_id}/", f"/{name}/{dds_type_name(msgtype)}/"
            if not key.startswith(prefix) or suffix not in key:
                return None
            return key[len(prefix):key.rindex(suffix)]
        if not key.endswith(f"/{name}"):
            return None
        return key[: -len(name) - 1]

    def cell_of(self, key: str, name: str, msgtype: str) -> int | None:
        """The cell whose namespace (``namespace_format``) key ``key`` of topic ``name`` is in, or None."""
        ns = self.namespace_of(key, name, msgtype)
        if ns is None:
            return None
        pattern = re.escape(topic_key(self.namespace_format, "x")[:-2]).replace(re.escape("{cell}"), "([0-9]+)")
        m = re.fullmatch(pattern, ns)
        return int(m.group(1)) if m else None


def add_ros2_arguments(parser: Any, *, namespace: bool = True) -> None:
    """The ROS 2 profile's flags (defaults from ``Ros2Settings``)."""
    d = Ros2Settings()
    if namespace:
        parser.add_argument("--namespace", default=None, metavar="NS",
                            help=f"ROS 2 namespace of the robot, '{{cell}}' is replaced by the cell id (default {d.namespace_format})")
    parser.add_argument("--ros2-keys", choices=KEY_FORMATS, default=d.key_format,
                        help=f"Zenoh key format of the ROS 2 topics: zenoh-bridge-ros2dds or rmw_zenoh (default {d.key_format})")
    parser.add_argument("--ros-domain-id", type=int, default=d.domain_id, metavar="N",
                        help=f"ROS_DOMAIN_ID, the first key segment with --ros2-keys rmw_zenoh (default {d.domain_id})")


def settings_from_args(args: Any) -> Ros2Settings:
    d = Ros2Settings()
    ns = getattr(args, "namespace", None)
    return Ros2Settings(namespace_format=d.namespace_format if ns is None else ns,
                        key_format=getattr(args, "ros2_keys", None) or d.key_format,
                        domain_id=int(getattr(args, "ros_domain_id", None) or d.domain_id))


def rmw_zenoh_attachment(sequence: int, t_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment (zenoh-ext serialization): int64 sequence number, int64 source
    time stamp (ns), the 16-byte gid with its length (LEB128, one byte)."""
    if len(gid) != 16:
        raise ValueError("gid: 16 bytes")
    return struct.pack("<qqB", sequence, t_ns, 16) + gid


@dataclass
class Ros2Publisher:
    """A publisher of one ROS 2 topic in either key format; with ``rmw_zenoh`` each ``put``
    carries the attachment (a sequence number from 1, the time, this publisher's gid)."""

    publisher: Any
    key_format: str
    gid: bytes = field(default_factory=lambda: os.urandom(16))
    _seq: Any = field(default_factory=lambda: itertools.count(1))

    def put(self, payload: bytes) -> None:
        if self.key_format == "rmw_zenoh":
            self.publisher.put(payload, attachment=rmw_zenoh_attachment(next(self._seq), time.time_ns(), self.gid))
        else:
            self.publisher.put(payload)

    def undeclare(self) -> None:
        self.publisher.undeclare()


def world_to_body(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """Rotate a world-frame vector by -yaw (rad) into the robot's body frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx + s * vy, -s * vx + c * vy


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rad) of a unit quaternion: rotation about z."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def encode_twist(vx: float, vy: float, wz: float = 0.0) -> bytes:
    """CDR bytes of a Twist with linear (vx, vy, 0) m/s and angular (0, 0, wz) rad/s."""
    ts = typestore()
    vec = ts.types["geometry_msgs/msg/Vector3"]
    msg = ts.types[TWIST](linear=vec(x=float(vx), y=float(vy), z=0.0), angular=vec(x=0.0, y=0.0, z=float(wz)))
    return bytes(ts.serialize_cdr(msg, TWIST))


def decode_twist(payload: bytes) -> tuple[float, float, float]:
    """(vx, vy, wz) of a CDR Twist; ``BadInput`` if the bytes are not one."""
    try:
        msg = typestore().deserialize_cdr(bytes(payload), TWIST)
    except Exception as exc:  # rosbags raises several error types for malformed CDR
        raise BadInput(f"{TWIST}: cannot decode {len(payload)} bytes: {exc}") from None
    return float(msg.linear.x), float(msg.linear.y), float(msg.angular.z)


def encode_pose_stamped(t: float, x: float, y: float, yaw: float, frame_id: str = "world") -> bytes:
    """CDR bytes of a PoseStamped at UNIX time ``t`` (s), position (x, y, 0) m, heading ``yaw``."""
    ts = typestore()
    sec = math.floor(t)
    nanosec = min(int(round((t - sec) * 1e9)), 999_999_999)
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nanosec), frame_id=frame_id
    )
    pose = ts.types["geometry_msgs/msg/Pose"](
        position=ts.types["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )
    msg = ts.types[POSE_STAMPED](header=header, pose=pose)
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED))


@dataclass(frozen=True)
class PoseMeasurement:
    """A measured planar pose: UNIX time ``t`` (s), position (m), heading ``yaw`` (rad)."""

    t: float
    x: float
    y: float
    yaw: float


def decode_pose_stamped(payload: bytes) -> PoseMeasurement:
    """The planar pose of a CDR PoseStamped; ``BadInput`` if the bytes are not one."""
    try:
        msg = typestore().deserialize_cdr(bytes(payload), POSE_STAMPED)
    except Exception as exc:
        raise BadInput(f"{POSE_STAMPED}: cannot decode {len(payload)} bytes: {exc}") from None
    q = msg.pose.orientation
    values = (msg.pose.position.x, msg.pose.position.y, q.x, q.y, q.z, q.w)
    if not all(math.isfinite(v) for v in values):
        raise BadInput(f"{POSE_STAMPED}: non-finite pose {values}")
    t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return PoseMeasurement(float(t), float(msg.pose.position.x), float(msg.pose.position.y), yaw_from_quaternion(q.x, q.y, q.z, q.w))


@dataclass(frozen=True)
class Ros2Profile:
    """Agent I/O for a ROS 2 robot: pose in on ``/<ns>/pose``, body-frame Twist out on
    ``/<ns>/cmd_vel``, keys in ``settings.key_format``. The X3 driver has no command timeout:
    the agent keeps publishing zeros."""

    namespace: str
    settings: Ros2Settings = Ros2Settings()

    name = "ros2"

    @property
    def pose_key(self) -> str:
        """The key expression the pose is subscribed on."""
        return self.settings.subscription(self.namespace, "pose", POSE_STAMPED)

    @property
    def command_key(self) -> str:
        return self.settings.key(self.namespace, "cmd_vel", TWIST)

    def declare_command_publisher(self, session: Any) -> Ros2Publisher:
        return Ros2Publisher(session.declare_publisher(self.command_key), self.settings.key_format)

    def decode_pose(self, payload: bytes) -> PoseMeasurement:
        return decode_pose_stamped(payload)

    def encode_command(self, t: float, vx: float, vy: float, yaw: float) -> bytes:
        """World-frame (vx, vy) m/s rotated into the body frame of a robot heading ``yaw``."""
        bx, by = world_to_body(vx, vy, yaw)
        return encode_twist(bx, by, 0.0)
