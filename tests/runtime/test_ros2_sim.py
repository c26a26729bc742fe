"""ROS 2 end to end: the simulator's ROS 2 profile and the agents' close the loop, in both key
formats (zenoh-bridge-ros2dds and rmw_zenoh), with no JSON command on the simulator's keys."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest
from conftest import THREE_CELL, free_port

from planner.api import Planner
from planner.documents.plan_document import read_plan
from planner.documents.plan_file import write_plan
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.simulator.sim import Simulator
from runtime.streaming.outcome import StreamOutcome, StreamSettings
from runtime.streaming.streamer import Streamer
from runtime.vehicle.agent import RobotAgent, make_profile
from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, Ros2Settings, dds_type_name, decode_pose_stamped, decode_twist, type_hash
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow, pytest.mark.realtime]



@pytest.fixture(scope="module")
def plan():
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [0.6, 0.3]},
           "corridor": [{"vertices": [[-3, -3], [3, -3], [3, 3], [-3, 3]]}]}
    return Planner().plan(req, method="linear").plan


class Traffic:
    """Every sample on a key expression: (key, payload, attachment) with a condition to wait on."""

    def __init__(self, session, key_expr):
        self.cond = threading.Condition()
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.sub = session.declare_subscriber(key_expr, self._cb)

    def _cb(self, s):
        att = s.attachment.to_bytes() if s.attachment is not None else None
        with self.cond:
            self.samples.append((str(s.key_expr), s.payload.to_bytes(), att))
            self.cond.notify_all()

    def wait(self, pred, timeout, what):
        with self.cond:
            assert self.cond.wait_for(lambda: pred(self.samples), timeout), f"timed out waiting for {what}"


def _final_error(sim, plan):
    pos = sim.positions()
    return max(float(np.hypot(*(np.asarray(pos[c]) - np.asarray(plan["samples"]["cells"][str(c)][-1])))) for c in (1, 2, 3))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("key_format", ["bridge", "rmw_zenoh"])
def test_ros2_simulator_and_agents_close_the_loop(plan, key_format):
    ros2 = Ros2Settings(key_format=key_format, domain_id=7)
    vehicle = load_vehicle(THREE_CELL)
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b:
        twists = Traffic(b, ros2.any_namespace("cmd_vel", TWIST))
        poses = Traffic(b, ros2.any_namespace("pose", POSE_STAMPED))
        json_cmds = Traffic(b, "atugv/sim/cmd/*")
        with Simulator(a, vehicle, seed=1, profile="ros2", ros2=ros2) as sim:
            agents = [RobotAgent(a, c, vehicle, profile=make_profile("ros2", c, ros2=ros2)).start() for c in (1, 2, 3)]
            try:
                twists.wait(lambda s: {k for k, _, _ in s} >= {ros2.key(f"robot{c}", "cmd_vel", TWIST) for c in (1, 2, 3)}, 10, "Twists")
                result = Streamer(b, plan, StreamSettings(start_in=0.5, lead=0.1, alive_timeout=5.0)).run()
                assert result.outcome is StreamOutcome.COMPLETED, result
                err = _final_error(sim, plan)
            finally:
                for ag in agents:
                    ag.stop()
    assert err < 0.05, f"final position error {err:.3f} m"
    assert json_cmds.samples == []  # the robots were driven by ROS 2 Twists only
    expected = {c: ros2.key(f"robot{c}", "cmd_vel", TWIST) for c in (1, 2, 3)}
    moving = [decode_twist(p) for k, p, _ in twists.samples if k == expected[1]]
    assert max(abs(v[0]) + abs(v[1]) for v in moving) > 0.05  # it did move the robot
    assert {k for k, _, _ in poses.samples} == {ros2.key(f"robot{c}", "pose", POSE_STAMPED) for c in (1, 2, 3)}
    decode_pose_stamped(poses.samples[-1][1])
    if key_format == "rmw_zenoh":
        assert expected[1] == f"7/robot1/cmd_vel/{dds_type_name(TWIST)}/{type_hash(TWIST)}"
        assert type_hash(TWIST) == "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
        seqs = []
        for k, _, att in twists.samples:
            if k == expected[1]:
                assert att is not None and len(att) == 8 + 8 + 1 + 16 and att[16] == 16
                seqs.append(struct.unpack_from("<q", att)[0])
        assert seqs == sorted(seqs) and seqs[0] >= 1 and len(set(seqs)) == len(seqs)
    else:
        assert all(att is None for _, _, att in twists.samples)


def test_ros2_settings_keys_and_errors():
    s = Ros2Settings()
    assert s.namespace(4) == "robot4" and s.key("robot4", "cmd_vel", TWIST) == "robot4/cmd_vel"
    assert s.cell_of("robot4/cmd_vel", "cmd_vel", TWIST) == 4 and s.cell_of("other/cmd_vel", "cmd_vel", TWIST) is None
    r = Ros2Settings(namespace_format="fleet/x3_{cell}", key_format="rmw_zenoh", domain_id=3)
    key = r.key(r.namespace(2), "pose", POSE_STAMPED)
    assert key.startswith("3/fleet/x3_2/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_")
    assert r.cell_of(key, "pose", POSE_STAMPED) == 2
    from planner.errors import BadInput

    with pytest.raises(BadInput, match="--ros2-keys"):
        Ros2Settings(key_format="dds")
    with pytest.raises(BadInput, match="--namespace"):
        Ros2Settings(namespace_format="robot{id}")
    with pytest.raises(BadInput, match="--ros-domain-id"):
        Ros2Settings(domain_id=999)


@pytest.mark.timeout(90)
def test_atugv_sim_and_agent_processes_with_profile_ros2(plan, tmp_path):
    """``atugv sim --profile ros2`` and ``atugv agent --profile ros2`` (rmw_zenoh keys) as
    processes; the plan streamed from this process completes and the robots reach its end."""
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    pfile = write_plan(tmp_path / "plan.json", plan)
    ep = f"tcp/127.0.0.1:{free_port()}"
    flags = ["--profile", "ros2", "--ros2-keys", "rmw_zenoh", "--connect", ep]
    with open_session(peer_settings(listen=[ep])) as a:
        final = Traffic(a, "atugv/mocap/cell/*")
        states = Traffic(a, "atugv/state/agent/*")
        procs = [subprocess.Popen([sys.executable, "-m", "atugv_cli", "sim", "--vehicle", str(vfile), *flags],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)]
        procs += [subprocess.Popen([sys.executable, "-m", "atugv_cli", "agent", "--cell", str(c), "--vehicle", str(vfile), *flags],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for c in (1, 2, 3)]
        try:
            from runtime.wire import AgentState

            def posed(samples):  # every agent reports a pose: its ROS 2 pose subscription works
                return {AgentState.from_bytes(p).cell for _, p, _ in samples if AgentState.from_bytes(p).pose is not None} == {1, 2, 3}

            states.wait(posed, 60, "the agents' first ROS 2 poses")
            result = Streamer(a, read_plan(pfile).to_dict(), StreamSettings(start_in=0.5, lead=0.1, alive_timeout=30.0)).run()
            assert result.outcome is StreamOutcome.COMPLETED, result
            with final.cond:
                final.samples.clear()
            final.wait(lambda s: {k for k, _, _ in s} >= {keys.mocap_pose_key(c) for c in (1, 2, 3)}, 5, "poses after the plan")
        finally:
            for p in procs:
                p.terminate()
            errs = [p.communicate(timeout=20)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], errs
    assert "ros2 profile, rmw_zenoh keys" in errs[0]
    from runtime.wire import MocapPose

    with final.cond:
        last = {k: MocapPose.from_bytes(p) for k, p, _ in final.samples}
    for c in (1, 2, 3):
        p = last[keys.mocap_pose_key(c)].p
        assert np.hypot(p[0] - plan["samples"]["cells"][str(c)][-1][0], p[1] - plan["samples"]["cells"][str(c)][-1][1]) < 0.05
