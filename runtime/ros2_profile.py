"""The agent's ROS 2 I/O profile: CDR-encoded ``geometry_msgs`` over zenoh-bridge-ros2dds.

A ROSMASTER X3 running its stock ROS 2 driver behind ``zenoh-bridge-ros2dds`` is driven with
``geometry_msgs/msg/Twist`` on ``<namespace>/cmd_vel`` (body frame: x forward, y left, m/s) and
its measured pose is read as ``geometry_msgs/msg/PoseStamped`` on ``<namespace>/pose`` (world
frame, m; yaw from the quaternion; stamp in UNIX s). The bridge maps the ROS topic
``/ns/cmd_vel`` to the Zenoh key ``ns/cmd_vel`` (no leading or trailing slash), and carries the
CDR bytes (with their 4-byte encapsulation header) unchanged as the payload.

Messages are (de)serialized with ``rosbags`` (``Stores.ROS2_HUMBLE``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from planner.errors import BadInput

TWIST = "geometry_msgs/msg/Twist"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Humble type store of ``rosbags`` (built once per process, read-only)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def topic_key(namespace: str, name: str) -> str:
    """Zenoh key of the ROS topic ``/<namespace>/<name>`` under zenoh-bridge-ros2dds."""
    parts = [p for p in f"{namespace}/{name}".split("/") if p]
    if not parts:
        raise BadInput(f"ros2 topic: empty name (namespace '{namespace}', topic '{name}')")
    for p in parts:
        if any(ch in p for ch in "*$?#"):
            raise BadInput(f"ros2 topic: '{namespace}/{name}': '{p}' is not a valid name segment")
    return "/".join(parts)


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
    """Agent I/O for a ROS 2 robot: pose in on ``<ns>/pose``, body-frame Twist out on
    ``<ns>/cmd_vel``. The X3 driver has no command timeout: the agent keeps publishing zeros."""

    namespace: str

    name = "ros2"

    @property
    def pose_key(self) -> str:
        return topic_key(self.namespace, "pose")

    @property
    def command_key(self) -> str:
        return topic_key(self.namespace, "cmd_vel")

    def decode_pose(self, payload: bytes) -> PoseMeasurement:
        return decode_pose_stamped(payload)

    def encode_command(self, t: float, vx: float, vy: float, yaw: float) -> bytes:
        """World-frame (vx, vy) m/s rotated into the body frame of a robot heading ``yaw``."""
        bx, by = world_to_body(vx, vy, yaw)
        return encode_twist(bx, by, 0.0)
