"""Repeated Arms (runtime.arming) at a party and at the streamer's watch: a repeat changes
nothing, never undoes an abort issued after it, and an older Arm never preempts a newer one;
who has confirmed an Arm (runtime.streaming.watch). No Zenoh: samples are built by hand."""

from __future__ import annotations

import time
from dataclasses import dataclass

import pytest

from runtime.arming import ArmDecision, PlanFollowing
from runtime.streaming.watch import StreamWatch
from runtime.vehicle.tracker import AgentSettings, Tracker
from runtime.wire import Abort, AgentState, Arm, GatewayState, GatewayStatus, Mode

pytestmark = pytest.mark.timeout(30)
T = 1_800_000_000.0
ARM_A = Arm("a", T + 1.0, armed_by="s1", t=T)
ARM_B = Arm("b", T + 3.0, armed_by="s2", t=T + 2.0)


@pytest.mark.parametrize("taken, abort, arm, decision", [
    ([], None, ARM_A, ArmDecision.PREEMPT),
    ([ARM_A], None, ARM_A, ArmDecision.REPEAT),  # the streamer's resend
    ([ARM_A], Abort("stop", "x", T + 0.5), ARM_A, ArmDecision.REPEAT),  # a resend after an abort leaves it in force
    ([ARM_A], Abort("stop", "x", T + 0.5), Arm("a", T + 2.0, armed_by="s1", t=T + 1.0), ArmDecision.SAME),  # a new arm clears it
    ([ARM_A], Abort("stop", "x", T + 0.5), Arm("c", T, t=T + 0.4), ArmDecision.REPEAT),  # issued before the abort
    ([ARM_A], Abort("stop", "x", 0.0), Arm("c", T, t=T + 0.4), ArmDecision.PREEMPT),  # an abort of unknown time orders nothing
    ([ARM_B], None, ARM_A, ArmDecision.REPEAT),  # a resend of an older stream's Arm does not preempt the newer
    ([ARM_A], None, ARM_B, ArmDecision.PREEMPT),
    ([ARM_A], None, Arm("a2", T + 5.0, replaces="a", armed_by="s1", t=T + 4.0), ArmDecision.SWITCH),
    ([ARM_A], None, Arm("a2", T + 5.0, replaces="a", armed_by="s9", t=T + 4.0), ArmDecision.REFUSED),
    ([ARM_A], None, Arm("c", T), ArmDecision.PREEMPT),  # no issue time (homing's arms): as before
])
def test_decisions(taken, abort, arm, decision):
    f = PlanFollowing()
    for a in taken:
        f.apply(a, f.decide(a, moving=False))
    assert f.decide(arm, moving=True, abort=abort) is decision


def test_a_party_that_disarmed_still_knows_a_repeat():
    f = PlanFollowing()
    f.apply(ARM_A, ArmDecision.PREEMPT)
    f.disarm()
    assert (f.plan_id, f.arm_t) == (None, T)
    assert f.decide(ARM_A, moving=False) is ArmDecision.REPEAT


def test_a_resent_arm_does_not_lift_an_agents_abort():
    """The streamer resends its Arm until every party confirmed it; a resend that arrives
    after an operator's abort must leave the abort in force (it cleared it before)."""
    tr = Tracker(AgentSettings(cell=1, v_max=0.5, a_max=0.5))
    now = time.time()
    arm = Arm("a", now + 1.0, armed_by="s1", t=now)
    assert tr.on_arm(arm) is ArmDecision.PREEMPT
    tr.on_abort(Abort("operator", "op1", now + 0.2))
    assert tr.on_arm(arm) is ArmDecision.REPEAT
    assert tr.abort_in_force() is not None and tr.step(now + 0.3, 0.0).mode is Mode.ABORTED
    rearm = Arm("a", now + 2.0, armed_by="s2", t=now + 0.5)  # a new stream of the same plan, after the abort
    assert tr.on_arm(rearm) is ArmDecision.SAME and tr.abort_in_force() is None
    cmd = tr.step(now + 0.6, 0.0)
    assert (cmd.plan_id, cmd.arm_t) == ("a", now + 0.5)  # what its state echoes


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    payload: _Payload


def sample(msg) -> _Sample:
    return _Sample(_Payload(msg.to_bytes()))


def agent_state(cell, mode, plan_id, arm_t):
    return sample(AgentState(time.time(), cell, mode, plan_id, -1, (0.0, 0.0), None, 0, 0, arm_t=arm_t))


def test_the_watch_counts_who_confirmed_our_latest_arm():
    w = StreamWatch({}, (1, 2), needs_gateway=True)
    arm = Arm("a", T + 1.0, armed_by="s1", t=T)
    w.armed(arm, first=True)
    assert w.unconfirmed() == ["agent of cell 1", "agent of cell 2", "servo gateway"]
    w.on_agent_state(agent_state(1, Mode.ARMED, "a", T - 5.0))  # an earlier arm of the same plan: not ours
    w.on_agent_state(agent_state(2, Mode.ARMED, "b", T))  # another plan
    w.on_agent_state(agent_state(2, Mode.IDLE, "a", T))  # not armed
    assert w.unconfirmed() == ["agent of cell 1", "agent of cell 2", "servo gateway"]
    w.on_agent_state(agent_state(1, Mode.ARMED, "a", T))
    w.on_agent_state(agent_state(2, Mode.TRACKING, "a", T))
    assert w.unconfirmed() == ["servo gateway"] and not w.all_confirmed.is_set()
    assert w.unconfirmed_why() == ["servo gateway (nothing heard from it)"]
    w.on_gateway_status(sample(GatewayStatus(time.time(), GatewayState.STARTING, "nodes", None)))
    assert w.unconfirmed_why() == ["servo gateway (last heard: starting, plan None)"]  # what the not_armed message names
    w.on_gateway_status(sample(GatewayStatus(time.time(), GatewayState.ARMED, "armed", "a", arm_t=T)))
    assert w.unconfirmed() == [] and w.all_confirmed.is_set()
    switch = Arm("a2", T + 4.0, replaces="a", armed_by="s1", t=T + 3.0)
    w.armed(switch, first=False)  # a replan's switch is confirmed anew
    assert w.unconfirmed() == ["agent of cell 1", "agent of cell 2", "servo gateway"] and not w.all_confirmed.is_set()


def test_an_older_arm_resent_does_not_preempt_the_newer_stream():
    w = StreamWatch({}, (1,), needs_gateway=False)
    w.armed(ARM_B, first=True)
    w.on_arm(sample(ARM_A))  # the preempted stream's resend still on the way
    assert w.reasons().preempted_by is None
    w.on_arm(sample(Arm("c", T + 9.0, t=T + 8.0)))
    assert w.reasons().preempted_by is not None and w.reasons().preempted_by.plan_id == "c"


def test_an_agent_on_another_plan_before_it_followed_ours_is_no_preemption():
    w = StreamWatch({}, (1, 2), needs_gateway=False)
    w.armed(ARM_A, first=True)
    w.on_agent_state(agent_state(2, Mode.ARMED, "b", T + 2.0))  # sent before it heard ours
    assert w.reasons().preempted_by is None
    w.on_agent_state(agent_state(2, Mode.ARMED, "a", T))
    w.on_agent_state(agent_state(2, Mode.TRACKING, "b", T + 2.0))
    assert w.reasons().preempted_by is not None and w.reasons().preempted_by.plan_id == "b"


def test_a_new_run_of_the_plan_an_agent_followed_starts_from_its_first_setpoint():
    """After a lost link the agents sit in deadman on the old run's last setpoint; a new stream
    of the same plan (a new Arm, another session) starts them afresh: armed (which confirms the
    Arm), and its streamer's switches accepted."""
    from runtime.vehicle.ros2_profile import PoseMeasurement
    from runtime.wire import CellSetpoint

    tr = Tracker(AgentSettings(cell=1, v_max=0.5, a_max=0.5, deadman_s=0.3))
    tr.on_arm(Arm("a", T, armed_by="s1", t=T - 1.0))
    tr.on_pose(PoseMeasurement(T, 0.0, 0.0, 0.0), mono=0.0)
    tr.on_setpoint(CellSetpoint("a", 0, T, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)), now=T, mono=0.0)
    assert tr.step(T, 0.0).mode is Mode.TRACKING
    tr.on_pose(PoseMeasurement(T + 1.0, 0.0, 0.0, 0.0), mono=1.0)
    assert tr.step(T + 1.0, 1.0).mode is Mode.DEADMAN  # the stream went silent
    assert tr.on_arm(Arm("a", T + 2.0, armed_by="s2", t=T + 1.5)) is ArmDecision.SAME
    cmd = tr.step(T + 1.01, 1.01)
    assert (cmd.mode, cmd.arm_t, cmd.seq) == (Mode.ARMED, T + 1.5, -1)
    tr.on_pose(PoseMeasurement(T + 2.0, 0.0, 0.0, 0.0), mono=2.0)
    tr.on_setpoint(CellSetpoint("a", 0, T + 2.0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)), now=T + 2.0, mono=2.0)
    assert tr.step(T + 2.0, 2.0).mode is Mode.TRACKING
    assert tr.on_arm(Arm("a2", T + 3.0, replaces="a", armed_by="s2", t=T + 2.5)) is ArmDecision.SWITCH


def test_every_stream_outcome_has_its_documented_exit_code():
    """A new outcome without an exit code would end `atugv stream`, goto and the demo in a KeyError."""
    from runtime.streaming.cli import OUTCOME_EXIT_CODES
    from runtime.streaming.outcome import StreamOutcome

    assert set(OUTCOME_EXIT_CODES) == set(StreamOutcome)
    assert OUTCOME_EXIT_CODES[StreamOutcome.NOT_ARMED] == 5


def test_a_gateway_that_obeys_an_abort_we_did_not_send_is_an_operators_abort_not_a_lost_gateway():
    """An operator's abort may reach the gateway, and its status the streamer, before the Abort
    itself does (make test, both cores busy: the stream ended agent_lost, 'servo gateway in estop').
    Told by the abort's id: it stops as for that Abort, with its reason."""
    w = StreamWatch({}, (1,), needs_gateway=True)
    arm = Arm("a", time.time() + 1.0, armed_by="s1", t=time.time())
    w.armed(arm, first=True)
    estop = GatewayStatus(time.time() + 0.01, GatewayState.ESTOP, "abort: hand on the e-stop", "a", abort_id="op1",
                          abort_reason="hand on the e-stop")
    earlier = GatewayStatus(time.time() + 0.01, GatewayState.ESTOP, "abort: before", "old", abort_id="op0", abort_reason="before")
    w.on_gateway_status(sample(earlier))  # before it took our arm: a status of an earlier abort, no news
    assert w.reasons() == w.reasons().__class__(None, None, None, None)
    w.on_gateway_status(sample(GatewayStatus(time.time(), GatewayState.ARMED, "armed", "a", arm_t=arm.t)))
    w.on_gateway_status(sample(estop))
    r = w.reasons()
    assert r.lost is None and r.operator_abort is not None
    assert (r.operator_abort.abort_id, r.operator_abort.reason) == ("op1", "hand on the e-stop")
    w.on_gateway_status(sample(estop))  # its repeats: still no lost gateway
    assert w.reasons().lost is None
