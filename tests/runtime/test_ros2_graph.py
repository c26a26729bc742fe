"""rmw_zenoh's graph liveliness tokens (runtime/vehicle/ros2_graph.py) against rmw_zenoh's design
document (ros2/rmw_zenoh docs/design.md, "Graph Cache", at commit 2feea92b2e423b74ae2a4c0171c56ac851db45af):
the document's own examples rebuilt; then the tokens an ``atugv agent`` and an ``atugv sim``
process declare with ``--ros2-keys rmw_zenoh``, received by a real Zenoh liveliness subscriber and
parsed with a parser written from the document (``parse_token`` below, not the module's code),
field by field; and gone when the processes stop."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading

import pytest
import zenoh
from conftest import THREE_CELL, free_port

from runtime.vehicle.ros2_graph import DESIGN_DOC, Endpoint, GraphNode, Qos, mangle
from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, Ros2Settings
from runtime.zenoh_bridge import open_session, peer_settings

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # the document's std_msgs/msg/String


def test_the_design_documents_examples():
    """The document's ``listener`` node and its ``chatter`` subscription, byte for byte."""
    assert "2feea92b2e423b74ae2a4c0171c56ac851db45af" in DESIGN_DOC
    listener = GraphNode("listener", "/", (Endpoint("MS", "/chatter", "std_msgs/msg/String"),))
    node, sub = listener.tokens(2, "aac3178e146ba6f1fc6e6a4085e77f21")
    assert node == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    # the document's subscription has entity id 10 (rclcpp's parameter services come first); ours is 1
    assert sub == ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/1/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
                   f"{STRING_HASH}/::,10:,:,:,,")


@pytest.mark.parametrize("qos, text", [
    (Qos(), "::,10:,:,:,,"),
    (Qos(depth=42), "::,:,:,:,,"),  # all rmw_zenoh's defaults
    (Qos(reliability=2, durability=1, history=2, depth=5), "2:1:2,5:,:,:,,"),
])
def test_compact_qos(qos, text):
    assert qos.keyexpr() == text


@pytest.mark.parametrize("name, mangled", [("/robot1/cmd_vel", "%robot1%cmd_vel"), ("/", "%"), ("", "%"), ("/robot1", "%robot1")])
def test_mangle(name, mangled):
    assert mangle(name) == mangled


@pytest.mark.parametrize("kw, match", [
    ({"name": "1agent", "namespace": "/"}, "node name"),
    ({"name": "a-b", "namespace": "/"}, "node name"),
    ({"name": "a", "namespace": "robot1"}, "must start with '/'"),
])
def test_bad_nodes_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        GraphNode(endpoints=(), **kw)


# ---- a parser written from the document alone ----
# node:   @ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/<entity_kind>/<mangled_enclave>/<mangled_namespace>/<node_name>
# entity: ... /<node_name>/<mangled_qualified_name>/<type_name>/<type_hash>/<qos>
DOC_KINDS = {"NN", "MP", "MS", "SS", "SC"}
HASH = re.compile(r"RIHS01_[0-9a-f]{64}")
DDS_TYPE = re.compile(r"[a-z0-9_]+::msg::dds_::[A-Za-z0-9]+_")


def parse_token(key: str) -> dict:
    parts = key.split("/")
    assert parts[0] == "@ros2_lv", key
    assert len(parts) in (9, 13), key
    tok = {"domain_id": int(parts[1]), "session_id": parts[2], "node_id": int(parts[3]), "entity_id": int(parts[4]),
           "kind": parts[5], "enclave": parts[6].replace("%", "/"), "namespace": parts[7].replace("%", "/"), "node": parts[8]}
    assert tok["kind"] in DOC_KINDS, key
    assert (tok["kind"] == "NN") == (len(parts) == 9), key
    if len(parts) == 13:
        rel, dur, hist, deadline, lifespan, liveliness = parts[12].split(":")  # rmw_zenoh's compact QoS
        kind, depth = hist.split(",")
        tok.update(topic=parts[9].replace("%", "/"), type_name=parts[10], type_hash=parts[11],
                   qos={"reliability": int(rel or 1), "durability": int(dur or 2), "history": int(kind or 1), "depth": int(depth or 42),
                        "deadline": deadline, "lifespan": lifespan, "liveliness": liveliness})
    return tok


class Tokens:
    """Every graph token seen by a liveliness subscriber (history: those already declared too)."""

    def __init__(self, session, key_expr):
        self.cond = threading.Condition()
        self.alive: set[str] = set()
        self.ever: set[str] = set()
        self.sub = session.liveliness().declare_subscriber(key_expr, self._cb, history=True)

    def _cb(self, sample):
        with self.cond:
            k = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(k)
                self.ever.add(k)
            else:
                self.alive.discard(k)
            self.cond.notify_all()

    def wait(self, pred, timeout):
        with self.cond:
            assert self.cond.wait_for(lambda: pred(self), timeout), sorted(self.alive)


def _spawn(argv):
    return subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_agent_and_sim_declare_the_documented_tokens(tmp_path):
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    ep = f"tcp/127.0.0.1:{free_port()}"
    rig = ["--profile", "ros2", "--ros2-keys", "rmw_zenoh", "--ros-domain-id", "7", "--vehicle", str(vfile), "--connect", ep]
    procs = {}
    with open_session(peer_settings(listen=[ep])) as b:
        tokens = Tokens(b, "@ros2_lv/7/**")
        commands: dict[str, int] = {}
        data = b.declare_subscriber("7/robot1/cmd_vel/**", lambda s: commands.__setitem__(str(s.key_expr), 1))
        try:
            procs["agent"] = _spawn(["agent", "--cell", "1", *rig])
            procs["sim"] = _spawn(["sim", "--seed", "1", *rig])
            # the agent: a node and two endpoints; the simulator: a node and two endpoints per robot
            tokens.wait(lambda t: len(t.alive) == 3 + 7, 60)
            with tokens.cond:
                seen = sorted(tokens.alive)
            peers = {str(z) for z in b.info.peers_zid()}
        finally:
            for p in procs.values():
                p.send_signal(signal.SIGTERM)
            errs = {k: p.communicate(timeout=30)[1] for k, p in procs.items()}
        tokens.wait(lambda t: not t.alive, 30)  # undeclared on a clean stop
        assert tokens.ever == set(seen)
        data.undeclare()
        tokens.sub.undeclare()
    assert all(p.returncode == 0 for p in procs.values()), errs

    parsed = [parse_token(k) for k in seen]
    assert {t["domain_id"] for t in parsed} == {7}
    nodes = {t["node"]: t for t in parsed if t["kind"] == "NN"}
    assert set(nodes) == {"atugv_agent_1", "atugv_sim"}
    assert nodes["atugv_agent_1"]["namespace"] == "/robot1" and nodes["atugv_sim"]["namespace"] == "/"
    sessions = {n: t["session_id"] for n, t in nodes.items()}
    assert set(sessions.values()) == peers and len(peers) == 2  # each process's own Zenoh session id
    for name, node in nodes.items():
        assert node["entity_id"] == node["node_id"]  # a node's token repeats its id
        mine = [t for t in parsed if t["node"] == name]
        assert all(t["session_id"] == node["session_id"] and t["node_id"] == node["node_id"] and t["enclave"] == "/"
                   and t["namespace"] == node["namespace"] for t in mine)
        assert len({t["entity_id"] for t in mine}) == len(mine)  # unique ids in the node
    endpoints = {(t["node"], t["kind"], t["topic"]): t for t in parsed if t["kind"] != "NN"}
    want = {("atugv_agent_1", "MP", "/robot1/cmd_vel"): TWIST, ("atugv_agent_1", "MS", "/robot1/pose"): POSE_STAMPED}
    for c in (1, 2, 3):
        want[("atugv_sim", "MP", f"/robot{c}/pose")] = POSE_STAMPED
        want[("atugv_sim", "MS", f"/robot{c}/cmd_vel")] = TWIST
    assert set(endpoints) == set(want)
    for k, t in endpoints.items():
        pkg, _, name = want[k].split("/")
        assert t["type_name"] == f"{pkg}::msg::dds_::{name}_" and DDS_TYPE.fullmatch(t["type_name"]), t
        assert HASH.fullmatch(t["type_hash"]), t
        assert t["qos"] == {"reliability": 1, "durability": 2, "history": 1, "depth": 10,
                            "deadline": ",", "lifespan": ",", "liveliness": ",,"}, t
    # the announced type and hash are those of the data the agent publishes (a subscriber matching the
    # token's type matches the data key)
    assert commands, "the agent published no command"
    twist = endpoints[("atugv_agent_1", "MP", "/robot1/cmd_vel")]
    assert set(commands) == {f"7/robot1/cmd_vel/{twist['type_name']}/{twist['type_hash']}"}
    assert twist["type_hash"] == Ros2Settings(key_format="rmw_zenoh", domain_id=7).key("robot1", "cmd_vel", TWIST).rsplit("/", 1)[1]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_no_graph_tokens_with_the_bridge_key_format(tmp_path):
    """zenoh-bridge-ros2dds announces the ROS graph on DDS itself: no ``@ros2_lv`` tokens then."""
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[ep])) as b:
        tokens = Tokens(b, "@ros2_lv/**")
        alive = Tokens(b, "atugv/alive/agent/1")
        agent = _spawn(["agent", "--cell", "1", "--profile", "ros2", "--vehicle", str(vfile), "--connect", ep])
        try:
            alive.wait(lambda t: bool(t.alive), 60)  # the agent is up (its tokens are declared before this one)
        finally:
            agent.send_signal(signal.SIGTERM)
            err = agent.communicate(timeout=30)[1]
        assert agent.returncode == 0, err
        assert not tokens.ever
        tokens.sub.undeclare()
        alive.sub.undeclare()
