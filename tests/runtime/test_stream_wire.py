"""Wire messages: round trips, strict decoding with errors that name the field."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.errors import BadInput, Infeasible, SolverFailure
from runtime.wire import (
    Abort,
    Arm,
    CellSetpoint,
    ElbowSetpoints,
    ErrorReply,
    PlanQuery,
    WireError,
    decode_plan_reply,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec2 = st.tuples(finite, finite)
plan_ids = st.text(min_size=1, max_size=20)


@settings(max_examples=60, deadline=None)
@given(plan_ids, st.integers(0, 2**40), finite, vec2, vec2, vec2)
def test_cell_setpoint_round_trip(pid, seq, t, p, v, a):
    msg = CellSetpoint(pid, seq, t, p, v, a)
    assert CellSetpoint.from_bytes(msg.to_bytes()) == msg


@settings(max_examples=60, deadline=None)
@given(plan_ids, st.integers(0, 2**40), finite,
       st.dictionaries(st.tuples(st.integers(1, 200), st.integers(1, 200)).map(lambda ij: f"{ij[0]}-{ij[1]}"), finite, max_size=10))
def test_elbow_setpoints_round_trip(pid, seq, t, angles):
    msg = ElbowSetpoints(pid, seq, t, angles)
    assert ElbowSetpoints.from_bytes(msg.to_bytes()) == msg


def test_small_messages_round_trip():
    for msg in (Arm("0123456789abcdef", 1.7e9), Abort("operator"), Abort(""),
                ErrorReply("infeasible", "door too narrow"), ErrorReply("bad_request", "x"), ErrorReply("failed", "y")):
        assert type(msg).from_bytes(msg.to_bytes()) == msg
    assert json.loads(ErrorReply("failed", "m").to_bytes()) == {"error": {"kind": "failed", "message": "m"}}


GOOD = {"plan_id": "p", "seq": 3, "t_exec": 10.5, "p": [1, 2], "v": [0, 0], "a": [0.5, 0]}


def _with(**kw):
    d = dict(GOOD)
    for k, v in kw.items():
        if v is KeyError:
            del d[k]
        else:
            d[k] = v
    return d


@pytest.mark.parametrize(
    "table, match",
    [
        (_with(extra=1), r"CellSetpoint\.extra: unknown key \(allowed: plan_id, seq, t_exec, p, v, a, last\)"),
        (_with(a=KeyError), r"CellSetpoint\.a: required"),
        (_with(seq=1.0), r"CellSetpoint\.seq: expected int, got float"),
        (_with(seq=True), r"CellSetpoint\.seq: expected int, got bool"),
        (_with(seq=-1), r"CellSetpoint\.seq: expected int >= 0"),
        (_with(plan_id=""), r"CellSetpoint\.plan_id: expected str of length >= 1"),
        (_with(plan_id=7), r"CellSetpoint\.plan_id: expected str, got int"),
        (_with(t_exec="1"), r"CellSetpoint\.t_exec: expected float, got str"),
        (_with(p=[1, 2, 3]), r"CellSetpoint\.p: expected array of length 2, got 3"),
        (_with(v=[1, None]), r"CellSetpoint\.v\[1\]: expected float, got null"),
        (_with(a=[math.inf, 0]), r"CellSetpoint\.a\[0\]: must be finite"),
        ([1, 2], r"CellSetpoint: expected object, got array"),
    ],
)
def test_cell_setpoint_rejects(table, match):
    with pytest.raises(WireError, match=match):
        CellSetpoint.from_dict(table)


@pytest.mark.parametrize(
    "payload, match",
    [
        (b'{"plan_id":"p","seq":0,"t_exec":NaN,"p":[0,0],"v":[0,0],"a":[0,0]}', r"CellSetpoint: not valid JSON"),
        (b'{"plan_id":"p","seq":0,"t_exec":1,"p":[Infinity,0],"v":[0,0],"a":[0,0]}', r"CellSetpoint: not valid JSON"),
        (b'{"plan_id":"p","seq":0,"t_exec":1e999,"p":[0,0],"v":[0,0],"a":[0,0]}', r"CellSetpoint\.t_exec: number out of range"),
        (b"\xff\xfe", r"CellSetpoint: not valid JSON"),
        (b"{", r"CellSetpoint: not valid JSON"),
    ],
)
def test_cell_setpoint_rejects_bytes(payload, match):
    with pytest.raises(WireError, match=match):
        CellSetpoint.from_bytes(payload)


@pytest.mark.parametrize(
    "cls, table, match",
    [
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": {"5_1": 0.1}}, r"ElbowSetpoints\.angles: a key: expected str matching regex '\^\[1-9\]"),
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": {"5-1": "x"}}, r"ElbowSetpoints\.angles\[\.\.\.\]: expected float, got str"),
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": [0.1]}, r"ElbowSetpoints\.angles: expected object, got array"),
        (Arm, {"plan_id": "p"}, r"Arm\.t_start: required"),
        (Arm, {"plan_id": "p", "t_start": 1, "seq": 0}, r"Arm\.seq: unknown key \(allowed: plan_id, t_start, replaces, armed_by, t\)"),
        (Abort, {"reason": "x", "why": "y"}, r"Abort\.why: unknown key \(allowed: reason, abort_id, t\)"),
        (Abort, {"reason": 3}, r"Abort\.reason: expected str, got int"),
        (ErrorReply, {"error": {"kind": "oops", "message": ""}}, r"ErrorReply\.error\.kind: 'oops' is not one of: bad_request, busy, failed, infeasible$"),
        (ErrorReply, {"error": {"kind": "failed"}}, r"ErrorReply\.error\.message: required"),
    ],
)
def test_other_messages_reject(cls, table, match):
    with pytest.raises(WireError, match=match):
        cls.from_dict(table)


def test_wire_error_is_bad_input_and_names_field():
    with pytest.raises(BadInput) as info:
        Arm.from_dict({"plan_id": "p", "t_start": "soon"})
    assert info.value.field == "Arm.t_start"


def test_constructor_validates_too():
    with pytest.raises(WireError, match=r"CellSetpoint\.p\[0\]: must be finite"):
        CellSetpoint("p", 0, 0.0, (math.nan, 0.0), (0.0, 0.0), (0.0, 0.0))


def test_error_reply_from_exception_kinds():
    assert ErrorReply.from_exception(BadInput("x")).kind == "bad_request"
    assert ErrorReply.from_exception(Infeasible("x")).kind == "infeasible"
    assert ErrorReply.from_exception(SolverFailure("x")).kind == "failed"
    crash = ErrorReply.from_exception(ZeroDivisionError("boom"))
    assert (crash.kind, crash.message) == ("failed", "ZeroDivisionError: boom")


def test_plan_query_splits_service_keys():
    q = PlanQuery.from_bytes(b'{"vehicle": "seven_cell", "method": "linear", "rate_hz": 100}')
    assert (dict(q.request), q.method, q.rate_hz) == ({"vehicle": "seven_cell"}, "linear", 100.0)
    assert PlanQuery.from_dict({"vehicle": "v"}).method == "ocp"
    with pytest.raises(WireError, match=r"PlanQuery.method: 'fast' is not one of: ipopt, linear, ocp$"):
        PlanQuery.from_dict({"method": "fast"})
    with pytest.raises(WireError, match=r"PlanQuery.rate_hz: expected float > 0.0, got 0$"):
        PlanQuery.from_dict({"rate_hz": 0})
    with pytest.raises(WireError, match=r"request: expected an object, got list"):
        PlanQuery.from_bytes(b"[]")


def test_decode_plan_reply():
    assert decode_plan_reply(b'{"schema": "atugv.plan/1", "id": "x"}') == {"schema": "atugv.plan/1", "id": "x"}
    assert decode_plan_reply(ErrorReply("infeasible", "m").to_bytes()) == ErrorReply("infeasible", "m")
    with pytest.raises(WireError, match=r"reply: neither a plan document"):
        decode_plan_reply(b"{}")


def test_states_watched_for_a_stop_tolerate_new_keys_commands_do_not():
    from runtime.wire import GatewayState, GatewayStatus

    st = GatewayStatus.from_bytes(b'{"t": 1, "state": "fault", "plan_id": "p", "new": 1, "counters": {"applied": 2, "later": 0}}')
    assert (st.state, st.plan_id, st.counters.applied) == (GatewayState.FAULT, "p", 2)
    assert GatewayStatus.from_bytes(b'{"t": 1, "state": "hold"}').plan_id is None  # an older gateway
    with pytest.raises(WireError, match=r"^GatewayStatus\.state: 'melted' is not one of: "):
        GatewayStatus.from_bytes(b'{"t": 1, "state": "melted"}')
    with pytest.raises(WireError, match=r"^Arm\.new: unknown key"):
        Arm.from_bytes(b'{"plan_id": "p", "t_start": 1, "new": 1}')


def test_numpy_numbers_encode_as_json_numbers():
    import numpy as np

    from runtime.wire import AgentState, Mode

    sp = CellSetpoint("p", 1, np.float64(2.5), (np.float64(1), np.float32(0.5)), (0.0, 0.0), (0.0, 0.0))
    assert CellSetpoint.from_bytes(sp.to_bytes()) == CellSetpoint("p", 1, 2.5, (1.0, 0.5), (0.0, 0.0), (0.0, 0.0))
    state = AgentState(1.0, 3, Mode.TRACKING, "p", 7, (0.1, 0.2), float("nan"), 0, 1)
    assert state.error is None  # unknown is null on the wire
    assert AgentState.from_bytes(state.to_bytes()) == state
