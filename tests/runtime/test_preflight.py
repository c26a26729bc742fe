"""Pre-flight conditions on what the live vehicle reports (runtime.streaming.preflight.evaluate)."""

from __future__ import annotations

import copy
import threading
import time

import msgspec
import pytest
from conftest import free_port

from planner.documents.plan_document import PlanDocument
from runtime import keys
from runtime.streaming.preflight import PreflightFailed, PreflightSettings, _Heard, evaluate, listen
from runtime.wire import AgentState, GatewayState, GatewayStatus, Mode
from runtime.zenoh_bridge import open_session, peer_settings, wait_matched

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


class _Agents:
    """Publishes every cell's state (20 Hz, on its own session) with a pose ``pose_age_s`` old."""

    def __init__(self, session, cells) -> None:
        self.pubs = {c: session.declare_publisher(keys.agent_state_key(c)) for c in cells}
        self.pose_age_s = 0.5
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.05):
            for c, pub in self.pubs.items():
                pub.put(AgentState(time.time(), c, Mode.IDLE, None, -1, (0.0, 0.0), None, 0, 0, 0, 0,
                                   (0.0, 0.0), self.pose_age_s, 1.0, 1.0).to_bytes())


@pytest.mark.slow
def test_listen_waits_for_a_pose_that_was_stale_when_first_heard():
    """A moment without motion capture (a loaded machine) is waited out, not reported: the
    agents' stale poses are heard, then fresh ones, and only the fresh ones are judged."""
    port, cells = free_port(), (1, 2)
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as ground, \
            open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as vehicle:
        agents = _Agents(vehicle, cells)
        heard: list[_Heard] = []
        waiting = threading.Thread(target=lambda: heard.append(listen(ground, cells, False, 60.0, 0.3)), daemon=True)
        waiting.start()
        try:
            assert all(wait_matched(pub, 20) for pub in agents.pubs.values()), "the pre-flight's subscription"
            # a second subscriber on the pre-flight's session hears what it hears
            stale: dict[int, int] = {c: 0 for c in cells}
            enough = threading.Event()

            def count(sample) -> None:
                st = AgentState.from_bytes(sample.payload.to_bytes())
                stale[st.cell] += st.pose_age_s == 0.5
                if min(stale.values()) >= 10:
                    enough.set()

            counter = ground.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", count)
            agents.thread.start()
            assert enough.wait(30), stale  # ten stale states per cell, each of which would end an unconditional wait
            counter.undeclare()
            assert waiting.is_alive() and not heard, "listen returned on a stale pose"
            agents.pose_age_s = 0.01
            waiting.join(20)
            assert heard, "listen did not return on fresh poses"
        finally:
            agents.stop.set()
    assert set(heard[0].states) == set(cells) and all(st.pose_age_s == 0.01 for st in heard[0].states.values())


@pytest.mark.slow
def test_listen_returns_a_pose_stale_throughout_after_wait_s():
    port, cells = free_port(), (1, 2)
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as ground, \
            open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as vehicle:
        agents = _Agents(vehicle, cells)
        agents.thread.start()
        try:
            t0 = time.monotonic()
            heard = listen(ground, cells, False, 3.0, 0.3)
            waited = time.monotonic() - t0
        finally:
            agents.stop.set()
    assert waited >= 3.0 and set(heard.states) == set(cells)
    assert all(st.pose_age_s == 0.5 for st in heard.states.values())
