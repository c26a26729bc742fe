"""The armed plan served by its streamer (runtime.streaming.plan_share) on real Zenoh sessions."""

from __future__ import annotations

import threading

import pytest
from conftest import THREE_CELL, confirm_arm, free_port

from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput, SolverFailure
from runtime import keys
from runtime.streaming.plan_share import KEEP, PlanShare, fetch_armed_plan
from runtime.wire import Arm
from runtime.zenoh_bridge import open_session, peer_settings


def _plan(goal_x: float) -> PlanDocument:
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [goal_x, 0.0]},
           "corridor": [{"vertices": [[-3, -3], [3, -3], [3, 3], [-3, 3]]}]}
    return PlanDocument.of(Planner().plan(req, method="linear").plan)


@pytest.fixture(scope="module")
def docs():
    return _plan(0.5), _plan(0.8)


@pytest.fixture
def trio():
    """A listening session and two that join it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b,
          open_session(peer_settings(connect=[ep])) as c):
        yield a, b, c


@pytest.fixture
def pair(trio):
    return trio[:2]


def test_two_streamers_each_answer_their_own_plans(trio, docs):
    a, b, c = trio
    doc_a, doc_b = docs
    share_a, share_b = PlanShare(a, doc_a), PlanShare(c, doc_b)
    # c's declarations reach b in order: once b sees c's token it knows c's queryable (a stream's
    # Arm, put after its queryable, plays this part for an observer)
    seen = threading.Event()
    token = c.liveliness().declare_token(keys.ALIVE_STREAMER)
    sub = b.liveliness().declare_subscriber(keys.ALIVE_STREAMER, lambda s: seen.set(), history=True)
    try:
        assert seen.wait(20)
        assert fetch_armed_plan(b, doc_a.id, timeout=10.0) == doc_a
        assert fetch_armed_plan(b, doc_b.id, timeout=10.0) == doc_b  # every streamer is asked, the holder answers
        replan = _plan(1.1)
        share_b.offer(replan.id, replan_bytes(replan))  # a replan switched to: served too
        assert fetch_armed_plan(b, replan.id, timeout=10.0) == replan
        with pytest.raises(SolverFailure, match=rf"plan 0123456789abcdef: no streamer answered {keys.STREAM_PLAN}/0123456789abcdef"
                                                r", and the service's archive: .*no reply"):
            fetch_armed_plan(b, "0123456789abcdef", timeout=2.0)
        with pytest.raises(SolverFailure, match=r"plan home-x: no streamer answered .* \(not an archive id\)"):
            fetch_armed_plan(b, "home-x", timeout=2.0)
    finally:
        sub.undeclare()
        token.undeclare()
        share_a.undeclare()
        share_b.undeclare()
    with pytest.raises(SolverFailure, match="no streamer answered"):  # undeclared with its stream
        fetch_armed_plan(b, doc_a.id, timeout=1.0)


def replan_bytes(doc: PlanDocument) -> bytes:
    from planner.typed import encode_json

    return encode_json(doc)


@pytest.mark.parametrize("plan_id", ["a*", "a/b", "$x", "", "x" * 65])
def test_an_id_that_is_no_key_chunk_is_bad_input(pair, plan_id):
    _, b = pair
    with pytest.raises(BadInput, match="not a plan id"):
        fetch_armed_plan(b, plan_id)


def test_the_share_holds_at_most_keep_plans(pair, docs):
    a, b = pair
    doc_a, _ = docs
    share = PlanShare(a, doc_a)
    try:
        for i in range(KEEP):
            share.offer(f"replan-{i}", b"{}")
        with pytest.raises(SolverFailure, match="no streamer answered"):
            fetch_armed_plan(b, doc_a.id, timeout=2.0)  # the oldest went first
    finally:
        share.undeclare()


def test_a_streamer_serves_its_plan_before_its_arm(pair, docs):
    """An observer that hears the Arm of a plan in no archive fetches it from the streamer."""
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.streamer import Streamer

    a, b = pair
    doc_a, _ = docs
    arms: list[Arm] = []
    heard = threading.Event()

    def on_arm(sample):  # and confirm it, as the agents do (runtime.streaming.arm_confirm)
        arm = Arm.from_bytes(sample.payload.to_bytes())
        arms.append(arm)
        heard.set()
        confirm_arm(b, arm, doc_a.vehicle.powered)

    tokens = [b.liveliness().declare_token(keys.alive_agent_key(c)) for c in doc_a.vehicle.powered]
    sub = b.declare_subscriber(keys.CONTROL_ARM, on_arm)
    try:
        streamer = Streamer(a, doc_a, StreamSettings(start_in=0.2, preflight=None, alive_timeout=20.0))
        done = threading.Thread(target=streamer.run)
        done.start()
        try:
            assert heard.wait(30)
            assert fetch_armed_plan(b, arms[0].plan_id, timeout=10.0) == doc_a  # while it streams
        finally:
            streamer.stop("test")
            done.join(30)
        with pytest.raises(SolverFailure, match="no streamer answered"):
            fetch_armed_plan(b, doc_a.id, timeout=1.0)  # its stream ended: nothing left armed, nothing served
    finally:
        sub.undeclare()
        for t in tokens:
            t.undeclare()
