"""Clients that are not ours (issue 25, section 3): Foxglove's own JavaScript packages from npm.

``@foxglove/ws-protocol``'s ``FoxgloveClient`` (the protocol's reference client; over ``ws`` it
offers only ``foxglove.websocket.v1``) connects to ``atugv view`` during a run streamed by
``atugv stream`` (``atugv sim``, three ``atugv agent`` with the ROS 2 profile, ``atugv record --ros2``,
all processes on real Zenoh over 127.0.0.1) and decodes the scene with the schemas the server
advertised (protobufjs). ``@mcap/core``'s ``McapIndexedReader`` (zstd chunks by ``fzstd``) and its
``McapStreamReader`` read every MCAP the product writes (``atugv record``, the demo's run log,
``atugv export``), each message decoded (protobufjs, JSON, CDR by ``@foxglove/rosmsg2-serialization``)
and compared with what the Python readers decode from the same file.

The packages (tests/node/package.json, pinned by its package-lock.json) are installed by ``npm ci``
into ``~/.cache/atugv-node/<hash of the lock>`` (``ATUGV_NODE_CACHE`` to move it), once, under a
file lock, within ``INSTALL_TIMEOUT_S``; the scripts are tests/node/*.cjs. Skipped, saying so,
only where node or npm is absent; an install that fails is a failure."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from conftest import ROOT, THREE_CELL, free_port
from test_foxglove import CORRIDOR, SCENE_TOPICS, Seen, read_mcap

from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.documents.plan_file import write_plan
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

NODE_DIR = ROOT / "tests" / "node"
INSTALL_TIMEOUT_S = 300.0  # npm ci of 18 small packages: seconds with a warm npm cache, a minute cold
LOCK_WAIT_S = INSTALL_TIMEOUT_S + 30.0  # another test process installing the same lock


def _tools() -> tuple[str, str]:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"{'node' if node is None else 'npm'} is not installed: Foxglove's JavaScript clients cannot run here")
    out = subprocess.run([node, "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    major = int(out.lstrip("v").split(".")[0])
    assert major >= 20, f"node {out}: @foxglove/rosmsg2-serialization 3.1 needs node >= 20"
    return node, npm


@pytest.fixture(scope="module")
def node_env():
    """(node, environment with NODE_PATH at the installed packages)."""
    node, npm = _tools()
    pkg, lock = NODE_DIR / "package.json", NODE_DIR / "package-lock.json"
    key = hashlib.sha256(pkg.read_bytes() + lock.read_bytes()).hexdigest()[:16]
    root = Path(os.environ.get("ATUGV_NODE_CACHE") or Path.home() / ".cache" / "atugv-node")
    root.mkdir(parents=True, exist_ok=True)
    cache = root / key
    with open(root / f".{key}.lock", "w") as lf:
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(lf, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                assert time.monotonic() < deadline, f"{root}/.{key}.lock held for {LOCK_WAIT_S:.0f} s by another install"
                time.sleep(0.5)  # polling a lock another process holds
        if not (cache / ".installed").is_file():
            tmp = root / f".{key}.{os.getpid()}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            shutil.copy(pkg, tmp)
            shutil.copy(lock, tmp)
            try:
                proc = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts", "--loglevel=error",
                                       "--fetch-timeout=60000", "--fetch-retries=2"],
                                      cwd=tmp, capture_output=True, text=True, timeout=INSTALL_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                shutil.rmtree(tmp, ignore_errors=True)
                pytest.fail(f"npm ci did not finish in {INSTALL_TIMEOUT_S:.0f} s: is the npm registry reachable (npm config get registry)?")
            if proc.returncode != 0:
                shutil.rmtree(tmp, ignore_errors=True)
                pytest.fail(f"npm ci failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")
            (tmp / ".installed").write_text(proc.stdout)
            shutil.rmtree(cache, ignore_errors=True)
            os.rename(tmp, cache)
    return node, {**os.environ, "NODE_PATH": str(cache / "node_modules")}


def read_with_typescript(node_env, *paths: Path) -> dict[str, dict]:
    """Each file as @mcap/core read and decoded it (tests/node/read_mcap.cjs), by path."""
    node, env = node_env
    proc = subprocess.run([node, str(NODE_DIR / "read_mcap.cjs"), *map(str, paths)], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return {d["path"]: d for d in map(json.loads, proc.stdout.splitlines())}


def proto_plain(msg) -> dict:
    """A protobuf message as protobufjs' ``toObject(..., {defaults: true, longs: Number, enums: String})``
    gives it: every field by its JSON name, enums by name, bytes as lists, unset messages None."""
    out = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        if f.is_repeated:
            out[f.json_name] = [_field(f, x) for x in v]
        elif f.type == f.TYPE_MESSAGE and not msg.HasField(f.name):
            out[f.json_name] = None  # an unset message field
        else:
            out[f.json_name] = _field(f, v)
    return out


def _field(f, v):
    if f.type == f.TYPE_MESSAGE:
        return proto_plain(v)
    if f.type == f.TYPE_ENUM:
        return f.enum_type.values_by_number[v].name
    if f.type == f.TYPE_BYTES:
        return list(v)
    return v


def ros_plain(msg, fields):
    """Dotted ``fields`` of a decoded ROS 2 message."""
    out = {}
    for path in fields:
        v = msg
        for part in path.split("."):
            v = v[part] if isinstance(v, dict) else getattr(v, part)
        out[path] = v
    return out


ROS_FIELDS = {"geometry_msgs/msg/PoseStamped": ("header.frame_id", "header.stamp.sec", "header.stamp.nanosec", "pose.position.x",
                                                "pose.position.y", "pose.orientation.z", "pose.orientation.w"),
              "geometry_msgs/msg/Twist": ("linear.x", "linear.y", "angular.z")}


def assert_same_as_python(ts: dict, path: Path) -> set[str]:
    """What @mcap/core decoded from ``path`` is what the Python readers decode: the same topics,
    schemas and counts, every message decoded by the stream reader too, and each topic's first
    and last message equal field by field (JSON ones valid against their channel's JSON Schema).
    Returns the file's topics."""
    summary, channels, msgs = read_mcap(path)
    assert ts["compression"] == ["zstd"] and ts["chunks"] == len(summary.chunk_indexes) > 0, ts["compression"]
    assert ts["messages"] == ts["streamMessages"] == len(msgs) == summary.statistics.message_count
    assert set(ts["topics"]) == set(channels)
    by_topic: dict[str, list] = {}
    for topic, _t, m in msgs:
        by_topic.setdefault(topic, []).append(m)
    for topic, (schema, ch) in channels.items():
        got = ts["topics"][topic]
        assert (got["schemaName"], got["schemaEncoding"], got["messageEncoding"]) == (schema.name, schema.encoding, ch.message_encoding)
        assert got["count"] == len(by_topic[topic]), topic
        for which, m in (("first", by_topic[topic][0]), ("last", by_topic[topic][-1])):
            if ch.message_encoding == "json":
                assert got[which] == m, (topic, which)
                jsonschema.validate(m, json.loads(schema.data))  # the typed schema holds what the topic carries
            elif ch.message_encoding == "protobuf":
                assert got[which] == proto_plain(m), (topic, which)
            else:
                fields = ROS_FIELDS[schema.name]
                assert ros_plain(got[which], fields) == ros_plain(m, fields), (topic, which)
    return set(channels)


def _spawn(argv, **kw):
    return subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw)


def _lines(proc) -> queue.Queue:
    q: queue.Queue = queue.Queue()

    def pump():
        for line in proc.stdout:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [0.5, 0.2]}, "corridor": CORRIDOR}
    return write_plan(tmp_path_factory.mktemp("plan") / "plan.json", Planner().plan(req, method="linear").plan)


@pytest.mark.realtime
@pytest.mark.timeout(400)
def test_foxglove_ws_protocol_client_decodes_the_live_scene_and_mcap_core_reads_the_recording(node_env, plan_file, tmp_path):
    node, env = node_env
    doc = PlanDocument.from_json(Path(plan_file).read_bytes())
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    out = tmp_path / "run.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    rig = ["--profile", "ros2", "--vehicle", str(vfile), "--connect", ep]
    procs: dict[str, subprocess.Popen] = {}
    client = None
    with open_session(peer_settings(listen=[ep])) as b:
        seen = Seen(b, ["atugv/state/agent/*"])
        try:
            procs["sim"] = _spawn(["sim", "--seed", "5", *rig])
            procs.update({f"agent{c}": _spawn(["agent", "--cell", str(c), *rig]) for c in (1, 2, 3)})
            procs["record"] = _spawn(["record", "-o", str(out), "--ros2", "--connect", ep])
            assert "recording" in procs["record"].stderr.readline()
            procs["view"] = _spawn(["view", "--view-port", str(port), "--ros2", "--connect", ep])
            assert f"ws://127.0.0.1:{port}" in procs["view"].stderr.readline()
            client = subprocess.Popen([node, str(NODE_DIR / "view_client.cjs"), f"ws://127.0.0.1:{port}", "180"],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            lines = _lines(client)
            first = lines.get(timeout=60)
            assert first is not None and "subscribed" in json.loads(first), first  # every scene topic advertised, subscribed
            seen.wait_for_poses(60)  # every agent has its robot's pose: the pre-flight can pass
            stream = subprocess.run([sys.executable, "-m", "atugv_cli", "stream", str(plan_file), "--start-in", "0.5",
                                     "--alive-timeout", "30", "--connect", ep], capture_output=True, text=True, timeout=120)
            assert stream.returncode == 0, stream.stderr
            # the client answers by its own timeout (180 s from its start) at the latest, with what it
            # saw: a failure then says which topic or log line never came
            last = lines.get(timeout=200)
            assert last is not None, client.stderr.read() if client.poll() is not None else "no result"
            if client.wait(timeout=30) != 0:  # the scene never completed: what came and what did not
                seen_ = json.loads(last)
                raise AssertionError(f"counts {seen_['counts']}; logs {seen_['logs'][-20:]}; errors {seen_['errors']}")
        finally:
            if client is not None and client.poll() is None:
                client.kill()
                client.wait()
            for name in [n for n in procs if n.startswith("agent")] + [n for n in procs if not n.startswith("agent")]:
                procs[name].send_signal(signal.SIGTERM)
            errs = {k: p.communicate(timeout=30)[1] for k, p in procs.items()}
    assert all(p.returncode == 0 for p in procs.values()), errs

    # the live view, as Foxglove's reference client saw it: its own subprotocol, the advertised
    # schemas, the scene decoded with them
    live = json.loads(last)
    assert live["errors"] == []
    assert live["subprotocol"] == "foxglove.websocket.v1"
    assert live["serverInfo"]["name"] == "atugv" and live["serverInfo"]["capabilities"] == []
    for topic, name in SCENE_TOPICS.items():
        assert live["advertised"][topic] == {"encoding": "protobuf", "schemaName": name, "schemaEncoding": "protobuf"}, topic
    assert live["advertised"]["atugv/setpoint/cell/1"] == {"encoding": "json", "schemaName": "atugv.CellSetpoint",
                                                           "schemaEncoding": "jsonschema"}
    assert live["advertised"]["/robot1/pose"]["schemaName"] == "geometry_msgs/msg/PoseStamped"
    assert live["last"]["atugv/setpoint/cell/1"]["plan_id"] == doc.id
    vehicle = live["last"]["/scene/vehicle"]["entities"][0]
    assert vehicle["id"] == "vehicle" and len(vehicle["cylinders"]) == 3
    corridor = {e["id"]: e for e in live["last"]["/scene/corridor"]["entities"]}
    assert len(corridor["walls"]["cubes"]) == 8 and len(corridor["paths"]["lines"]) == 3
    desired = {e["id"]: e for e in live["last"]["/scene/desired"]["entities"]}
    assert len(desired["desired"]["cylinders"]) == 3 and desired["desired"]["cylinders"][0]["color"]["a"] < 1
    assert {t["childFrameId"] for t in live["last"]["/tf"]["transforms"]} == {"cell1", "cell2", "cell3"}
    assert any(m.startswith(f"armed plan {doc.id}") for m in live["logs"])

    # the recording, read by @mcap/core and decoded as Python decodes it (CDR included)
    ts = read_with_typescript(node_env, out)[str(out)]
    topics = assert_same_as_python(ts, out)
    assert set(SCENE_TOPICS) <= topics and {f"/robot{c}/{n}" for c in (1, 2, 3) for n in ("cmd_vel", "pose")} <= topics


@pytest.mark.realtime
@pytest.mark.timeout(400)
def test_mcap_core_reads_the_demo_run_log_and_the_export(node_env, tmp_path):
    """``atugv demo`` (paper_simulation, linear: service, simulator, agents, gateway as processes)
    writes ``run.mcap``; ``atugv export`` its plan. Every topic of the run log has a typed schema,
    the gateway's state (``atugv.GatewayStatus``) and the elbows' state (``atugv.ElbowState``) too."""
    run = tmp_path / "run"
    demo = subprocess.run([sys.executable, "-m", "atugv_cli", "demo", "paper_simulation", "--method", "linear", "--out", str(run),
                           "--listen", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=300)
    assert demo.returncode == 0, demo.stderr[-3000:]
    export = tmp_path / "plan.mcap"
    made = subprocess.run([sys.executable, "-m", "atugv_cli", "export", str(run / "plan.json"), "-o", str(export)],
                          capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    ts = read_with_typescript(node_env, run / "run.mcap", export)
    runlog = ts[str(run / "run.mcap")]
    topics = assert_same_as_python(runlog, run / "run.mcap")
    assert set(SCENE_TOPICS) <= topics
    schemas = {t: v["schemaName"] for t, v in runlog["topics"].items()}
    assert schemas["atugv/state/gateway"] == "atugv.GatewayStatus" and schemas["atugv/state/elbows"] == "atugv.ElbowState"
    assert not [t for t, name in schemas.items() if name == "atugv.Json"], schemas
    assert runlog["library"] == "atugv runlog"
    exported = assert_same_as_python(ts[str(export)], export)
    assert {"/scene/corridor", "/scene/vehicle", "/scene/desired", "/tf", "/log"} <= exported
