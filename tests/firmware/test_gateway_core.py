"""Gateway core logic with fake nodes and fake clocks (no Zenoh, no serial): timing and states."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_iface.driver import NodeReading
from firmware_iface.errors import LinkDown
from firmware_iface.protocol import StatusFlag
from firmware_iface.servo_map import load_servo_map
from runtime.gateway.core import Gateway, GatewayConfig, GatewayState

pytestmark = pytest.mark.timeout(30)
MAP = Path(__file__).resolve().parents[2] / "configs" / "servo_map.toml"
T0 = 1_800_000_000.0


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def wall(self) -> float:
        return T0 + self.t

    def mono(self) -> float:
        return 100.0 + self.t


class FakeNode:
    def __init__(self, node_id: int, channels: int, clock: Clock) -> None:
        self.node_id, self.channels, self.clock = node_id, channels, clock
        self.connected = True
        self.generation = 1
        self.sent: list[tuple[float, ...]] = []
        self.estops: list[bool] = []
        self.heartbeats = 0
        self.handshakes = 0
        self.alive = True
        self.fail: Exception | None = None
        self.angles = (1.0,) * channels

    def handshake(self):
        self.handshakes += 1

    def set_angles(self, angles):
        if self.fail is not None:
            raise self.fail
        self.sent.append(tuple(angles))
        return len(self.sent)

    def heartbeat(self):
        self.heartbeats += 1

    def estop(self, engage=True):
        self.estops.append(engage)
        return 0

    def latest(self):
        t = self.clock.mono() if self.alive else 0.0
        return NodeReading(t, 0, StatusFlag.CONFIGURED, self.angles)


class Rig:
    def __init__(self, vehicle: str = "four_cell") -> None:
        self.clock = Clock()
        self.map = load_servo_map(MAP, vehicle)
        self.nodes = {n: FakeNode(n, len(self.map.channels(n)), self.clock) for n in self.map.nodes}
        self.states: list[dict] = []
        self.statuses: list[dict] = []
        self.gw = Gateway(self.map, self.nodes, self.states.append, self.statuses.append,
                          config=GatewayConfig(), wall_clock=self.clock.wall, mono_clock=self.clock.mono)
        self.step(0.0)

    def step(self, dt: float = 0.0) -> None:
        self.clock.t += dt
        self.gw.process_inbox()
        self.gw.tick()

    def arm(self, plan: str = "p1") -> None:
        self.gw.on_arm(json.dumps({"plan_id": plan, "t_start": self.clock.wall()}).encode())
        self.step()

    def setpoint(self, seq: int, t_exec_offset: float, angles: dict, plan: str = "p1", last: bool = False) -> None:
        self.gw.on_setpoint(json.dumps({"plan_id": plan, "seq": seq, "t_exec": self.clock.wall() + t_exec_offset,
                                        "angles": angles, "last": last}).encode())

    @property
    def node(self) -> FakeNode:
        return next(iter(self.nodes.values()))


A = {"4-1": 1.0, "4-2": 2.0}


def test_startup_reaches_idle_with_estop_held_then_arm_releases() -> None:
    rig = Rig()
    assert rig.gw.state is GatewayState.IDLE and rig.node.estops == [True]
    assert rig.node.handshakes == 1
    assert rig.statuses[-1]["state"] == "idle"
    rig.arm()
    assert rig.gw.state is GatewayState.ARMED and rig.node.estops == [True, False]


def test_early_setpoint_is_held_until_t_exec() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.1, A)
    rig.step(0.05)
    assert rig.node.sent == []
    rig.step(0.05)
    assert rig.node.sent == [(1.0, 2.0)] and rig.gw.state is GatewayState.RUNNING


def test_setpoint_more_than_one_period_late_is_dropped_not_applied() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, -0.05, A)  # default period 0.02 s
    rig.step()
    assert rig.node.sent == [] and rig.gw.counters().dropped_late == 1
    rig.setpoint(1, -0.01, {"4-1": 1.1, "4-2": 2.1})
    rig.step()
    assert rig.node.sent == [(1.1, 2.1)]


def test_the_plans_last_setpoint_is_applied_late_and_ends_in_done() -> None:
    """A loaded machine delays the tick past the last setpoint's period: no setpoint follows
    it, so it is applied late (the plan's final angles), and the run ends done, not hold."""
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.0, A)
    rig.step()
    rig.setpoint(1, -0.07, {"4-1": 1.4, "4-2": 2.4})  # late and not the last: dropped
    rig.setpoint(2, -0.05, {"4-1": 1.3, "4-2": 2.3}, last=True)  # 2.5 periods late
    rig.step()
    assert rig.node.sent == [(1.0, 2.0), (1.3, 2.3)] and rig.gw.counters().dropped_late == 1
    rig.step(0.35)
    assert rig.gw.state is GatewayState.DONE and "completed" in rig.gw.message


def test_lateness_bound_is_the_configured_period() -> None:
    rig = Rig()
    rig.gw.config = GatewayConfig(period_s=0.1)  # a 10 Hz stream
    rig.arm()
    rig.setpoint(0, -0.05, {"4-1": 1.2, "4-2": 2.2})  # half a period late: still applied
    rig.setpoint(1, -0.15, A)  # 1.5 periods late: dropped
    rig.step()
    assert rig.node.sent == [(1.2, 2.2)] and rig.gw.counters().dropped_late == 1


def test_only_the_latest_due_setpoint_is_sent() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.010, A)
    rig.setpoint(1, 0.015, {"4-1": 1.5, "4-2": 1.5})
    rig.step(0.02)
    assert rig.node.sent == [(1.5, 1.5)]


def test_a_completed_plan_is_done_not_hold() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.0, A)
    rig.setpoint(1, 0.02, A, last=True)
    rig.step(0.02)
    rig.step(0.29)
    assert rig.gw.state is GatewayState.RUNNING  # the last target is being reached
    rig.step(0.05)
    assert rig.gw.state is GatewayState.DONE and "completed" in rig.gw.message
    assert rig.statuses[-1]["state"] == "done" and rig.statuses[-1]["plan_id"] == "p1"
    rig.arm("p2")  # and the next plan arms from there
    assert rig.gw.state is GatewayState.ARMED


def test_stale_setpoints_hold_and_fresh_ones_resume() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.0, A)
    rig.step()
    rig.step(0.29)
    assert rig.gw.state is GatewayState.RUNNING
    rig.step(0.02)
    assert rig.gw.state is GatewayState.HOLD and "stale" in rig.gw.message
    beats = rig.node.heartbeats
    rig.step(0.2)
    assert rig.node.heartbeats > beats  # the node's watchdog keeps being fed while holding
    rig.setpoint(1, 0.0, A)
    rig.step()
    assert rig.gw.state is GatewayState.RUNNING and len(rig.node.sent) == 2


@pytest.mark.parametrize("angles, needle", [
    ({"4-1": 1.0}, "link 4-2 missing"),
    ({"4-1": 1.0, "4-2": 3.1}, "link 4-2 (node 4 channel 1): target 3.1000 rad outside"),
])
def test_bad_setpoint_is_refused_naming_the_link_and_holds(angles, needle) -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.0, angles)
    rig.step()
    assert rig.gw.state is GatewayState.HOLD and needle in rig.gw.message
    assert rig.node.sent == [] and rig.gw.counters().refused == 1


def test_malformed_payload_is_reported_not_raised() -> None:
    rig = Rig()
    rig.arm()
    rig.gw.on_setpoint(b'{"plan_id": "p1", "seq": 1, "t_exec": "soon", "angles": {}}')
    rig.step()
    assert "t_exec" in rig.gw.message and rig.gw.counters().refused == 1


def test_setpoints_of_another_plan_or_before_arm_are_ignored() -> None:
    rig = Rig()
    rig.setpoint(0, 0.0, A)
    rig.step()
    rig.arm("p1")
    rig.setpoint(1, 0.0, A, plan="p0")
    rig.step()
    assert rig.node.sent == [] and rig.gw.counters().ignored == 2
    assert "ignoring setpoints of plan p0" in rig.gw.message


def test_abort_estops_every_node_and_only_a_new_arm_releases() -> None:
    rig = Rig()
    rig.arm()
    rig.setpoint(0, 0.0, A)
    rig.step()
    rig.gw.on_abort(b'{"reason": "operator"}')
    rig.step()
    assert rig.gw.state is GatewayState.ESTOP and rig.gw.message == "abort: operator"
    assert rig.node.estops[-1] is True
    rig.setpoint(1, 0.0, {"4-1": 1.3, "4-2": 1.3})
    rig.step()
    assert rig.node.sent == [(1.0, 2.0)]
    rig.arm("p2")
    assert rig.node.estops[-1] is False
    rig.setpoint(2, 0.0, {"4-1": 1.3, "4-2": 1.3}, plan="p2")
    rig.step()
    assert rig.node.sent[-1] == (1.3, 1.3)


def test_malformed_abort_still_aborts() -> None:
    rig = Rig()
    rig.arm()
    rig.gw.on_abort(b"not json")
    rig.step()
    assert rig.gw.state is GatewayState.ESTOP


def test_silent_node_faults_the_gateway_and_estops_the_others() -> None:
    rig = Rig("seven_cell")
    rig.arm()
    rig.nodes[6].alive = False
    rig.step(0.31)
    assert rig.gw.state is GatewayState.FAULT and "node 6: no STATE for more than 0.30 s" in rig.gw.message
    assert rig.nodes[5].estops[-1] is True and rig.nodes[7].estops[-1] is True
    rig.arm()
    assert rig.gw.state is GatewayState.FAULT and "cannot arm" in rig.gw.message
    rig.nodes[6].alive = True
    rig.step()
    assert rig.gw.state is GatewayState.ESTOP and "re-arm" in rig.gw.message


def test_failing_command_faults_the_gateway() -> None:
    rig = Rig()
    rig.arm()
    rig.node.fail = LinkDown("node 4: no valid reply to SET_ANGLES after 4 attempts")
    rig.setpoint(0, 0.0, A)
    rig.step()
    assert rig.gw.state is GatewayState.FAULT and "no valid reply" in rig.gw.message


def test_reconnected_node_is_handshaken_again() -> None:
    rig = Rig()
    rig.node.generation = 2
    rig.step()
    assert rig.node.handshakes == 2


def test_seven_cell_links_go_to_their_node_and_channel_and_state_is_by_link() -> None:
    rig = Rig("seven_cell")
    rig.arm()
    angles = {"5-1": 0.51, "5-2": 0.52, "6-2": 0.62, "6-3": 0.63, "7-1": 0.71, "7-3": 0.73, "5-4": 9.0}
    rig.setpoint(0, 0.0, angles)  # the free link 5-4 has no servo: ignored
    rig.nodes[6].angles = (1.25, 1.5)
    rig.step(0.02)
    assert rig.nodes[5].sent == [(0.51, 0.52)]
    assert rig.nodes[6].sent == [(0.62, 0.63)]
    assert rig.nodes[7].sent == [(0.71, 0.73)]
    state = rig.states[-1]
    assert state["ok"] is True and state["angles"]["6-2"] == 1.25 and state["angles"]["6-3"] == 1.5
    assert set(state["angles"]) == {"5-1", "5-2", "6-2", "6-3", "7-1", "7-3"}
    rig.nodes[7].alive = False
    rig.step(0.4)
    assert rig.states[-1]["ok"] is False and "7-1" not in rig.states[-1]["angles"]


def test_every_status_names_the_plan_it_concerns() -> None:
    """The streamer compares ``plan_id``, never the message: each state carries its plan."""
    rig = Rig("seven_cell")
    assert rig.statuses[-1]["plan_id"] is None  # idle
    rig.arm("p1")
    rig.step()
    assert (rig.statuses[-1]["state"], rig.statuses[-1]["plan_id"]) == ("armed", "p1")
    rig.nodes[6].alive = False
    rig.step(0.31)
    assert (rig.statuses[-1]["state"], rig.statuses[-1]["plan_id"]) == ("fault", "p1")  # the fault of the armed plan
    rig.arm("p2")
    rig.step()
    assert (rig.statuses[-1]["state"], rig.statuses[-1]["plan_id"]) == ("fault", "p2")  # "cannot arm plan p2"
    rig.nodes[6].alive = True
    rig.step()
    rig.arm("p3")
    rig.gw.on_abort(b'{"reason": "operator"}')
    rig.step()
    assert (rig.statuses[-1]["state"], rig.statuses[-1]["plan_id"]) == ("estop", "p3")  # the aborted plan


def test_a_resent_arm_changes_nothing_while_running_and_never_lifts_a_later_abort() -> None:
    """The streamer resends its Arm until every party confirmed it: a resend reaching a running
    gateway must not drop its queue or re-arm it, and one reaching it after an abort must leave
    the ESTOP in force. The status echoes the Arm's issue time (its confirmation)."""
    from runtime.wire import Abort, Arm

    rig = Rig()
    arm = Arm("p1", rig.clock.wall(), armed_by="s1", t=rig.clock.wall() - 0.5)
    rig.gw.on_arm(arm.to_bytes())
    rig.step()
    assert rig.gw.state is GatewayState.ARMED and rig.statuses[-1]["arm_t"] == arm.t
    rig.setpoint(0, 0.0, A)
    rig.setpoint(1, 0.1, A)
    rig.step()
    assert rig.gw.state is GatewayState.RUNNING
    rig.gw.on_arm(arm.to_bytes())  # the resend
    rig.step(0.1)
    assert rig.gw.state is GatewayState.RUNNING and len(rig.node.sent) == 2  # seq 1 was still queued and applied
    rig.gw.on_abort(Abort("operator", "op1", rig.clock.wall()).to_bytes())
    rig.step()
    assert rig.gw.state is GatewayState.ESTOP
    taken_at = rig.gw.last_arm_wall
    rig.gw.on_arm(arm.to_bytes())  # a resend still on the way
    rig.step(0.05)
    assert rig.gw.state is GatewayState.ESTOP and rig.node.estops[-1] is True
    assert rig.gw.last_arm_wall == taken_at  # no newer arm for the abort latch either
    rig.step(0.1)
    rig.gw.on_arm(Arm("p1", rig.clock.wall() + 1.0, armed_by="s2", t=rig.clock.wall()).to_bytes())  # a new arm after it
    rig.step()
    assert rig.gw.state is GatewayState.ARMED and rig.node.estops[-1] is False
    assert rig.gw.last_arm_wall == rig.clock.wall() > taken_at
