"""The robot agent: tracking law and timing (no I/O), then the real agent over Zenoh."""

from __future__ import annotations

import math
import queue
import threading
import time
from types import SimpleNamespace

import pytest
from conftest import free_port
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from planner.errors import BadInput
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.arming import ArmDecision
from runtime.vehicle.agent import AgentState, Mode, RobotAgent, decode_sim_command, encode_mocap_pose
from runtime.vehicle.ros2_profile import PoseMeasurement
from runtime.vehicle.tracker import AgentSettings, Tracker, saturate
from runtime.wire import Abort, Arm, CellSetpoint
from runtime.zenoh_bridge import open_session, peer_settings

PERIOD = 0.02


def tracker(**kw) -> Tracker:
    base = dict(cell=1, v_max=0.5, a_max=0.5, alpha=2.0, setpoint_period_s=PERIOD)
    base.update(kw)
    return Tracker(AgentSettings(**base))


def sp(plan="A", seq=0, t=100.0, p=(0.0, 0.0), v=(0.0, 0.0), a=(0.0, 0.0), last=False) -> CellSetpoint:
    return CellSetpoint(plan, seq, t, p, v, a, last)


# Tracker (pure logic) ------------------------------------------------------------------------
def test_law_is_feedforward_plus_gain_times_error():
    tr = tracker(a_max=100.0)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(100.0, 0.0, 0.0, 0.0), mono=10.0)
    assert tr.on_setpoint(sp(t=100.0, p=(0.05, -0.02), v=(0.1, 0.0)), now=100.0, mono=10.0) == "queued"
    tr.step(100.0, 10.0)
    cmd = tr.step(100.0, 10.02)
    assert cmd.mode is Mode.TRACKING
    assert cmd.vx == pytest.approx(0.1 + 2.0 * 0.05)
    assert cmd.vy == pytest.approx(2.0 * -0.02)
    assert cmd.error == pytest.approx(math.hypot(0.05, 0.02))


def test_setpoint_applied_at_its_execution_time_not_before():
    tr = tracker(a_max=100.0)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(seq=0, t=100.0, p=(0.0, 0.0)), now=99.9, mono=0.0)
    tr.on_setpoint(sp(seq=1, t=100.5, p=(1.0, 0.0)), now=99.9, mono=0.0)
    assert tr.step(99.95, 0.05).mode is Mode.ARMED
    assert tr.snapshot() == ("A", -1)
    tr.step(100.1, 0.1)
    assert tr.snapshot() == ("A", 0)
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.2)
    tr.on_setpoint(sp(seq=2, t=100.8, p=(2.0, 0.0)), now=100.2, mono=0.2)
    tr.step(100.49, 0.29)
    assert tr.snapshot() == ("A", 0)
    tr.step(100.51, 0.31)
    assert tr.snapshot() == ("A", 1)


def test_late_setpoint_is_dropped_and_counted():
    tr = tracker()
    tr.on_arm(Arm("A", 100.0))
    assert tr.on_setpoint(sp(t=100.0), now=100.0 + PERIOD * 1.01, mono=0.0) == "dropped"
    assert tr.on_setpoint(sp(seq=1, t=100.0), now=100.0 + PERIOD * 0.99, mono=0.0) == "queued"
    assert tr.dropped == 1


def test_newer_arm_preempts_and_old_plan_setpoints_are_ignored():
    tr = tracker()
    tr.on_arm(Arm("A", 100.0))
    tr.on_setpoint(sp("A", 0, 100.0), now=100.0, mono=0.0)
    tr.on_setpoint(sp("A", 1, 100.2), now=100.0, mono=0.0)
    tr.on_arm(Arm("B", 100.1))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.1)
    assert tr.step(100.25, 0.1).mode is Mode.ARMED  # A's queued setpoints are gone
    assert tr.on_setpoint(sp("A", 2, 100.3), now=100.3, mono=0.1) == "ignored"
    assert tr.on_setpoint(sp("B", 0, 100.3), now=100.3, mono=0.1) == "queued"
    assert tr.step(100.3, 0.12).mode is Mode.TRACKING
    assert tr.snapshot() == ("B", 0)


def test_abort_zeroes_and_holds_until_next_arm():
    tr = tracker(a_max=100.0)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(t=100.0, v=(0.3, 0.0)), now=100.0, mono=0.0)
    assert tr.step(100.0, 0.0).mode is Mode.TRACKING
    tr.on_abort(Abort("test"))
    cmd = tr.step(100.01, 0.01)
    assert (cmd.mode, cmd.vx, cmd.vy) == (Mode.ABORTED, 0.0, 0.0)
    assert tr.on_setpoint(sp(seq=1, t=100.02), now=100.02, mono=0.02) == "ignored"
    tr.on_arm(Arm("A", 100.0))  # the same Arm again is a repeat (runtime.arming): the abort holds
    assert tr.step(100.03, 0.03).mode is Mode.ABORTED
    tr.on_arm(Arm("A", 100.5))  # the next arm
    assert tr.step(100.04, 0.04).mode is Mode.ARMED


def test_the_plans_last_setpoint_ends_in_done_not_deadman():
    tr = tracker(a_max=100.0, deadman_s=0.3)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(t=100.0, p=(0.01, 0.0), last=True), now=100.0, mono=0.0)
    tr.step(100.0, 0.0)
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.2)
    held = tr.step(100.2, 0.2)
    assert held.mode is Mode.TRACKING and held.vx > 0  # still correcting toward the plan's end
    done = tr.step(100.31, 0.31)
    assert (done.mode, done.vx, done.vy) == (Mode.DONE, 0.0, 0.0)
    assert tr.step(105.0, 5.0).mode is Mode.DONE  # stays done (at rest), stale inputs are no fault now
    tr.on_arm(Arm("B", 106.0))
    assert tr.step(105.0, 5.0).mode is Mode.DEADMAN  # a new plan with a stale pose is a fault again


def test_the_last_setpoint_received_a_lead_early_holds_until_done():
    """The streamer sends each setpoint a lead (one period) before its t_exec: the hold of the
    last one ends in done, never passing through deadman (it did for one tick, in every run)."""
    tr = tracker(a_max=100.0, deadman_s=0.3)
    tr.on_arm(Arm("A", 100.0))
    tr.on_setpoint(sp(t=100.0, p=(0.01, 0.0), last=True), now=99.98, mono=-0.02)
    for k in range(32):  # 10 ms steps through the hold, the poses fresh
        tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=k * 0.01)
        mode = tr.step(100.0 + k * 0.01, k * 0.01).mode
        assert mode is (Mode.TRACKING if k <= 30 else Mode.DONE), (k, mode)


def test_a_stream_that_stops_before_the_last_setpoint_is_a_deadman():
    tr = tracker(a_max=100.0, deadman_s=0.3)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(t=100.0), now=100.0, mono=0.0)
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.3)
    assert tr.step(100.31, 0.31).mode is Mode.DEADMAN


@pytest.mark.parametrize("stale", ["setpoint", "pose"])
def test_deadman_after_timeout_of_either_input(stale):
    tr = tracker(a_max=100.0, deadman_s=0.3)
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(t=100.0, v=(0.2, 0.0)), now=100.0, mono=0.0)
    assert tr.step(100.0, 0.0).mode is Mode.TRACKING
    # keep the other input fresh
    if stale == "setpoint":
        tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.3)
    else:
        tr.on_setpoint(sp(seq=1, t=100.3, v=(0.2, 0.0)), now=100.3, mono=0.3)
    assert tr.step(100.29, 0.29).mode is Mode.TRACKING
    cmd = tr.step(100.31, 0.31)
    assert (cmd.mode, cmd.vx, cmd.vy) == (Mode.DEADMAN, 0.0, 0.0)
    # the log names the input that went stale, with its age
    want = ("applied setpoint 0.31 s past its t_exec, last setpoint received 0.31 s ago (deadman 0.30 s)" if stale == "setpoint"
            else "last pose 0.31 s ago (deadman 0.30 s)")
    assert tr.deadman_cause == want


def test_command_saturates_speed_and_acceleration():
    tr = tracker(v_max=0.5, a_max=0.5, alpha=10.0, max_error_m=10.0)  # a 5 m error: above the default cut-off
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp(t=100.0, p=(5.0, 0.0)), now=100.0, mono=0.0)
    tr.step(100.0, 0.0)
    c1 = tr.step(100.0, 0.1)
    assert c1.vx == pytest.approx(0.05)  # a_max * dt
    speeds = []
    for k in range(2, 40):
        tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.1 * k)
        tr.on_setpoint(sp(seq=k, t=100.0 + 0.1 * k, p=(5.0, 0.0)), now=100.0 + 0.1 * k, mono=0.1 * k)
        speeds.append(math.hypot(*[getattr(tr.step(100.0 + 0.1 * k, 0.1 * k), a) for a in ("vx", "vy")]))
    assert max(speeds) == pytest.approx(0.5)


@hsettings(max_examples=200, deadline=None)
@given(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: math.hypot(*v) <= 0.5),
    st.floats(0.0, 0.2),
)
def test_saturate_respects_both_limits(v, last, dt):
    vx, vy = saturate(v[0], v[1], last, 0.5, 0.8, dt)
    assert math.hypot(vx, vy) <= 0.5 + 1e-12
    assert math.hypot(vx - last[0], vy - last[1]) <= 0.8 * dt + 1e-12


@pytest.mark.parametrize(
    "cell, match",
    [(4, "cell 4 of vehicle 'four_cell' is unpowered"), (9, "9 is not a cell of vehicle 'four_cell'")],
)
def test_agent_refuses_cells_it_cannot_drive(cell, match):
    with pytest.raises(BadInput, match=match):
        AgentSettings.for_vehicle(load_vehicle("four_cell"), cell)


@pytest.mark.parametrize("field, value", [("alpha", -1.0), ("rate_hz", 0.0), ("deadman_s", float("nan")), ("state_every", 0)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(BadInput, match=field):
        AgentSettings(cell=1, v_max=0.5, a_max=0.5, **{field: value})


# The agent over Zenoh ------------------------------------------------------------------------
@pytest.fixture
def sessions():
    """Two peer sessions on a random loopback port: (agent side, test side)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b:
        yield a, b


class Recorder:
    """Collects decoded samples of one key in a queue."""

    def __init__(self, session, key, decode):
        self.q: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(key, lambda s: self.q.put(decode(s.payload.to_bytes())))

    def wait_for(self, pred, timeout=3.0):
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("condition not met before timeout")
            try:
                item = self.q.get(timeout=left)
            except queue.Empty:
                continue
            if pred(item):
                return item


class PoseFeeder:
    """Publishes a fixed pose of one cell at 100 Hz on its own thread until stopped."""

    def __init__(self, session, cell, x=0.0, y=0.0):
        self.pub = session.declare_publisher(keys.mocap_pose_key(cell))
        self.pos = (x, y)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.wait(0.01):
            self.pub.put(encode_mocap_pose(time.time(), *self.pos, 0.0))

    def close(self):
        self.stop.set()
        self.thread.join()
        self.pub.undeclare()


def wait_alive(session, cell, timeout=5.0):
    got = threading.Event()
    sub = session.liveliness().declare_subscriber(keys.alive_agent_key(cell), lambda s: got.set(), history=True)
    try:
        assert got.wait(timeout), "agent liveliness token not seen"
    finally:
        sub.undeclare()


@pytest.mark.timeout(30)
def test_agent_tracks_drops_stale_preempts_and_aborts(sessions):
    a, b = sessions
    vehicle = load_vehicle("four_cell")
    cmds = Recorder(b, keys.sim_command_key(1), decode_sim_command)
    states = Recorder(b, keys.agent_state_key(1), AgentState.from_bytes)
    feeder = PoseFeeder(b, 1)
    try:
        with RobotAgent(a, 1, vehicle, alpha=2.0):
            wait_alive(b, 1)
            states.wait_for(lambda s: s.mode is Mode.IDLE)
            b.put(keys.CONTROL_ARM, Arm("A", time.time()).to_bytes())
            states.wait_for(lambda s: s.mode is Mode.ARMED and s.plan_id == "A")
            # a setpoint whose execution time is long past: dropped and counted, not applied
            b.put(keys.cell_setpoint_key(1), sp("A", 0, time.time() - 10.0, p=(1.0, 0.0)).to_bytes())
            st_ = states.wait_for(lambda s: s.dropped == 1)
            assert st_.mode is Mode.ARMED and st_.seq == -1
            # fresh setpoints at 50 Hz: tracking towards p with feed-forward
            pub = b.declare_publisher(keys.cell_setpoint_key(1))
            t_exec = {}
            for k in range(1, 15):
                t_exec[k] = time.time()
                pub.put(sp("A", k, t_exec[k], p=(0.1, 0.0), v=(0.05, 0.0)).to_bytes())
                time.sleep(PERIOD)  # the stream's own pacing, not synchronisation
            tracked = states.wait_for(lambda s: s.mode is Mode.TRACKING and s.plan_id == "A")
            # the setpoint advanced by its feed-forward velocity over its age at the state's tick
            # (the pose is at the origin): 0.1 m plus 0.05 m/s times that age, however late the tick
            age = max(0.0, tracked.t - t_exec[tracked.seq])
            assert tracked.v[0] > 0.0 and tracked.error == pytest.approx(0.1 + 0.05 * age, abs=1e-4)
            # preemption: arm B; A's setpoints are ignored from then on
            b.put(keys.CONTROL_ARM, Arm("B", time.time()).to_bytes())
            states.wait_for(lambda s: s.plan_id == "B" and s.mode is Mode.ARMED)
            pub.put(sp("A", 99, time.time()).to_bytes())
            states.wait_for(lambda s: s.ignored >= 1 and s.plan_id == "B")
            for k in range(5):
                pub.put(sp("B", k, time.time(), p=(0.0, -0.1)).to_bytes())
                time.sleep(PERIOD)
            b_state = states.wait_for(lambda s: s.mode is Mode.TRACKING and s.plan_id == "B")
            assert b_state.v[1] < 0.0
            # abort: zero command, aborted state
            b.put(keys.CONTROL_ABORT, Abort("test").to_bytes())
            states.wait_for(lambda s: s.mode is Mode.ABORTED)
            t_abort = time.time()
            cmds.wait_for(lambda c: c[0] > t_abort and c[1:] == (0.0, 0.0))
            pub.undeclare()
    finally:
        feeder.close()
        cmds.sub.undeclare()
        states.sub.undeclare()


@pytest.mark.timeout(30)
def test_agent_commands_zero_within_deadman_when_setpoints_stop(sessions):
    a, b = sessions
    cmds = Recorder(b, keys.sim_command_key(2), decode_sim_command)
    feeder = PoseFeeder(b, 2)
    try:
        with RobotAgent(a, 2, load_vehicle("four_cell")):
            wait_alive(b, 2)
            b.put(keys.CONTROL_ARM, Arm("A", time.time()).to_bytes())
            pub = b.declare_publisher(keys.cell_setpoint_key(2))
            last = 0.0
            for k in range(25):
                last = time.time()
                pub.put(sp("A", k, last, p=(0.2, 0.0), v=(0.1, 0.0)).to_bytes())
                time.sleep(PERIOD)
            cmds.wait_for(lambda c: c[1] > 0.0)  # it moved
            zero = cmds.wait_for(lambda c: c[0] > last and c[1:] == (0.0, 0.0))
            assert zero[0] - last <= 0.5  # deadman 0.3 s plus control ticks, within the 0.5 s required
            # and it keeps publishing zeros (the X3 driver has no timeout)
            for _ in range(5):
                c = cmds.wait_for(lambda c: c[0] > zero[0])
                assert c[1:] == (0.0, 0.0)
            pub.undeclare()
    finally:
        feeder.close()
        cmds.sub.undeclare()


def test_a_replan_switch_keeps_tracking_without_a_stop():
    """Arm(B, replaces=A) while following A: A's setpoints due before the switch stay (and late
    ones of A before it are still taken), A's after it are ignored, B's are followed; the
    command never drops to zero across the switch."""
    tr = tracker(a_max=100.0)
    tr.on_arm(Arm("A", 100.0, armed_by="s1"))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp("A", 0, 100.0, v=(0.2, 0.0)), now=100.0, mono=0.0)
    tr.on_setpoint(sp("A", 1, 100.02, p=(0.004, 0.0), v=(0.2, 0.0)), now=100.0, mono=0.0)
    assert tr.step(100.0, 0.0).mode is Mode.TRACKING
    assert tr.on_arm(Arm("B", 100.04, replaces="A", armed_by="s1")) is ArmDecision.SWITCH
    assert tr.on_setpoint(sp("A", 2, 100.03, p=(0.006, 0.0), v=(0.2, 0.0)), now=100.02, mono=0.02) == "queued"
    assert tr.on_setpoint(sp("A", 3, 100.04, p=(0.008, 0.0), v=(0.2, 0.0)), now=100.02, mono=0.02) == "ignored"
    assert tr.on_setpoint(sp("B", 0, 100.04, p=(0.008, 0.0), v=(0.2, 0.0)), now=100.02, mono=0.02) == "queued"
    for now in (100.02, 100.03, 100.04, 100.05):
        tr.on_pose(PoseMeasurement(0, 0.2 * (now - 100.0), 0.0, 0.0), mono=now - 100.0)
        cmd = tr.step(now, now - 100.0)
        assert cmd.mode is Mode.TRACKING and cmd.vx > 0.1, (now, cmd)
    assert tr.snapshot() == ("B", 0)


@pytest.mark.parametrize("armed_by", ["", "s2"], ids=["no session", "another session"])
def test_a_switch_from_another_session_than_the_armer_is_refused_and_the_plan_goes_on(armed_by):
    """``replaces`` of the running plan is accepted only from the streamer that armed it (by
    session id): a forged switch from a local peer changes nothing and is counted as refused."""
    tr = tracker(a_max=100.0)
    tr.on_arm(Arm("A", 100.0, armed_by="s1"))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp("A", 0, 100.0, v=(0.2, 0.0)), now=100.0, mono=0.0)
    assert tr.step(100.0, 0.0).mode is Mode.TRACKING
    assert tr.on_arm(Arm("X", 100.02, replaces="A", armed_by=armed_by)) is ArmDecision.REFUSED
    assert tr.refused == 1 and tr.snapshot()[0] == "A"
    assert tr.on_setpoint(sp("A", 1, 100.04, p=(0.008, 0.0), v=(0.2, 0.0)), now=100.02, mono=0.02) == "queued"
    assert tr.on_setpoint(sp("X", 0, 100.04), now=100.02, mono=0.02) == "ignored"
    tr.on_pose(PoseMeasurement(0, 0.004, 0.0, 0.0), mono=0.02)
    assert tr.step(100.04, 0.04).mode is Mode.TRACKING


def test_an_abort_is_latched_until_the_next_arm_and_names_its_id():
    tr = tracker()
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_abort(Abort("hand on the e-stop", "ab12", 100.01))
    assert tr.step(100.02, 0.02).mode is Mode.ABORTED
    assert tr.abort_in_force() == Abort("hand on the e-stop", "ab12", 100.01)
    assert tr.on_setpoint(sp("A", 1, 100.04), now=100.03, mono=0.03) == "ignored"
    tr.on_arm(Arm("A", 101.0), now=100.5)  # re-armed (even the same plan): the abort is cleared
    assert tr.abort_in_force() is None and tr.last_arm_wall == 100.5
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.6)
    assert tr.step(100.6, 0.6).mode is Mode.ARMED


def test_a_switch_that_replaces_another_plan_is_a_plain_preemption():
    tr = tracker()
    tr.on_arm(Arm("A", 100.0))
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(sp("A", 0, 100.0), now=100.0, mono=0.0)
    tr.step(100.0, 0.0)
    tr.on_arm(Arm("C", 100.1, replaces="B"))  # not the plan it follows: A's setpoints are gone
    assert tr.step(100.05, 0.05).mode is Mode.ARMED
    assert tr.on_setpoint(sp("A", 1, 100.06), now=100.05, mono=0.05) == "ignored"


def test_the_state_pairs_its_mode_with_the_plan_and_abort_of_the_same_tick():
    """Seen in the walkthrough: an agent held an abort (latched) and computed its tick's
    command, `aborted`; the stream's Arm arrived before the tick's state was built, which then
    read the new plan's id and no abort. `aborted` for the plan just armed, with no abort id: the
    streamer took it for an operator's abort and stopped before its first tick."""
    tr = tracker()
    tr.on_arm(Arm("A", 100.0))
    tr.on_abort(Abort("operator", "ab-1"))
    cmd = tr.step(100.0, 0.0)
    assert cmd.mode is Mode.ABORTED
    tr.on_arm(Arm("B", 101.0))  # between the tick's command and its state
    agent = SimpleNamespace(tracker=tr, cell=1, settings=tr.settings)
    state = RobotAgent.state(agent, 100.0, cmd)  # type: ignore[arg-type]
    assert (state.mode, state.plan_id, state.abort_id, state.abort_reason) == (Mode.ABORTED, "A", "ab-1", "operator")
    tr.on_pose(PoseMeasurement(0, 0.0, 0.0, 0.0), mono=0.1)
    later = tr.step(100.1, 0.1)
    assert (later.mode, later.plan_id, later.abort) == (Mode.ARMED, "B", None)
