"""Property-based fuzzing (hypothesis, bounded examples) of every input surface.

Each surface gets valid inputs mutated at random places (a value replaced by any JSON value -
NaN, huge numbers, strings, nesting -, a key deleted or added) and raw byte edits of the files.
The contract checked: a typed, clear error (``BadInput`` -> exit 2 / error reply, an
``unreadable``/failed verification report, a dropped message counted in the status) or a valid
result - never another exception, a hang or an unsafe command. Inputs that once failed are kept
in tests/regressions/ and replayed by tests/planner/test_fuzz_regressions.py."""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.errors import AtugvError, BadInput
from planner.formats.schema import load_table_file

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
VEHICLES = ROOT / "configs" / "vehicles"
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])
FUZZ_SLOW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                            HealthCheck.function_scoped_fixture])

# --- mutation strategies ---------------------------------------------------------------------

LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**20), 10**20),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0, -1, 1e308, -1e-308, 1e-9]),
    st.text(max_size=6),
)
ANY_JSON = st.recursive(LEAF, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
                        max_leaves=6)


@st.composite
def mutated(draw, base: Any, max_edits: int = 3) -> Any:
    """``base`` (deep-copied) with 1..max_edits random edits at random depths."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_edits))):
        parent, key, node = None, None, doc
        while isinstance(node, (dict, list)) and node and draw(st.integers(0, 4)) != 0:
            parent, key = node, draw(st.sampled_from(list(node.keys()) if isinstance(node, dict) else range(len(node))))
            node = node[key]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if parent is None:
            if op == "replace":
                doc = draw(ANY_JSON)
            elif isinstance(doc, dict):
                doc[draw(st.text(max_size=5))] = draw(ANY_JSON)
            continue
        if op == "replace":
            parent[key] = draw(ANY_JSON)
        elif op == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=5))] = draw(ANY_JSON)
        else:
            parent.insert(key, draw(ANY_JSON))
    return doc


@st.composite
def byte_edits(draw, text: bytes, max_edits: int = 4) -> bytes:
    """``text`` with a few bytes replaced, deleted, inserted, or cut short."""
    data = bytearray(text)
    for _ in range(draw(st.integers(1, max_edits))):
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        op = draw(st.sampled_from(["replace", "delete", "insert", "truncate"]))
        if op == "replace":
            data[pos] = draw(st.integers(0, 255))
        elif op == "delete":
            del data[pos]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=4))
        else:
            del data[pos:]
    return bytes(data)


def dumps_any(doc: Any) -> bytes:
    """JSON with NaN/Infinity allowed (what a hostile sender can put on the wire)."""
    return json.dumps(doc, allow_nan=True).encode()


# --- request files and query payloads ---------------------------------------------------------

SCENARIO_TABLES = {p.stem: load_table_file(p) for p in sorted(SCENARIOS.glob("*.toml"))}


@pytest.fixture(scope="module")
def planner_obj():
    from planner.api import Planner

    return Planner()


@pytest.mark.timeout(120)
@FUZZ_SLOW
@given(data=st.data(), name=st.sampled_from(sorted(SCENARIO_TABLES)))
def test_fuzz_query_payload_through_the_service_path(planner_obj, data, name):
    """What a worker does with a query payload: PlanQuery, then the planner (linear: the
    planning itself is not what is fuzzed). Only typed errors come out."""
    from runtime.wire import ErrorReply, PlanQuery

    doc = data.draw(mutated({**SCENARIO_TABLES[name], "method": "linear", "rate_hz": 10.0}))
    payload = dumps_any(doc)
    try:
        query = PlanQuery.from_bytes(payload)
        planner_obj.plan(query.request, method="linear", rate_hz=min(max(query.rate_hz, 1.0), 20.0))
    except AtugvError as exc:
        reply = ErrorReply.from_exception(exc)
        assert reply.kind in ("bad_request", "infeasible", "failed") and reply.message
        assert "\n" not in reply.message.strip(), "error messages are one line"


@pytest.mark.timeout(60)
@FUZZ
@given(payload=st.binary(max_size=200))
def test_fuzz_query_payload_raw_bytes(payload):
    from runtime.wire import PlanQuery

    try:
        PlanQuery.from_bytes(payload)
    except BadInput:
        pass


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.data(), name=st.sampled_from(sorted(SCENARIO_TABLES)), as_json=st.booleans())
def test_fuzz_request_files(tmp_path_factory, data, name, as_json):
    from planner.request.parse import load_request

    d = tmp_path_factory.mktemp("req")
    if as_json:
        path = d / "request.json"
        path.write_bytes(dumps_any(data.draw(mutated(SCENARIO_TABLES[name]))))
    else:
        path = d / "request.toml"
        path.write_bytes(data.draw(byte_edits((SCENARIOS / f"{name}.toml").read_bytes())))
    try:
        load_request(path)
    except BadInput as exc:
        assert str(exc)


# --- vehicle files ----------------------------------------------------------------------------

VEHICLE_TABLES = {p.stem: load_table_file(p) for p in sorted(VEHICLES.glob("*.toml"))}


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.data(), name=st.sampled_from(sorted(VEHICLE_TABLES)), as_file=st.booleans())
def test_fuzz_vehicle_files_and_tables(tmp_path_factory, data, name, as_file):
    from planner.model.vehicle import load_vehicle

    try:
        if as_file:
            path = tmp_path_factory.mktemp("veh") / "vehicle.toml"
            path.write_bytes(data.draw(byte_edits((VEHICLES / f"{name}.toml").read_bytes())))
            load_vehicle(path)
        else:
            load_vehicle(data.draw(mutated(VEHICLE_TABLES[name])))
    except BadInput as exc:
        assert str(exc)


# --- plan files given to verify and stream ----------------------------------------------------


@pytest.fixture(scope="module")
def small_plan(planner_obj) -> dict:
    from planner.request.parse import load_request
    from planner.verification import verify_document

    req = load_request(SCENARIOS / "paper_experiment.toml")
    doc = planner_obj.plan(req, method="linear", rate_hz=10.0).plan
    doc["verification"] = verify_document(doc, req).to_dict()
    assert doc["verification"]["passed"] is True
    return doc


@pytest.mark.timeout(180)
@FUZZ_SLOW
@given(data=st.data(), raw=st.booleans())
def test_fuzz_plan_files_for_verify_and_stream(small_plan, tmp_path_factory, data, raw):
    from planner.documents.plan_document import read_plan
    from planner.verification import verify_file
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.streamer import Streamer

    path = tmp_path_factory.mktemp("plan") / "plan.json"
    text = json.dumps(small_plan).encode()
    path.write_bytes(data.draw(byte_edits(text)) if raw else dumps_any(data.draw(mutated(small_plan, 4))))
    report = verify_file(path)  # never raises: an unreadable/failed report instead
    assert report.to_dict()["passed"] in (True, False)
    try:
        doc = read_plan(path)
        Streamer(None, doc, StreamSettings(verify=True))  # the checks before any I/O
    except BadInput as exc:
        assert str(exc)


@pytest.mark.timeout(120)
def test_verify_and_stream_cli_on_corrupt_plans(small_plan, tmp_path):
    """The commands themselves: exit 1/2 with a message, a complete report file, no traceback."""
    import socket
    import subprocess
    import sys

    files = {
        "not_json.json": b"{\"schema\": \"atugv.plan/1\", ",
        "nan.json": json.dumps({**small_plan, "duration": float("nan")}).encode(),
        "wrong_types.json": json.dumps({**small_plan, "samples": {"t": "soon"}}).encode(),
        "binary.json": bytes(range(256)),
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    report = tmp_path / "out" / "report.json"
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "verify", str(tmp_path / "*.json"), "--report", str(report)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode in (1, 2), proc.stderr
    assert "Traceback" not in proc.stderr
    rep = json.loads(report.read_text())  # complete JSON: written atomically
    assert len(json.dumps(rep)) > 10
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for name in ("not_json.json", "wrong_types.json"):
        proc = subprocess.run([sys.executable, "-m", "atugv_cli", "stream", str(tmp_path / name),
                               "--listen", f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 2, (name, proc.returncode, proc.stderr)
        assert "Traceback" not in proc.stderr and proc.stderr.strip()


# --- setpoints and poses received by the agent ------------------------------------------------


class Sample:
    """What the agent's callbacks read of a Zenoh sample."""

    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._data = payload

    def to_bytes(self) -> bytes:
        return self._data


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.data())
def test_fuzz_agent_inputs_never_crash_and_never_command_unsafely(data):
    from planner.model.vehicle import load_vehicle
    from runtime.vehicle.agent import Mode, RobotAgent

    vehicle = load_vehicle("four_cell")
    agent = RobotAgent(None, 1, vehicle)  # callbacks and tracker only; no session needed
    now = time.time()
    good = {
        "setpoint": {"plan_id": "P", "seq": 0, "t_exec": now, "p": [0.01, 0.0], "v": [0.05, 0.0], "a": [0.0, 0.0]},
        "pose": {"t": now, "p": [0.0, 0.0], "yaw": 0.0},
        "arm": {"plan_id": "P", "t_start": now},
        "abort": {"reason": "x"},
    }
    handlers = {"setpoint": agent._on_setpoint, "pose": agent._on_pose, "arm": agent._on_arm, "abort": agent._on_abort}
    agent._on_arm(Sample(dumps_any(good["arm"])))
    agent._on_pose(Sample(dumps_any(good["pose"])))
    lim = vehicle.limits
    mono0 = time.monotonic()
    for k in range(data.draw(st.integers(1, 12))):
        kind = data.draw(st.sampled_from(sorted(handlers)))
        choice = data.draw(st.sampled_from(["good", "mutated", "bytes"]))
        payload = (dumps_any(good[kind]) if choice == "good" else dumps_any(data.draw(mutated(good[kind])))
                   if choice == "mutated" else data.draw(st.binary(max_size=64)))
        handlers[kind](Sample(payload))  # callbacks never raise
        cmd = agent.tracker.step(now + 0.001 * k, mono0 + 0.001 * k)
        assert math.isfinite(cmd.vx) and math.isfinite(cmd.vy)
        assert math.hypot(cmd.vx, cmd.vy) <= lim.v_max * (1 + 1e-9)
        if cmd.mode is not Mode.TRACKING:
            assert (cmd.vx, cmd.vy) == (0.0, 0.0)
        else:
            assert cmd.error is not None and cmd.error <= agent.settings.max_error_m
    state = agent.state(now, cmd).to_dict()
    assert state["bad"] == agent.tracker.bad and state["refused"] == agent.tracker.refused


@pytest.mark.timeout(60)
@FUZZ
@given(data=st.data())
def test_fuzz_simulator_decoders(data):
    from runtime.simulator.sim import decode_elbow_state
    from runtime.vehicle.agent import decode_sim_command

    for decode, good in ((decode_sim_command, {"t": 1.0, "v": [0.1, 0.0]}),
                         (decode_elbow_state, {"t": 1.0, "angles": {"4-1": 2.0}, "ok": True})):
        payload = data.draw(st.one_of(st.binary(max_size=64), st.builds(dumps_any, mutated(good))))
        try:
            out = decode(payload)
        except BadInput:
            continue
        flat = [out[0], *out[1].values()] if isinstance(out[1], dict) else list(out)
        assert all(math.isfinite(x) for x in flat)


# --- elbow setpoints received by the gateway --------------------------------------------------


class _Node:
    """A node that answers (fresh STATE, configured) and records what it is sent."""

    def __init__(self, node_id: int, channels: int, clock) -> None:
        self.node_id, self.clock, self.channels = node_id, clock, channels
        self.connected, self.generation = True, 1
        self.sent: list[tuple[float, ...]] = []

    def handshake(self):
        return None

    def set_angles(self, angles):
        self.sent.append(tuple(angles))
        return len(self.sent)

    def heartbeat(self):
        return None

    def estop(self, engage=True):
        return 0

    def latest(self):
        from firmware_iface.driver import NodeReading
        from firmware_iface.protocol import StatusFlag

        return NodeReading(self.clock(), 0, StatusFlag.CONFIGURED, (1.5,) * self.channels)


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.data())
def test_fuzz_gateway_inputs(data):
    from firmware_iface.servo_map import load_servo_map
    from runtime.gateway.core import Gateway, GatewayConfig

    smap = load_servo_map(ROOT / "configs" / "servo_map.toml", "seven_cell")
    clock = {"t": 1_800_000_000.0, "mono": 100.0}
    nodes = {n: _Node(n, len(smap.channels(n)), lambda: clock["mono"]) for n in smap.nodes}
    statuses: list[dict] = []
    gw = Gateway(smap, nodes, lambda d: None, statuses.append, config=GatewayConfig(),
                 wall_clock=lambda: clock["t"], mono_clock=lambda: clock["mono"])
    gw.process_inbox()
    gw.tick()
    gw.on_arm(dumps_any({"plan_id": "P", "t_start": clock["t"]}))
    gw.process_inbox()
    good_angles = {a.link: 1.5 for a in smap.links}
    good = {"plan_id": "P", "seq": 0, "t_exec": clock["t"], "angles": good_angles}
    sent = 0
    for k in range(data.draw(st.integers(1, 10))):
        kind = data.draw(st.sampled_from(["setpoint", "setpoint", "arm", "abort"]))
        base = good if kind == "setpoint" else {"plan_id": "P", "t_start": clock["t"]} if kind == "arm" else {"reason": "r"}
        choice = data.draw(st.sampled_from(["good", "mutated", "bytes"]))
        payload = (dumps_any({**base, "seq": k} if kind == "setpoint" else base) if choice == "good"
                   else dumps_any(data.draw(mutated(base))) if choice == "mutated" else data.draw(st.binary(max_size=64)))
        {"setpoint": gw.on_setpoint, "arm": gw.on_arm, "abort": gw.on_abort}[kind](payload)
        clock["t"] += 0.005
        clock["mono"] += 0.005
        gw.process_inbox()
        gw.tick()
    clock["t"] += 1.5  # the status is repeated every second with the counters
    clock["mono"] += 1.5
    gw.tick()
    sent = sum(len(n.sent) for n in nodes.values())
    # whatever was sent to a node is a calibrated, in-range angle
    for node_id, node in nodes.items():
        cals = smap.calibrations(node_id)
        for angles in node.sent:
            for cal, a in zip(cals, angles, strict=True):
                cal.check(a)
    c = gw.counters()
    assert c.applied * len(nodes) == sent
    assert statuses and statuses[-1]["counters"]["refused"] == c.refused


# --- the serial decoder -----------------------------------------------------------------------


@pytest.mark.timeout(60)
@FUZZ
@given(garbage=st.binary(max_size=300), cuts=st.lists(st.integers(1, 40), max_size=20), data=st.data())
def test_fuzz_serial_decoder_resynchronises(garbage, cuts, data):
    """Any bytes, fed in any chunks, never raise; after a delimiter the decoder is back in step:
    a valid frame that follows is decoded exactly."""
    from firmware_iface.codec import StreamDecoder, encode_packet
    from firmware_iface.messages import Heartbeat, Packet

    frame = Packet(data.draw(st.integers(1, 200)), Heartbeat())
    stream = garbage + b"\x00" + encode_packet(frame)
    dec = StreamDecoder()
    out, pos = [], 0
    for c in cuts + [len(stream)]:
        out += dec.feed(stream[pos:pos + c])
        pos += c
        if pos >= len(stream):
            break
    assert out and out[-1] == frame
    assert dec.stats.bytes == len(stream)
    assert dec.stats.frames + dec.stats.error_count == len(out)
