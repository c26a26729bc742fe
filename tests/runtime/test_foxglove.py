"""The Foxglove scene: ``atugv export`` read back with the ``mcap`` reader; one closed-loop run
(``atugv sim`` and ``atugv agent`` with the ROS 2 profile, streamed from this process) watched
by ``atugv record --ros2`` and ``atugv view``, all processes: the recording matches what this process saw of the run, every
channel has the Foxglove or ros2msg schema it declares, and a WebSocket client speaking the
Foxglove WebSocket protocol sees the advertised channels and receives scene messages.

The client offers both names of the protocol (``foxglove.websocket.v1``, ``foxglove.sdk.v1``) and
is given ``foxglove.sdk.v1``; tests/runtime/test_ws_front.py and tests/runtime/test_node_clients.py check the old name."""

from __future__ import annotations

import asyncio
import base64
import json
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import THREE_CELL, free_port
from foxglove import messages as fm
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

from atugv_cli import main
from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.documents.plan_file import write_plan
from planner.views.scene import PlanSampler, walls
from runtime import keys
from runtime.streaming.outcome import StreamOutcome, StreamSettings
from runtime.streaming.streamer import Streamer
from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, msg_definition
from runtime.zenoh_bridge import open_session, peer_settings

FOXGLOVE = {"foxglove.SceneUpdate": fm.SceneUpdate, "foxglove.FrameTransforms": fm.FrameTransforms, "foxglove.Log": fm.Log}
SCENE_TOPICS = {"/scene/corridor": "foxglove.SceneUpdate", "/scene/vehicle": "foxglove.SceneUpdate",
                "/scene/desired": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms", "/log": "foxglove.Log"}
# an L of two overlapping rooms: the walls are the union's boundary, not the two boxes
CORRIDOR = [{"vertices": [[-1.5, -1.5], [2.5, -1.5], [2.5, 1.5], [-1.5, 1.5]]},
            {"vertices": [[1.0, 0.0], [2.5, 0.0], [2.5, 4.0], [1.0, 4.0]]}]


@pytest.fixture(scope="module")
def four_cell_plan():
    """The hardware vehicle (an interior payload cell on three links) through the L."""
    req = {"vehicle": "four_cell", "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [1.75, 2.5]}, "corridor": CORRIDOR}
    return Planner().plan(req, method="linear").plan


@pytest.fixture(scope="module")
def plan():
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [0.6, 0.3]}, "corridor": CORRIDOR}
    return Planner().plan(req, method="linear").plan


def read_mcap(path):
    """(summary, {topic: (schema, channel)}, [(topic, log_time, decoded)]): JSON parsed, protobuf
    and CDR decoded with their schemas (mcap-protobuf-support, mcap-ros2-support)."""
    decoders: dict[int, object] = {}
    factories = {"protobuf": ProtobufDecoders(), "cdr": Ros2Decoders()}
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {ch.topic: (summary.schemas[ch.schema_id], ch) for ch in summary.channels.values()}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                out.append((channel.topic, message.log_time, json.loads(message.data)))
                continue
            if channel.id not in decoders:
                decoders[channel.id] = factories[channel.message_encoding].decoder_for(channel.message_encoding, schema)
            out.append((channel.topic, message.log_time, decoders[channel.id](message.data)))
    return summary, channels, out


def assert_declared_schemas(channels, summary):
    """Every channel's schema is the one its topic declares, byte for byte; one channel a topic."""
    assert len(summary.channels) == len(channels)
    for topic, (schema, ch) in channels.items():
        if topic.startswith("atugv/"):
            assert (schema.encoding, ch.message_encoding) == ("jsonschema", "json"), topic
            json.loads(schema.data)
        elif topic in SCENE_TOPICS:
            assert schema.name == SCENE_TOPICS[topic], topic
            assert (schema.encoding, ch.message_encoding) == ("protobuf", "protobuf"), topic
            assert schema.data == bytes(FOXGLOVE[schema.name].get_schema().data), topic
        else:  # the robots' ROS 2 topics
            msgtype = {"cmd_vel": TWIST, "pose": POSE_STAMPED}[topic.rsplit("/", 1)[1]]
            assert (schema.name, schema.encoding, ch.message_encoding) == (msgtype, "ros2msg", "cdr"), topic
            assert schema.data.decode() == msg_definition(msgtype)


def test_export_writes_a_chunked_indexed_scene_animation(four_cell_plan, tmp_path, capsys):
    plan = four_cell_plan
    pfile = write_plan(tmp_path / "plan.json", plan)
    out = tmp_path / "plan.mcap"
    assert main(["export", str(pfile), "-o", str(out), "--rate", "10"]) == 0
    summary, channels, msgs = read_mcap(out)
    assert set(channels) == set(SCENE_TOPICS)
    assert_declared_schemas(channels, summary)
    assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)  # chunked and indexed
    assert summary.statistics.message_count == len(msgs)
    doc = PlanDocument.of(plan)
    frames = [(t, m) for topic, t, m in msgs if topic == "/scene/vehicle"]
    assert len(frames) == int(np.ceil(doc.duration * 10)) + 1
    t = doc.samples.times()
    for log_ns, upd in frames[:: max(1, len(frames) // 5)]:
        (ent,) = upd.entities
        assert len(ent.cylinders) == 4 and len(ent.lines[0].points) == 2 * len(doc.vehicle.links) == 2 * 3
        tau = log_ns / 1e9
        for cyl, c in zip(ent.cylinders, doc.vehicle.ids, strict=True):
            p = doc.samples.position(c)
            assert (cyl.pose.position.x, cyl.pose.position.y) == pytest.approx((np.interp(tau, t, p[:, 0]), np.interp(tau, t, p[:, 1])))
            assert cyl.size.x == pytest.approx(2 * doc.vehicle.cell_radius)
    (corridor,) = [m for topic, _, m in msgs if topic == "/scene/corridor"]
    ents = {e.id: e for e in corridor.entities}
    assert len(ents["corridor"].lines) == 2 and len(ents["walls"].cubes) == len(walls(doc)) == 8  # an L: 8 walls, not 2 x 4
    assert len(ents["paths"].lines) == 4
    assert [c.color.a for c in frames[0][1].entities[0].cylinders] == [1.0] * 4
    (goal,) = [m for topic, _, m in msgs if topic == "/scene/desired"]  # the final shape, as a ghost
    np.testing.assert_allclose([(c.pose.position.x, c.pose.position.y) for c in goal.entities[0].cylinders],
                               [doc.samples.position(c)[-1] for c in doc.vehicle.ids], atol=1e-9)
    assert all(c.color.a < 1 for c in goal.entities[0].cylinders)
    logs = [m.message for topic, _, m in msgs if topic == "/log"]
    assert logs[0].startswith(f"plan {doc.id}") and logs[-1].startswith("goal reached")
    tf = [m for topic, _, m in msgs if topic == "/tf"][-1]
    assert [x.child_frame_id for x in tf.transforms] == ["cell1", "cell2", "cell3", "cell4"]
    assert "plan.mcap" in capsys.readouterr().err


def test_render_scene_draws_the_frame_of_the_mcap(four_cell_plan, tmp_path):
    """The README's picture: the scene read back from an MCAP at a time, drawn to PNG."""
    from planner.views.scene_render import render_scene, scene_frame

    doc = PlanDocument.of(four_cell_plan)
    mcap = tmp_path / "plan.mcap"
    assert main(["export", str(write_plan(tmp_path / "plan.json", four_cell_plan)), "-o", str(mcap), "--rate", "10"]) == 0
    frame = scene_frame(mcap, at_s=5.05)
    assert frame.t_ns == pytest.approx(5.05e9)
    got = [(c.pose.position.x, c.pose.position.y) for c in frame.vehicle.entities[0].cylinders]
    np.testing.assert_allclose(got, list(PlanSampler(doc).at(5.0).values()), atol=1e-9)  # the 10 Hz frame at 5.0 s
    png = render_scene(mcap, tmp_path / "scene.png", at_s=5.05)
    assert png.read_bytes()[:4] == b"\x89PNG"
    from planner.errors import BadInput

    with pytest.raises(BadInput, match="file not found"):
        scene_frame(tmp_path / "none.mcap")


def test_export_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["export", str(tmp_path / "missing.json"), "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.json: file not found" in err and "\n" not in err
    (tmp_path / "bad.json").write_text('{"schema": "atugv.plan/1"}')
    assert main(["export", str(tmp_path / "bad.json"), "-o", str(tmp_path / "x.mcap")]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


class Seen:
    """Every sample on some key expressions seen by this process: key -> [payload]."""

    def __init__(self, session, key_exprs):
        self.lock = threading.Condition()
        self.samples: dict[str, list[bytes]] = {}
        self.subs = [session.declare_subscriber(k, self._cb) for k in key_exprs]

    def _cb(self, s):
        with self.lock:
            self.samples.setdefault(str(s.key_expr), []).append(s.payload.to_bytes())
            self.lock.notify_all()

    def wait_for_poses(self, timeout):
        """Until every agent's state reports a pose."""
        from runtime.wire import AgentState

        def posed():
            return all(any(AgentState.from_bytes(p).pose is not None for p in self.samples.get(keys.agent_state_key(c), [])) for c in (1, 2, 3))

        with self.lock:
            assert self.lock.wait_for(posed, timeout), "the agents never reported their ROS 2 poses"

    def poses_after(self, t, timeout):
        """Each cell's first motion-capture position stamped after UNIX time ``t``."""
        from runtime.wire import MocapPose

        def after():
            out = {}
            for c in (1, 2, 3):
                later = [m for m in map(MocapPose.from_bytes, self.samples.get(keys.mocap_pose_key(c), [])[-50:]) if m.t > t]
                if later:
                    out[c] = later[0].p
            return out if len(out) == 3 else None

        with self.lock:
            assert self.lock.wait_for(after, timeout), "no motion capture after the plan"
            return after()


class FoxgloveClient:
    """A Foxglove WebSocket protocol client on its own thread: subscribes to every scene topic
    advertised and decodes what it receives (protobuf, with the advertised schema)."""

    def __init__(self, url):
        self.url = url
        self.advertised: dict[str, dict] = {}
        self.subprotocol = None
        self.server_info: dict = {}
        self.received: dict[str, list] = {}
        self.done = threading.Event()
        self.tf = threading.Event()  # a /tf message arrived
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def complete(self):
        return ({"/scene/corridor", "/scene/vehicle", "/scene/desired", "/tf"} <= set(self.received)
                and any("armed plan" in m.message for m in self.received.get("/log", []))
                and keys.cell_setpoint_key(1) in self.advertised)  # the raw messages are forwarded too

    async def _main(self):
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"], open_timeout=20) as ws:
                self.subprotocol = ws.subprotocol
                subs, decoders, next_id = {}, {}, 1
                deadline = time.monotonic() + 40
                while not self.complete() and time.monotonic() < deadline:
                    try:
                        frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg["op"] == "serverInfo":
                            self.server_info = msg
                        if msg["op"] == "advertise":
                            new = []
                            for ch in msg["channels"]:
                                self.advertised[ch["topic"]] = ch
                                if ch["topic"] in SCENE_TOPICS:
                                    schema = Schema(id=ch["id"], name=ch["schemaName"], encoding=ch["schemaEncoding"],
                                                    data=base64.b64decode(ch["schema"]))
                                    decoders[next_id] = (ch["topic"], ProtobufDecoders().decoder_for("protobuf", schema))
                                    new.append({"id": next_id, "channelId": ch["id"]})
                                    next_id += 1
                            if new:
                                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                                subs.update({s["id"]: s for s in new})
                    elif frame[0] == 0x01:  # message data: subscription id, log time (ns), payload
                        sub_id, _log_ns = struct.unpack_from("<IQ", frame, 1)
                        topic, decode = decoders[sub_id]
                        self.received.setdefault(topic, []).append(decode(frame[13:]))
                        if topic == "/tf":
                            self.tf.set()
        except BaseException as exc:
            self.error = exc
        finally:
            self.done.set()
            self.tf.set()  # wake a waiter on failure too (it then checks the error)


def wait_written(folder, name, data, timeout):
    """Until the recorder's partial file ``.<name>.*.tmp`` in ``folder`` holds ``data`` (its
    messages are written unchunked and flushed to the OS every 0.2 s)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(data in p.read_bytes() for p in folder.glob(f".{name}.*.tmp")):
            return
        time.sleep(0.05)
    raise AssertionError(f"the recorder never wrote {data!r} within {timeout} s")


def _difference(key, recorded, seen):
    """Where the recording of ``key`` departs from what this process saw (for the failure message)."""
    first = next((i for i, (a, b) in enumerate(zip(recorded, seen, strict=False)) if a != b), min(len(recorded), len(seen)))
    return f"{key}: {len(recorded)} recorded, {len(seen)} seen, first difference at {first}"


def _spawn(argv):
    return subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(120)
def test_record_and_live_view_of_a_ros2_run(plan, tmp_path):
    """The rig (``atugv sim --profile ros2``, three ``atugv agent --profile ros2``), the recorder
    and the live view are processes; this process streams the plan and watches."""
    doc = PlanDocument.of(plan)
    pfile = write_plan(tmp_path / "plan.json", plan)
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    out = tmp_path / "run.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    rig = ["--profile", "ros2", "--vehicle", str(vfile), "--connect", ep]
    procs = {}
    with open_session(peer_settings(listen=[ep])) as b:
        # not atugv/**: the probe below must match the recorder's subscription only
        seen = Seen(b, [keys.CONTROL_ARM, "atugv/setpoint/cell/*", "atugv/state/agent/*", "atugv/mocap/cell/*"])
        # the live view fetches the armed plan from the archive: answered here as the service does
        archive = b.declare_queryable(keys.archive_key(doc.id), lambda q: q.reply(keys.archive_key(doc.id), json.dumps(plan).encode()))
        try:
            procs["sim"] = _spawn(["sim", "--seed", "2", *rig])
            procs.update({f"agent{c}": _spawn(["agent", "--cell", str(c), *rig]) for c in (1, 2, 3)})
            procs["record"] = _spawn(["record", "-o", str(out), "--plan", str(pfile), "--ros2", "--connect", ep])
            assert "recording" in procs["record"].stderr.readline()
            # only the recorder subscribes to this key (the rig, the view not yet started and `seen` do not): once
            # matched, the recorder's subscription is known to this session, and it receives what this session puts
            probe = b.declare_publisher("atugv/test/probe")
            matched = threading.Event()
            listener = probe.declare_matching_listener(lambda st: matched.set() if st.matching else None)
            if probe.matching_status.matching:
                matched.set()
            assert matched.wait(20), "the recorder's subscription never reached this session"
            probe.put(b'{"probe": 1}')
            procs["view"] = _spawn(["view", "--view-port", str(port), "--connect", ep])
            assert f"ws://127.0.0.1:{port}" in procs["view"].stderr.readline()
            client = FoxgloveClient(f"ws://127.0.0.1:{port}")
            client.thread.start()
            assert client.tf.wait(30) and client.error is None, client.error  # the view's tap receives the motion capture
            seen.wait_for_poses(30)  # every agent has its robot's ROS 2 pose: the pre-flight can pass
            result = Streamer(b, plan, StreamSettings(start_in=0.5, lead=0.1, alive_timeout=30.0)).run()
            assert result.outcome is StreamOutcome.COMPLETED, result
            # the recorder has heard the whole stream once it has written a probe put after it with
            # the setpoints' priority (one session, one link: in order): only then is it stopped
            import zenoh

            b.put("atugv/test/probe", b'{"probe": 2}', priority=zenoh.Priority.INTERACTIVE_HIGH, express=True,
                  congestion_control=zenoh.CongestionControl.BLOCK)
            wait_written(tmp_path, out.name, b'{"probe": 2}', 30.0)
            assert client.done.wait(40)
            final = seen.poses_after(time.time(), 5.0)
        finally:
            for name in [n for n in procs if n.startswith("agent")] + [n for n in procs if not n.startswith("agent")]:
                procs[name].send_signal(signal.SIGTERM)
            errs = {k: p.communicate(timeout=30)[1] for k, p in procs.items()}
        listener.undeclare()
        archive.undeclare()
    assert all(p.returncode == 0 for p in procs.values()), errs
    assert max(np.hypot(*(np.asarray(final[c]) - doc.samples.position(c)[-1])) for c in (1, 2, 3)) < 0.05  # the loop closed

    # the recording: renamed into place on SIGTERM, chunked and indexed, every schema as declared
    assert out.is_file() and not list(tmp_path.glob(".run.mcap*"))
    summary, channels, msgs = read_mcap(out)
    assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)
    assert_declared_schemas(channels, summary)
    assert set(SCENE_TOPICS) <= set(channels)
    assert {f"/robot{c}/{n}" for c in (1, 2, 3) for n in ("cmd_vel", "pose")} <= set(channels)
    # it matches the run: every setpoint and arm this process saw, byte for byte, in order
    recorded: dict[str, list[bytes]] = {}
    with open(out, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=False):
            recorded.setdefault(ch.topic, []).append(m.data)
    with seen.lock:
        for key in [keys.CONTROL_ARM, *(keys.cell_setpoint_key(c) for c in (1, 2, 3))]:
            assert recorded[key] == seen.samples[key], _difference(key, recorded[key], seen.samples[key])
        n_sp = len(seen.samples[keys.cell_setpoint_key(1)])
    assert n_sp == result.published  # every tick the streamer published (under load some are skipped, never sent late)
    assert recorded["atugv/test/probe"] == [b'{"probe": 1}', b'{"probe": 2}']
    twist = [m for topic, _, m in msgs if topic == "/robot1/cmd_vel"]
    assert twist and max(abs(t.linear.x) + abs(t.linear.y) for t in twist) > 0.05  # the CDR decodes: it drove robot 1
    # the scene: the vehicle at the measured poses, the ghost at the plan, the events
    t_start = result.t_start
    vehicle_frames = [(t, m) for topic, t, m in msgs if topic == "/scene/vehicle" and t_start + 0.5 < t / 1e9 < t_start + doc.duration]
    assert len(vehicle_frames) >= 10
    desired = [(t, m) for topic, t, m in msgs if topic == "/scene/desired"]
    assert desired
    sampler = PlanSampler(doc)
    for t, upd in desired[:: max(1, len(desired) // 5)]:
        ghost = next(e for e in upd.entities if e.id == "desired")
        want = sampler.at(t / 1e9 - t_start)
        got = [(c.pose.position.x, c.pose.position.y) for c in ghost.cylinders]
        np.testing.assert_allclose(got, [want[c] for c in (1, 2, 3)], atol=1e-9)
        assert all(c.color.a < 1 for c in ghost.cylinders)  # a ghost
    _, upd = vehicle_frames[len(vehicle_frames) // 2]
    assert len(upd.entities[0].cylinders) == 3
    logs = [m.message for topic, _, m in msgs if topic == "/log"]
    assert any(m.startswith(f"armed plan {doc.id}") for m in logs) and any("agent 1: tracking" in m for m in logs)

    # the live view: advertised every channel with its declared schema, delivered the scene
    assert client.error is None, client.error
    assert client.subprotocol == "foxglove.sdk.v1"
    assert client.server_info["name"] == "atugv" and client.server_info["capabilities"] == []  # read only: no client publish, no services
    for topic, name in SCENE_TOPICS.items():
        ch = client.advertised[topic]
        assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (name, "protobuf", "protobuf")
    assert client.advertised[keys.cell_setpoint_key(1)]["schemaName"] == "atugv.CellSetpoint"
    live = client.received["/scene/vehicle"][-1].entities[0]
    assert len(live.cylinders) == 3
    corridor = {e.id: e for e in client.received["/scene/corridor"][-1].entities}  # the plan fetched from the archive
    assert len(corridor["walls"].cubes) == 8
    assert any(len(e.cylinders) == 3 for u in client.received["/scene/desired"] for e in u.entities if e.id == "desired")


def test_view_and_record_join_the_rig_by_default():
    """Without Zenoh flags the observers connect to the default endpoint (the rig listens there)."""
    from atugv_cli import build_parser
    from runtime.zenoh_bridge import DEFAULT_LISTEN, observer_settings_from_args

    for argv in (["view"], ["record", "-o", "x.mcap"]):
        s = observer_settings_from_args(build_parser().parse_args(argv))
        assert (s.connect, s.listen) == (DEFAULT_LISTEN, ())
    s = observer_settings_from_args(build_parser().parse_args(["view", "--listen", "tcp/127.0.0.1:7500"]))
    assert (s.connect, s.listen) == ((), ("tcp/127.0.0.1:7500",))
    args = build_parser().parse_args(["view"])
    assert (args.host, args.port) == ("127.0.0.1", 8765)  # loopback by default


class SceneClient(FoxgloveClient):
    """Reads until the plan's scene arrived: the corridor, the measured vehicle, the ghost."""

    def complete(self):
        return {"/scene/corridor", "/scene/vehicle", "/scene/desired"} <= set(self.received)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(180)
def test_view_and_record_draw_a_plan_that_no_archive_holds(tmp_path):
    """Issue 20, item 4: a plan made with ``atugv plan`` and streamed from its file (no planner
    service anywhere): ``atugv view`` and ``atugv record`` without ``--plan`` fetch it from the
    streamer that armed it and draw its scene; what record prints is what its file holds."""
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [0.5, 0.2]}, "corridor": CORRIDOR}
    (tmp_path / "req.json").write_text(json.dumps(req))
    made = subprocess.run([sys.executable, "-m", "atugv_cli", "plan", str(tmp_path / "req.json"), "--method", "linear",
                           "-o", str(tmp_path / "plan.json")], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    doc = PlanDocument.from_json((tmp_path / "plan.json").read_bytes())
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    out = tmp_path / "run.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    rig = ["--vehicle", str(vfile), "--connect", ep]
    procs = {}
    with open_session(peer_settings(listen=[ep])) as b:
        seen = Seen(b, ["atugv/state/agent/*"])
        try:
            procs["sim"] = _spawn(["sim", "--seed", "4", *rig])
            procs.update({f"agent{c}": _spawn(["agent", "--cell", str(c), *rig]) for c in (1, 2, 3)})
            procs["record"] = _spawn(["record", "-o", str(out), "--connect", ep])
            assert "recording" in procs["record"].stderr.readline()
            procs["view"] = _spawn(["view", "--view-port", str(port), "--connect", ep])
            assert f"ws://127.0.0.1:{port}" in procs["view"].stderr.readline()
            client = SceneClient(f"ws://127.0.0.1:{port}")
            client.thread.start()
            assert client.tf.wait(60) and client.error is None, client.error  # the view hears the motion capture
            seen.wait_for_poses(60)
            stream = subprocess.run([sys.executable, "-m", "atugv_cli", "stream", str(tmp_path / "plan.json"), "--start-in", "0.5",
                                     "--alive-timeout", "30", "--connect", ep], capture_output=True, text=True, timeout=120)
            assert stream.returncode == 0, stream.stderr
            assert client.done.wait(60)
        finally:
            for name in [n for n in procs if n.startswith("agent")] + [n for n in procs if not n.startswith("agent")]:
                procs[name].send_signal(signal.SIGTERM)
            errs = {k: p.communicate(timeout=30)[1] for k, p in procs.items()}
    assert all(p.returncode == 0 for p in procs.values()), errs
    assert client.error is None, client.error
    # the live view drew the plan's scene: its corridor (the L's eight walls, a path per cell), the ghost
    corridor = {e.id: e for e in client.received["/scene/corridor"][-1].entities}
    assert len(corridor["walls"].cubes) == 8 and len(corridor["paths"].lines) == 3
    assert any(len(e.cylinders) == 3 for u in client.received["/scene/desired"] for e in u.entities if e.id == "desired")
    # the recording has the scene, and its last line says what the file holds, per topic
    _, channels, msgs = read_mcap(out)
    assert {"/scene/corridor", "/scene/vehicle", "/scene/desired", "/tf", "/log"} <= set(channels)
    counts: dict[str, int] = {}
    for topic, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    scene = {t: counts[t] for t in SCENE_TOPICS}
    raw = sum(n for t, n in counts.items() if t not in SCENE_TOPICS)
    last = errs["record"].strip().splitlines()[-1]
    assert last == (f"atugv record: {raw} messages and {sum(scene.values())} scene messages in {out} ("
                    + ", ".join(f"{t} {n}" for t, n in scene.items()) + ")"), last
    logs = [m.message for topic, _, m in msgs if topic == "/log"]
    assert any(m.startswith(f"plan {doc.id}: ") for m in logs), logs  # the plan was known: fetched from its streamer
