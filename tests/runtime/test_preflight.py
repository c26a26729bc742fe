"""Pre-flight conditions on what the live vehicle reports (runtime.streaming.preflight.evaluate)."""

from __future__ import annotations

import copy

import pytest

from planner.documents.plan_document import PlanDocument
from runtime.streaming.preflight import PreflightFailed, PreflightSettings, _Heard, evaluate
from runtime.wire import AgentState, GatewayState, GatewayStatus, Mode

NOW = 1000.0


@pytest.fixture(scope="module")
def doc(scenario_plan) -> PlanDocument:
    """The door plan (seven cells, four powered, five motorized links)."""
    return PlanDocument.of(scenario_plan("door", "linear").plan)


def _ready(doc: PlanDocument) -> _Heard:
    states = {c: AgentState(NOW, c, Mode.IDLE, None, -1, (0.0, 0.0), None, 0, 0, 0, 0,
                            tuple(doc.samples.position(c)[0].tolist()), 0.01, doc.limits.v_max, doc.limits.a_max)
              for c in doc.vehicle.powered}
    gw = GatewayStatus(NOW, GatewayState.IDLE, "ready", None, vehicle=doc.vehicle.name, links=doc.vehicle.motorized_links)
    return _Heard(states, gw)


def test_a_ready_vehicle_passes(doc):
    report = evaluate(doc, _ready(doc), PreflightSettings(), now=NOW)
    assert set(report.distances) == set(doc.vehicle.powered) and max(report.distances.values()) < 1e-9
    assert report.gateway_state == "idle"


def _state(heard: _Heard, cell: int, **changes) -> None:
    import msgspec

    heard.states[cell] = msgspec.structs.replace(heard.states[cell], **changes)


CASES = [
    ("no state", lambda h, d: h.states.pop(d.vehicle.powered[1]), r"cell {c1}: no state from its agent within 2 s"),
    ("no pose", lambda h, d: _state(h, d.vehicle.powered[0], pose=None, pose_age_s=None), r"cell {c0}: its agent has no pose"),
    ("stale pose", lambda h, d: _state(h, d.vehicle.powered[0], pose_age_s=0.5), r"cell {c0}: pose 0\.50 s old \(limit 0\.3 s\)"),
    ("old state", lambda h, d: _state(h, d.vehicle.powered[0], t=NOW - 1.0), r"cell {c0}: pose 1\.01 s old"),
    ("displaced", lambda h, d: _state(h, d.vehicle.powered[2], pose=(h.states[d.vehicle.powered[2]].pose[0] + 0.06,
                                                                      h.states[d.vehicle.powered[2]].pose[1])),
     r"cell {c2}: at \(.*\), 0\.060 m from the plan's start \(.*\) \(tolerance 0\.05 m\)"),
    ("slow agent", lambda h, d: _state(h, d.vehicle.powered[0], v_max=0.1), r"cell {c0}: agent v_max 0\.1 below the plan's"),
    ("no gateway", lambda h, d: setattr(h, "gateway", None), r"servo gateway: no status within 2 s"),
    ("gateway fault", lambda h, d: setattr(h, "gateway", GatewayStatus(NOW, GatewayState.FAULT, "node 7 silent", None,
                                                                       vehicle=d.vehicle.name, links=d.vehicle.motorized_links)),
     r"servo gateway: fault \(node 7 silent\)"),
    ("other vehicle", lambda h, d: setattr(h, "gateway", GatewayStatus(NOW, GatewayState.IDLE, "", None, vehicle="four_cell",
                                                                       links=d.vehicle.motorized_links)),
     r"servo gateway: drives vehicle 'four_cell', the plan is for 'seven_cell'"),
    ("missing link", lambda h, d: setattr(h, "gateway", GatewayStatus(NOW, GatewayState.IDLE, "", None, vehicle=d.vehicle.name,
                                                                      links=d.vehicle.motorized_links[1:])),
     r"servo gateway: no servo for link\(s\) {l0}"),
    ("extra link", lambda h, d: setattr(h, "gateway", GatewayStatus(NOW, GatewayState.IDLE, "", None, vehicle=d.vehicle.name,
                                                                    links=(*d.vehicle.motorized_links, "9-1"))),
     r"servo gateway: drives link\(s\) 9-1 the plan does not move"),
]


@pytest.mark.parametrize("name, change, match", CASES, ids=[c[0] for c in CASES])
def test_each_cause_is_named(doc, name, change, match):
    heard = _ready(doc)
    change(heard, doc)
    p = doc.vehicle.powered
    pattern = match.format(c0=p[0], c1=p[1], c2=p[2], l0=doc.vehicle.motorized_links[0])
    with pytest.raises(PreflightFailed, match=rf"^plan {doc.id}: not ready to arm: (.*; )?{pattern}"):
        evaluate(doc, heard, PreflightSettings(), now=NOW)


def test_every_cause_in_one_message(doc):
    heard = _ready(doc)
    heard.states.pop(doc.vehicle.powered[0])
    heard.gateway = None
    with pytest.raises(PreflightFailed) as err:
        evaluate(doc, heard, PreflightSettings(), now=NOW)
    assert str(err.value).count(";") == 1 and "\n" not in str(err.value)


@pytest.mark.parametrize("kw, match", [
    (dict(start_tolerance_m=0.0), r"--start-tolerance: must be > 0"),
    (dict(max_pose_age_s=float("nan")), r"max_pose_age_s: must be > 0"),
    (dict(wait_s=-1), r"--alive-timeout: must be > 0"),
])
def test_settings_errors(kw, match):
    with pytest.raises(PreflightFailed.__mro__[1], match=match):
        PreflightSettings(**kw)


def test_unknown_keys_of_newer_agents_do_not_break_it(doc):
    heard = copy.deepcopy(_ready(doc))
    state = heard.states[doc.vehicle.powered[0]]
    again = AgentState.from_bytes(state.to_bytes()[:-1] + b',"battery":0.8}')
    assert again == state
