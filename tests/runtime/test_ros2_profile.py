"""The agent's ROS 2 profile: CDR bytes decode with rosbags to the values sent; frames; keys."""

from __future__ import annotations

import math
import queue
import threading
import time

import pytest
from conftest import free_port
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from planner.errors import BadInput
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.vehicle.agent import RobotAgent, make_profile
from runtime.vehicle.ros2_profile import (
    POSE_STAMPED,
    TWIST,
    Ros2Profile,
    decode_pose_stamped,
    decode_twist,
    encode_pose_stamped,
    encode_twist,
    topic_key,
    world_to_body,
)
from runtime.wire import Arm, CellSetpoint
from runtime.zenoh_bridge import open_session, peer_settings

TS = get_typestore(Stores.ROS2_HUMBLE)


def test_twist_bytes_decode_with_rosbags():
    raw = encode_twist(0.25, -0.125, 0.5)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    msg = TS.deserialize_cdr(raw, TWIST)
    assert (msg.linear.x, msg.linear.y, msg.linear.z) == (0.25, -0.125, 0.0)
    assert (msg.angular.x, msg.angular.y, msg.angular.z) == (0.0, 0.0, 0.5)
    assert decode_twist(raw) == (0.25, -0.125, 0.5)


def test_pose_stamped_bytes_decode_with_rosbags():
    raw = encode_pose_stamped(1700000000.25, 1.5, -2.0, 0.7, frame_id="map")
    msg = TS.deserialize_cdr(raw, POSE_STAMPED)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1700000000, 250000000, "map")
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (1.5, -2.0, 0.0)
    q = msg.pose.orientation
    assert (q.x, q.y) == (0.0, 0.0)
    assert (q.z, q.w) == pytest.approx((math.sin(0.35), math.cos(0.35)))
    pose = decode_pose_stamped(raw)
    assert (pose.t, pose.x, pose.y) == pytest.approx((1700000000.25, 1.5, -2.0))
    assert pose.yaw == pytest.approx(0.7)


def test_pose_from_a_foreign_publisher_with_roll_free_quaternion():
    """A PoseStamped built directly with rosbags (as a ROS node would send it)."""
    yaw = -2.5
    msg = TS.types[POSE_STAMPED](
        header=TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](sec=5, nanosec=5), frame_id="w"),
        pose=TS.types["geometry_msgs/msg/Pose"](
            position=TS.types["geometry_msgs/msg/Point"](x=0.1, y=0.2, z=0.3),
            orientation=TS.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        ),
    )
    pose = decode_pose_stamped(bytes(TS.serialize_cdr(msg, POSE_STAMPED)))
    assert pose.yaw == pytest.approx(yaw)
    assert pose.t == pytest.approx(5 + 5e-9)


def test_command_rotated_into_body_frame_for_nonzero_yaw():
    prof = Ros2Profile("robot1")
    # robot heading +90 deg: a world +x command is the robot's -y (to its right)
    vx, vy, wz = decode_twist(prof.encode_command(0.0, 0.3, 0.0, math.pi / 2))
    assert (vx, vy, wz) == pytest.approx((0.0, -0.3, 0.0), abs=1e-12)
    # heading 30 deg, world command along the heading: pure forward
    h = math.radians(30)
    vx, vy, _ = decode_twist(prof.encode_command(0.0, 0.2 * math.cos(h), 0.2 * math.sin(h), h))
    assert (vx, vy) == pytest.approx((0.2, 0.0), abs=1e-12)


@hsettings(max_examples=100, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi))
def test_body_frame_is_rotation_by_minus_yaw(vx, vy, yaw):
    bx, by = world_to_body(vx, vy, yaw)
    # rotating back by +yaw gives the world vector
    wx = math.cos(yaw) * bx - math.sin(yaw) * by
    wy = math.sin(yaw) * bx + math.cos(yaw) * by
    assert (wx, wy) == pytest.approx((vx, vy), abs=1e-12)
    assert math.hypot(bx, by) == pytest.approx(math.hypot(vx, vy), abs=1e-12)


@pytest.mark.parametrize(
    "ns, name, key",
    [("robot1", "cmd_vel", "robot1/cmd_vel"), ("/robot1/", "pose", "robot1/pose"), ("", "/cmd_vel", "cmd_vel"), ("/a/b", "cmd_vel", "a/b/cmd_vel")],
)
def test_topic_keys_follow_zenoh_bridge_ros2dds(ns, name, key):
    assert topic_key(ns, name) == key


@pytest.mark.parametrize("ns, match", [("a/*", "not a valid name segment"), ("", "empty name")])
def test_bad_topic_names(ns, match):
    with pytest.raises(BadInput, match=match):
        topic_key(ns, "" if match == "empty name" else "cmd_vel")


def test_garbage_is_a_bad_input():
    with pytest.raises(BadInput, match="geometry_msgs/msg/Twist"):
        decode_twist(b"\x00\x01\x00\x00\x01")
    with pytest.raises(BadInput, match="--profile"):
        make_profile("ros1", 1)


@pytest.mark.timeout(30)
def test_agent_drives_a_ros2_robot_over_zenoh():
    """Pose in as PoseStamped on robot3/pose, body-frame Twist out on robot3/cmd_vel."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    yaw = math.pi / 2
    with open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b:
        twists: queue.Queue = queue.Queue()
        sub = b.declare_subscriber("robot3/cmd_vel", lambda s: twists.put(decode_twist(s.payload.to_bytes())))
        pose_pub = b.declare_publisher("robot3/pose")
        stop = threading.Event()

        def feed():
            while not stop.wait(0.01):
                pose_pub.put(encode_pose_stamped(time.time(), 0.0, 0.0, yaw))

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        alive = threading.Event()
        tok = b.liveliness().declare_subscriber(keys.alive_agent_key(3), lambda s: alive.set(), history=True)
        try:
            with RobotAgent(a, 3, load_vehicle("four_cell"), profile=make_profile("ros2", 3), alpha=0.0):
                assert alive.wait(5.0)
                assert twists.get(timeout=3.0) == (0.0, 0.0, 0.0)  # idle: zeros, still published
                b.put(keys.CONTROL_ARM, Arm("A", time.time()).to_bytes())
                sp_pub = b.declare_publisher(keys.cell_setpoint_key(3))
                got = None
                deadline = time.monotonic() + 5.0
                k = 0
                while got is None and time.monotonic() < deadline:
                    sp_pub.put(CellSetpoint("A", k, time.time(), (0.0, 0.0), (0.1, 0.0), (0.0, 0.0)).to_bytes())
                    k += 1
                    try:
                        tw = twists.get(timeout=0.02)
                    except queue.Empty:
                        continue
                    if abs(tw[1]) > 1e-9:
                        got = tw
                # world +x at heading +90 deg is body -y; the command ramps up at a_max
                assert got is not None
                assert got[0] == pytest.approx(0.0, abs=1e-9) and got[1] < 0.0
                sp_pub.undeclare()
        finally:
            stop.set()
            th.join()
            tok.undeclare()
            sub.undeclare()
            pose_pub.undeclare()
