"""The simulator: forward kinematics against the planner, models, and the simulator on Zenoh."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from conftest import free_port
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from planner.api import Planner
from planner.errors import BadInput
from planner.model.kinematics import elbow_angles
from planner.model.pose import Pose, pose_positions
from planner.model.vehicle import load_vehicle, subdivided_vehicle
from planner.request.parse import load_request
from runtime import keys
from runtime.simulator.fk import ForwardKinematics, circle_intersection, link_distance
from runtime.simulator.models import Robot, Servo, SimSettings
from runtime.simulator.sim import Simulator, resolve_scenario, start_from_scenario
from runtime.vehicle.agent import decode_mocap_pose, encode_sim_command
from runtime.wire import ElbowSetpoints
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]


@pytest.fixture(scope="module")
def sim_plan():
    return Planner().plan(load_request(resolve_scenario("paper_simulation")), method="linear").plan


# Forward kinematics --------------------------------------------------------------------------
def test_fk_round_trip_against_planner_kinematics(sim_plan):
    """plan positions -> elbow angles -> FK positions, every sample, within 1e-9 m."""
    vehicle = load_vehicle(sim_plan["request"]["vehicle"])
    fk = ForwardKinematics(vehicle)
    cells = {int(k): np.asarray(v) for k, v in sim_plan["samples"]["cells"].items()}
    r = vehicle.cell_radius
    links = {l.name: l for l in vehicle.links}
    worst = 0.0
    for t in range(len(sim_plan["samples"]["t"])):
        powered = {c: tuple(cells[c][t]) for c in vehicle.powered_ids}
        # angles recomputed by the planner's kinematics from the plan positions ...
        angles = {}
        for name in fk.motorized_links:
            i, j = (int(x) for x in name.split("-"))
            angles[name] = float(elbow_angles(np.linalg.norm(cells[i][t] - cells[j][t]), links[name].reach(r)))
            # ... equal the plan's own elbow samples
            assert angles[name] == pytest.approx(sim_plan["samples"]["elbows"][name][t], abs=1e-12)
        placed, unreachable = fk.place(powered, angles)
        assert unreachable == ()
        for c in vehicle.unpowered_ids:
            worst = max(worst, float(np.hypot(*(np.asarray(placed[c]) - cells[c][t]))))
    assert worst <= 1e-9


def test_fk_reference_configuration_of_a_subdivided_vehicle():
    """Unpowered cells whose motorized neighbours are unpowered too are placed in layer order."""
    vehicle = subdivided_vehicle(2)
    fk = ForwardKinematics(vehicle)
    ref = {c.id: c.reference for c in vehicle.cells}
    r = vehicle.cell_radius
    angles = {l.name: vehicle.reference_elbow_angle(l) for l in vehicle.links if l.name in fk.motorized_links}
    placed, unreachable = fk.place({c: ref[c] for c in vehicle.powered_ids}, angles)
    assert unreachable == ()
    for c in vehicle.ids:
        assert placed[c] == pytest.approx(ref[c], abs=1e-9)
    assert r > 0


@hsettings(max_examples=200, deadline=None)
@given(
    st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    st.floats(0, 2 * math.pi),
    st.floats(0.5, 3.0),
    st.floats(0.6, 2.0),
    st.floats(0.6, 2.0),
    st.sampled_from([-1.0, 1.0]),
)
def test_circle_intersection_lies_on_both_circles_on_the_chosen_side(c1, ang, d, r1, r2, side):
    c2 = (c1[0] + d * math.cos(ang), c1[1] + d * math.sin(ang))
    p, ok = circle_intersection(c1, r1, c2, r2, side)
    meets = abs(r1 - r2) <= d <= r1 + r2
    if not ok:
        assert not meets or min(abs(d - abs(r1 - r2)), abs(d - r1 - r2)) < 1e-9
        return
    assert math.dist(p, c1) == pytest.approx(r1, abs=1e-7)
    assert math.dist(p, c2) == pytest.approx(r2, abs=1e-7)
    cross = (c2[0] - c1[0]) * (p[1] - c1[1]) - (c2[1] - c1[1]) * (p[0] - c1[0])
    assert cross * side >= -1e-9


def test_link_distance_inverts_elbow_angle():
    for theta in np.linspace(0.3, 3.0, 7):
        assert float(elbow_angles(link_distance(theta, 1.0), 1.0)) == pytest.approx(theta, abs=1e-12)


# Models --------------------------------------------------------------------------------------
def test_robot_follows_command_within_its_acceleration_limit():
    rob = Robot((0.0, 0.0), a_max=1.0, tau=0.05, noise=0.0, rng=np.random.default_rng(0))
    prev = rob.v.copy()
    for _ in range(200):
        rob.step(np.array([0.4, -0.3]), 0.005)
        assert np.hypot(*(rob.v - prev)) <= 1.0 * 0.005 + 1e-12
        prev = rob.v.copy()
    assert rob.v == pytest.approx([0.4, -0.3], abs=1e-6)
    # 0.4 m/s for 1 s, less the ramp to 0.5 m/s at 1 m/s^2 (0.5 s: 0.1 m) and the lag tail
    assert 0.28 < rob.p[0] < 0.30


def test_a_robot_at_rest_does_not_creep_a_moving_one_slips():
    """Issue 20/21: the position random walk ran at rest too (an idle vehicle drifted out of its
    shape by ~2 cm per robot in two minutes). It now runs only while the robot moves: full at
    and above the slip speed (0.05 m/s), none at rest."""
    rest = Robot((1.0, 2.0), a_max=1.0, tau=0.05, noise=0.002, rng=np.random.default_rng(0))
    for _ in range(200 * 120):  # two minutes at 200 Hz
        rest.step(np.zeros(2), 0.005)
    assert rest.p.tolist() == [1.0, 2.0]
    finals = []
    for seed in range(40):
        a = Robot((0.0, 0.0), a_max=1.0, tau=0.05, noise=0.002, rng=np.random.default_rng(seed))
        b = Robot((0.0, 0.0), a_max=1.0, tau=0.05, noise=0.0, rng=np.random.default_rng(seed))
        for _ in range(400):  # 2 s at 0.2 m/s
            a.step(np.array([0.2, 0.0]), 0.005)
            b.step(np.array([0.2, 0.0]), 0.005)
        finals.append(a.p - b.p)
    spread = float(np.std(finals))
    assert 0.002 < spread < 0.004  # 0.002 m/sqrt(s) over 2 s: 2.8 mm


def test_servo_is_a_rate_limited_lag():
    s = Servo(1.0, tau=0.05, rate_max=0.5)
    s.target = 2.0
    s.step(0.01)
    assert s.angle == pytest.approx(1.0 + 0.5 * 0.01)
    s.target = 1.006
    for _ in range(100):
        s.step(0.01)
    assert s.angle == pytest.approx(1.006, abs=1e-6)


@pytest.mark.parametrize("field, value", [("physics_hz", 0.0), ("mocap_noise", -1.0), ("mocap_hz", 1000.0)])
def test_bad_sim_settings_name_the_field(field, value):
    with pytest.raises(BadInput, match=field):
        SimSettings(**{field: value})


def test_start_from_scenario_and_bad_scenarios():
    req = load_request(resolve_scenario("door"))
    start = start_from_scenario(req.vehicle, req)
    assert start[1] == pytest.approx((-1.5, -0.866025 - 5.0))
    with pytest.raises(BadInput, match="four_cell"):
        start_from_scenario(load_vehicle("four_cell"), req)
    with pytest.raises(BadInput, match="neither a file nor a shipped scenario"):
        resolve_scenario("no_such_scenario")


# The simulator on Zenoh ----------------------------------------------------------------------
@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b:
        yield a, b


class Poses:
    """Latest mocap pose of every cell, with an event per update count."""

    def __init__(self, session, ids):
        self.lock = threading.Lock()
        self.latest: dict[int, tuple] = {}
        self.count = 0
        self.cond = threading.Condition(self.lock)
        self.subs = [session.declare_subscriber(keys.mocap_pose_key(c), self._cb(c)) for c in ids]

    def _cb(self, c):
        def cb(s):
            pose = decode_mocap_pose(s.payload.to_bytes())
            with self.cond:
                self.latest[c] = pose
                self.count += 1
                self.cond.notify_all()

        return cb

    def wait(self, pred, timeout=5.0):
        with self.cond:
            assert self.cond.wait_for(lambda: pred(self.latest), timeout), f"not reached: {self.latest}"
            return dict(self.latest)

    def close(self):
        for s in self.subs:
            s.undeclare()


@pytest.mark.timeout(60)
def test_a_reset_is_never_undone_by_the_running_physics(sessions):
    """A reset applied while a physics step ran was undone by it (the step wrote the robot's old
    position back): 10 of 1000 resets 2.5 m apart were lost in issue 20's simulator. The
    physics thread now applies resets between steps: each one lands, and the motion capture
    published before the reset returns already shows it."""
    a, b = sessions
    veh = load_vehicle("seven_cell")
    near, far = pose_positions(veh, Pose(d=(0.0, -5.0))), pose_positions(veh, Pose(d=(0.0, -2.5)))
    poses = Poses(b, veh.ids)
    try:
        with Simulator(a, veh, near) as sim:
            poses.wait(lambda latest: len(latest) == len(veh.ids), 10)
            for k in range(300):
                want = far if k % 2 else near
                assert sim.reset(want) == "reset"
                time.sleep(0.01)  # a few physics steps
                have = sim.positions()
                assert max(math.dist(want[c], have[c]) for c in veh.powered_ids) == 0.0, k
    finally:
        poses.close()


@pytest.mark.timeout(30)
def test_simulator_publishes_mocap_moves_robots_and_tracks_elbows(sessions):
    a, b = sessions
    vehicle = load_vehicle("seven_cell")
    start = pose_positions(vehicle, Pose())
    poses = Poses(b, vehicle.ids)
    try:
        with Simulator(a, vehicle, start, seed=1) as sim:
            first = poses.wait(lambda p: len(p) == 7)
            for c in vehicle.ids:
                assert (first[c].x, first[c].y) == pytest.approx(start[c], abs=0.01)
            # mocap rate: 100 Hz per cell, by the payload stamps of one cell
            stamps = []
            sub = b.declare_subscriber(keys.mocap_pose_key(1), lambda s: stamps.append(decode_mocap_pose(s.payload.to_bytes()).t))
            n0 = poses.count
            poses.wait(lambda p: poses.count >= n0 + 7 * 60)
            sub.undeclare()
            assert 0.008 < float(np.median(np.diff(stamps))) < 0.012
            # drive every powered cell +x at 0.2 m/s: powered and unpowered cells move with them
            stop = threading.Event()

            def drive():
                while not stop.wait(0.02):
                    for c in vehicle.powered_ids:
                        b.put(keys.sim_command_key(c), encode_sim_command(time.time(), 0.2, 0.0))

            th = threading.Thread(target=drive, daemon=True)
            th.start()
            try:
                moved = poses.wait(lambda p: all(p[c].x > start[c][0] + 0.1 for c in vehicle.ids))
            finally:
                stop.set()
                th.join()
            for c in vehicle.ids:
                assert moved[c].y == pytest.approx(start[c][1], abs=0.02)
            # elbow setpoints: the simulated servos take them at t_exec
            link = "5-1"
            target = sim.elbow_angles()[link] + 0.1  # (a smaller angle would not reach: 5 is 0.29 m off line 1-2)
            angles = {**sim.elbow_angles(), link: target}
            b.put(keys.ELBOW_SETPOINTS, ElbowSetpoints("P", 0, time.time(), angles).to_bytes())
            deadline = time.monotonic() + 3.0
            while abs(sim.elbow_angles()[link] - target) > 1e-3:
                assert time.monotonic() < deadline, sim.elbow_angles()
                time.sleep(0.01)  # polling the simulator's state, not synchronising on it
            assert not sim.gateway_alive and sim.unreachable_steps == 0
    finally:
        poses.close()


@pytest.mark.timeout(30)
def test_with_a_gateway_alive_the_measured_angles_are_used(sessions):
    a, b = sessions
    vehicle = load_vehicle("four_cell")
    with Simulator(a, vehicle, seed=2) as sim:
        ref = sim.elbow_angles()
        token = b.liveliness().declare_token(keys.ALIVE_GATEWAY)
        try:
            deadline = time.monotonic() + 3.0
            while not sim.gateway_alive:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            # setpoints are ignored by the servos now; the gateway's measurements are used
            b.put(keys.ELBOW_SETPOINTS, ElbowSetpoints("P", 0, time.time(), {"4-1": ref["4-1"] + 0.2}).to_bytes())
            measured = {"4-1": ref["4-1"] - 0.05, "4-2": ref["4-2"]}
            b.put(keys.ELBOW_STATE, json.dumps({"t": time.time(), "angles": measured, "ok": True}).encode())
            while abs(sim.elbow_angles()["4-1"] - measured["4-1"]) > 1e-12:
                assert time.monotonic() < deadline + 3.0, sim.elbow_angles()
                time.sleep(0.01)
        finally:
            token.undeclare()
        while sim.gateway_alive:
            assert time.monotonic() < deadline + 6.0
            time.sleep(0.01)
