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
        (_with(extra=1), r"CellSetpoint\.extra: unknown key \(allowed: plan_id, seq, t_exec, p, v, a\)"),
        (_with(a=KeyError), r"CellSetpoint\.a: required"),
        (_with(seq=1.0), r"CellSetpoint\.seq: expected an integer, got float"),
        (_with(seq=True), r"CellSetpoint\.seq: expected an integer, got bool"),
        (_with(seq=-1), r"CellSetpoint\.seq: must be >= 0"),
        (_with(plan_id=""), r"CellSetpoint\.plan_id: must not be empty"),
        (_with(plan_id=7), r"CellSetpoint\.plan_id: expected a string, got int"),
        (_with(t_exec="1"), r"CellSetpoint\.t_exec: expected a number, got str"),
        (_with(p=[1, 2, 3]), r"CellSetpoint\.p: expected \[x, y\]"),
        (_with(v=[1, None]), r"CellSetpoint\.v\[1\]: expected a number, got NoneType"),
        (_with(a=[math.inf, 0]), r"CellSetpoint\.a\[0\]: must be finite"),
        ([1, 2], r"CellSetpoint: expected an object, got list"),
    ],
)
def test_cell_setpoint_rejects(table, match):
    with pytest.raises(WireError, match=match):
        CellSetpoint.from_dict(table)


@pytest.mark.parametrize(
    "payload, match",
    [
        (b'{"plan_id":"p","seq":0,"t_exec":NaN,"p":[0,0],"v":[0,0],"a":[0,0]}', r"CellSetpoint\.t_exec: must be finite"),
        (b'{"plan_id":"p","seq":0,"t_exec":1,"p":[Infinity,0],"v":[0,0],"a":[0,0]}', r"CellSetpoint\.p\[0\]: must be finite"),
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
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": {"5_1": 0.1}}, r"ElbowSetpoints\.angles: link name '5_1'"),
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": {"5-1": "x"}}, r"ElbowSetpoints\.angles\.5-1: expected a number"),
        (ElbowSetpoints, {"plan_id": "p", "seq": 0, "t_exec": 1, "angles": [0.1]}, r"ElbowSetpoints\.angles: expected an object"),
        (Arm, {"plan_id": "p"}, r"Arm\.t_start: required"),
        (Arm, {"plan_id": "p", "t_start": 1, "seq": 0}, r"Arm\.seq: unknown key \(allowed: plan_id, t_start\)"),
        (Abort, {}, r"Abort\.reason: required"),
        (Abort, {"reason": 3}, r"Abort\.reason: expected a string"),
        (ErrorReply, {"error": {"kind": "oops", "message": ""}}, r"ErrorReply\.error\.kind: 'oops' is not one of: bad_request, infeasible, failed"),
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
    with pytest.raises(WireError, match=r"method: 'fast' is not one of: ocp, ipopt, linear"):
        PlanQuery.from_dict({"method": "fast"})
    with pytest.raises(WireError, match=r"rate_hz: must be > 0"):
        PlanQuery.from_dict({"rate_hz": 0})
    with pytest.raises(WireError, match=r"request: expected an object, got list"):
        PlanQuery.from_bytes(b"[]")


def test_decode_plan_reply():
    assert decode_plan_reply(b'{"schema": "atugv.plan/1", "id": "x"}') == {"schema": "atugv.plan/1", "id": "x"}
    assert decode_plan_reply(ErrorReply("infeasible", "m").to_bytes()) == ErrorReply("infeasible", "m")
    with pytest.raises(WireError, match=r"reply: neither a plan document"):
        decode_plan_reply(b"{}")
