"""The shipped secure Zenoh configuration, with real sessions on 127.0.0.1 (random ports):
the certificates and configs come from ``scripts/make_test_certs.py`` (run here, into a temporary
directory), the router is configs/zenoh/secure_router.json5 filled in, every client one of the
generated client_<identity>.json5. Checked: wrong credentials or certificates cannot connect;
only the streamer's setpoints, arms and aborts reach an agent; agents publish only their own
cell; only the gateway publishes elbow states; liveliness tokens and the planner queryable
cannot be spoofed; the planner service answers through the router."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
from conftest import free_port

from planner.errors import SolverFailure, Unreachable
from planner.formats.schema import load_table_file
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.service.server import PlannerService, ServiceSettings
from runtime.streaming.schedule import alive_tokens
from runtime.vehicle.agent import RobotAgent, encode_sim_command
from runtime.wire import Abort, Arm, CellSetpoint, PlanQuery
from runtime.zenoh_bridge import ZenohSettings, open_session

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.slow]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """The files, made as docs/runtime.md says: a relative output folder, from another folder."""
    cwd = tmp_path_factory.mktemp("zenoh-certs")
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_test_certs.py"), "configs/zenoh/certs",
                           "--hosts", "localhost,127.0.0.1"], capture_output=True, text=True, timeout=60, cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return cwd / "configs" / "zenoh" / "certs"


@pytest.fixture(scope="module")
def router(certs):
    """(router session, its endpoint) from the generated secure router config."""
    port = free_port()
    settings = ZenohSettings(config_file=certs / "router.json5", listen=(f"tls/127.0.0.1:{port}",))
    with open_session(settings) as session:
        yield session, f"tls/localhost:{port}"


def client_config(certs: Path, endpoint: str, identity: str, **overrides):
    """The generated client config of ``identity``, connecting to ``endpoint``; failing fast
    (2 s) instead of retrying forever, so a refused connection is an error here."""
    conf = ZenohSettings(config_file=certs / f"client_{identity}.json5", connect=(endpoint,)).to_config()
    conf.insert_json5("connect/timeout_ms", "2000")
    conf.insert_json5("connect/exit_on_failure", "true")
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


@contextmanager
def client(certs, router, identity, **overrides):
    with open_session(client_config(certs, router[1], identity, **overrides)) as s:
        yield s


def password_of(certs: Path, identity: str) -> str:
    for line in (certs / "credentials.txt").read_text().splitlines():
        name, _, pw = line.partition(":")
        if name == identity:
            return pw
    raise KeyError(identity)


class Inbox:
    """Every sample received under a key expression, with an event per arrival."""

    def __init__(self, session, key_expr: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self.cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, payload: bytes, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while payload not in [p for _, p in self.items]:
                left = deadline - time.monotonic()
                assert left > 0, f"timed out waiting for {payload!r}; got {self.items}"
                self.cond.wait(left)

    def payloads(self) -> list[bytes]:
        with self.cond:
            return [p for _, p in self.items]


def wait_matching(pub, timeout: float = 5.0) -> None:
    """Wait until the router has told this publisher about a matching subscriber."""
    seen = threading.Event()
    listener = pub.declare_matching_listener(lambda st: seen.set() if st.matching else None)
    try:
        if pub.matching_status.matching:
            return
        assert seen.wait(timeout), "no matching subscriber seen"
    finally:
        listener.undeclare()


# --- connecting ------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_right_credentials_connect(certs, router):
    with client(certs, router, "monitor") as s:
        assert list(s.info.routers_zid()), "connected to no router"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", ["wrong password", "unknown user", "no client certificate", "plain tcp",
                                  "certificate of another CA"])
def test_wrong_credentials_cannot_connect(certs, router, tmp_path, case):
    over: dict = {}
    endpoint = router[1]
    if case == "wrong password":
        over["transport/auth/usrpwd/password"] = password_of(certs, "agent1") + "x"
    elif case == "unknown user":
        over["transport/auth/usrpwd/user"] = "intruder"
    elif case == "no client certificate":
        over["transport/link/tls/connect_certificate"] = None
        over["transport/link/tls/connect_private_key"] = None
        over["transport/link/tls/enable_mtls"] = False
    elif case == "plain tcp":
        endpoint = endpoint.replace("tls/", "tcp/")
        over["transport/link/protocols"] = ["tcp"]
    else:  # a complete, valid set of files from a second CA: the router does not trust it
        other = tmp_path / "other"
        proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_test_certs.py"), str(other)],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        over["transport/link/tls/connect_certificate"] = str(other / "agent1.pem")
        over["transport/link/tls/connect_private_key"] = str(other / "agent1.key")
    conf = client_config(certs, endpoint, "agent1", **over)
    with pytest.raises(Unreachable, match=r"zenoh: could not connect to t\w+/localhost:\d+ within 2 s: no router answered, or it refused"):
        with open_session(conf):
            pass


# --- who may publish what --------------------------------------------------------------------


@pytest.mark.timeout(60)
@pytest.mark.parametrize("rogue_identity", ["agent2", "monitor", "gateway", "planner"])
def test_only_the_streamer_commands_an_agent(certs, router, rogue_identity):
    """A real agent of cell 1 (agent1 identity) gets arms, setpoints and aborts from the
    streamer identity only: a connected session of any other identity is not heard."""
    vehicle = load_vehicle("four_cell")
    with ExitStack() as stack:
        agent_s = stack.enter_context(client(certs, router, "agent1"))
        streamer = stack.enter_context(client(certs, router, "streamer"))
        rogue = stack.enter_context(client(certs, router, rogue_identity))
        inbox = Inbox(agent_s, "atugv/**")
        agent = stack.enter_context(RobotAgent(agent_s, 1, vehicle))
        rogue_pubs = {k: rogue.declare_publisher(k) for k in (keys.CONTROL_ARM, keys.CONTROL_ABORT, keys.cell_setpoint_key(1))}
        legit = streamer.declare_publisher(keys.CONTROL_ARM)
        wait_matching(legit)
        now = time.time()
        for round_ in range(2):  # rogue traffic before and after a legitimate arm
            rogue_pubs[keys.CONTROL_ARM].put(Arm(f"rogue{round_}", now + 1.0).to_bytes())
            rogue_pubs[keys.cell_setpoint_key(1)].put(
                CellSetpoint(f"rogue{round_}", 0, now + 1.0, (9.0, 9.0), (1.0, 0.0), (0.0, 0.0)).to_bytes())
            rogue_pubs[keys.CONTROL_ABORT].put(Abort(f"rogue abort {round_}").to_bytes())
            arm = Arm(f"plan{round_}", now + 60.0).to_bytes()
            legit.put(arm)
            inbox.wait_for(arm)  # the barrier: the streamer's arm arrived, the rogue's did not
            deadline = time.monotonic() + 5.0  # the agent's own subscriber runs its callback too
            while agent.tracker.snapshot()[0] != f"plan{round_}":
                assert time.monotonic() < deadline, f"agent did not arm plan{round_}"
                time.sleep(0.005)  # polling the tracker: it has no event to wait on
        got = [p for k, p in inbox.items if k.startswith(("atugv/control", "atugv/setpoint"))]
        assert all(b"rogue" not in p for p in inbox.payloads()), got
        assert agent.tracker.snapshot() == ("plan1", -1)
        assert agent.tracker.ignored == 0 and agent.tracker.bad == 0
        assert agent.tracker.step(time.time(), time.monotonic()).mode.value == "deadman"  # armed, no pose


@pytest.mark.timeout(60)
def test_a_forged_corridor_from_the_monitor_is_not_delivered(certs, router):
    """Issue 21: only the streamer and planner identities publish corridor updates; one from
    the monitor identity never reaches a streamer."""
    with client(certs, router, "streamer") as st, client(certs, router, "monitor") as mon, \
            client(certs, router, "planner") as pl:
        inbox = Inbox(st, keys.PLAN_CORRIDOR)
        legit = pl.declare_publisher(keys.PLAN_CORRIDOR)
        wait_matching(legit)
        forged = b'{"corridor": [{"vertices": [[-2.5, -2.5], [10, -2.5], [10, 2.5], [-2.5, 2.5]]}]}'
        mon.put(keys.PLAN_CORRIDOR, forged)
        real = b'{"corridor": [{"vertices": [[-2, -2], [2, -2], [2, 2], [-2, 2]]}]}'
        legit.put(real)
        inbox.wait_for(real)
        assert inbox.payloads() == [real]


@pytest.mark.timeout(60)
def test_an_abort_is_confirmed_and_its_latch_answered_through_the_secure_router(certs, router):
    """The streamer's abort reaches a real agent, whose confirmation (its state) comes back; the
    agent's latch queryable answers any identity (the monitor here) with the abort in force."""
    from runtime.abort import AbortStatus, send_abort
    from runtime.wire import AbortLatch

    with ExitStack() as stack:
        a1 = stack.enter_context(client(certs, router, "agent1"))
        st = stack.enter_context(client(certs, router, "streamer"))
        mon = stack.enter_context(client(certs, router, "monitor"))
        stack.enter_context(RobotAgent(a1, 1, load_vehicle("four_cell")))
        deadline = time.monotonic() + 10
        while keys.alive_agent_key(1) not in alive_tokens(st, 1.0):
            assert time.monotonic() < deadline, "agent 1's token not seen through the router"
        report = send_abort(st, "secure abort", expect={keys.alive_agent_key(1): "agent of cell 1"})
        assert report.status is AbortStatus.CONFIRMED, report.summary()
        latches = [AbortLatch.from_bytes(r.ok.payload.to_bytes()) for r in mon.get(keys.ABORT_LATCH + "/**", timeout=5)
                   if r.ok is not None]
        assert [(x.who, x.abort.abort_id if x.abort else None) for x in latches] == [("agent/1", report.abort.abort_id)]


@pytest.mark.timeout(60)
def test_agents_publish_only_their_own_cell(certs, router):
    with client(certs, router, "sim") as sim, client(certs, router, "agent1") as a1, client(certs, router, "agent2") as a2:
        inbox = Inbox(sim, "atugv/**")
        cmd1 = a1.declare_publisher(keys.sim_command_key(1))
        wait_matching(cmd1)
        a2.put(keys.sim_command_key(1), encode_sim_command(1.0, 0.5, 0.0))  # another cell's command
        a2.put(keys.agent_state_key(1), b'{"rogue": true}')
        a2.put(keys.mocap_pose_key(1), b'{"rogue": true}')
        own = encode_sim_command(2.0, 0.0, 0.0)
        a2.put(keys.sim_command_key(2), own)  # its own command passes
        cmd1.put(encode_sim_command(3.0, 0.0, 0.0))
        inbox.wait_for(own)
        inbox.wait_for(encode_sim_command(3.0, 0.0, 0.0))
        keys_seen = [k for k, _ in inbox.items]
        assert keys_seen.count(keys.sim_command_key(1)) == 1
        assert keys.agent_state_key(1) not in keys_seen and keys.mocap_pose_key(1) not in keys_seen


@pytest.mark.timeout(60)
def test_only_the_gateway_publishes_elbow_states(certs, router):
    with client(certs, router, "sim") as sim, client(certs, router, "gateway") as gw, \
            client(certs, router, "streamer") as st:
        inbox = Inbox(sim, keys.ELBOW_STATE)
        pub = gw.declare_publisher(keys.ELBOW_STATE)
        wait_matching(pub)
        st.put(keys.ELBOW_STATE, b'{"t": 1, "angles": {"4-1": 3.0}, "ok": true}')
        real = b'{"t": 2, "angles": {"4-1": 2.0}, "ok": true}'
        pub.put(real)
        inbox.wait_for(real)
        assert inbox.payloads() == [real]


@pytest.mark.timeout(60)
def test_liveliness_tokens_cannot_be_spoofed(certs, router):
    """The streamer checks liveliness before it arms: a token of agent 1 declared by another
    identity must not make agent 1 look alive."""
    with client(certs, router, "agent2") as a2, client(certs, router, "agent1") as a1, \
            client(certs, router, "streamer") as st:
        tokens = [a2.liveliness().declare_token(k)
                  for k in (keys.alive_agent_key(1), keys.ALIVE_GATEWAY, keys.alive_agent_key(2))]
        seen = threading.Event()
        sub = st.liveliness().declare_subscriber(keys.alive_agent_key(2), lambda s: seen.set(), history=True)
        assert seen.wait(5.0), "agent 2's own token not seen"
        sub.undeclare()
        # ask until agent 2's own token is in the answer: on a loaded machine one answer came
        # back complete but empty (while the subscriber above saw the token)
        deadline = time.monotonic() + 20.0
        while keys.alive_agent_key(2) not in (alive := alive_tokens(st, 5.0)):
            assert time.monotonic() < deadline, "agent 2's own token never in a liveliness answer"
        # the answer that holds agent 2's token holds none of the spoofed ones
        assert keys.alive_agent_key(1) not in alive and keys.ALIVE_GATEWAY not in alive
        tokens.append(a1.liveliness().declare_token(keys.alive_agent_key(1)))  # the real one is seen
        deadline = time.monotonic() + 20.0
        while keys.alive_agent_key(1) not in alive_tokens(st, 5.0):
            assert time.monotonic() < deadline, "agent 1's own token not seen"
        for t in tokens:
            t.undeclare()


@pytest.mark.timeout(90)
def test_planner_service_through_the_secure_router(certs, router, tmp_path):
    """`atugv serve` inside the router process answers the streamer and monitor identities;
    an agent identity may not query it, and nobody else can pose as the planner."""
    session, _ = router
    table = load_table_file(ROOT / "configs" / "scenarios" / "paper_experiment.toml")
    query = PlanQuery(table, "linear")
    with PlannerService(session, ServiceSettings(archive=tmp_path / "a.sqlite", workers=1)):
        with client(certs, router, "streamer") as st, client(certs, router, "monitor") as mon, \
                client(certs, router, "agent1") as a1, client(certs, router, "gateway") as gw:
            fake_hits = []
            fake = gw.declare_queryable(keys.PLANNER_PLAN, lambda q: fake_hits.append(q))
            assert wait_for_service(st, 10.0)
            doc = request_plan(st, query, timeout=30)
            assert doc["status"] == "optimal"
            assert request_plan(mon, query, timeout=30)["id"] == doc["id"]
            with pytest.raises(SolverFailure, match=r"no reply"):
                request_plan(a1, query, timeout=3)
            assert fake_hits == []
            fake.undeclare()


@pytest.mark.timeout(90)
def test_the_streamers_armed_plan_through_the_secure_router(certs, router):
    """The streamer identity serves the plans it armed (runtime.streaming.plan_share) to the monitor
    identity (``atugv view``/``record``); another identity cannot pose as a streamer."""
    from planner.api import Planner
    from planner.documents.plan_document import PlanDocument
    from runtime.streaming.plan_share import PlanShare, fetch_armed_plan

    table = load_table_file(ROOT / "configs" / "scenarios" / "paper_experiment.toml")
    doc = PlanDocument.of(Planner().plan(table, method="linear").plan)
    fake_doc = PlanDocument.of({**doc.to_dict(), "id": "fake-plan"})
    with client(certs, router, "streamer") as st, client(certs, router, "monitor") as mon, client(certs, router, "gateway") as gw:
        share, fake = PlanShare(st, doc), PlanShare(gw, fake_doc)
        try:
            assert fetch_armed_plan(mon, doc.id, timeout=10.0) == doc
            with pytest.raises(SolverFailure, match="no streamer answered"):
                fetch_armed_plan(mon, "fake-plan", timeout=3.0)  # the gateway's queryable is denied at the router
        finally:
            share.undeclare()
            fake.undeclare()


@pytest.mark.timeout(60)
def test_a_stolen_password_without_its_certificate_publishes_nothing(certs, router):
    """Subjects bind the user name AND the certificate's common name: agent 1's password used
    with agent 2's certificate connects (both are valid) but matches no subject: denied."""
    over = {"transport/link/tls/connect_certificate": str(certs / "agent2.pem"),
            "transport/link/tls/connect_private_key": str(certs / "agent2.key")}
    with client(certs, router, "sim") as sim, client(certs, router, "agent1", **over) as thief, \
            client(certs, router, "agent1") as a1:
        inbox = Inbox(sim, keys.sim_command_key(1))
        pub = a1.declare_publisher(keys.sim_command_key(1))
        wait_matching(pub)
        thief.put(keys.sim_command_key(1), encode_sim_command(1.0, 0.5, 0.0))
        real = encode_sim_command(2.0, 0.0, 0.0)
        pub.put(real)
        inbox.wait_for(real)
        assert inbox.payloads() == [real]


# --- the files as written ----------------------------------------------------------------------


def test_the_script_writes_every_file_with_no_secret_in_a_comment(certs):
    """Issue 14: made in a relative folder (fixture ``certs``), every identity's certificate
    and config, keys and secrets 0600, and no password or key anywhere in a comment."""
    import stat

    from cryptography import x509

    idents = ["planner", "streamer", "gateway", "sim", "monitor"] + [f"agent{c}" for c in range(1, 5)] + [f"robot{c}" for c in range(1, 5)]
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for ident in idents:
        cert = x509.load_pem_x509_certificate((certs / f"{ident}.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={ident}" and cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((certs / f"{ident}.key").stat().st_mode) == 0o600
        assert stat.S_IMODE((certs / f"client_{ident}.json5").stat().st_mode) == 0o600
    secrets = [line.partition(":")[2] for line in (certs / "credentials.txt").read_text().splitlines()]
    secrets.append(json.loads(zenoh_json(certs / "router.json5", "transport/auth/usrpwd/password")))
    assert len(secrets) == len(idents) + 1 and all(len(x) >= 20 for x in secrets)
    for path in certs.glob("*.json5"):
        for line in path.read_text().splitlines():
            comment = line.partition("//")[2]
            assert not any(x in comment for x in secrets), f"{path.name}: a password in a comment: {line}"
            assert "PRIVATE KEY" not in line


def zenoh_json(path: Path, key: str) -> str:
    import zenoh

    return zenoh.Config.from_file(str(path)).get_json(key)


@pytest.mark.timeout(60)
def test_a_wrong_password_gives_a_bounded_error(certs, router, tmp_path):
    """Issue 14: a one-shot command with a wrong password says it is connecting, gives up
    after --connect-timeout and exits 69 naming the endpoint and the likely causes (instead of
    hanging silently on the client template's endless retries)."""
    import time

    wrong = tmp_path / "client_streamer_wrong.json5"
    text = (certs / "client_streamer.json5").read_text()
    right = password_of(certs, "streamer")
    wrong.write_text(text.replace(f'"{right}"', f'"{right}x"'))
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "abort", "--config", str(wrong), "--connect", router[1],
                           "--connect-timeout", "2"], cwd=ROOT, capture_output=True, text=True, timeout=45)
    took = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 69, proc.stderr
    assert lines[0] == f"atugv: connecting to {router[1]} as a client, giving up after 2 s...", lines
    assert lines[-1].startswith(f"atugv abort: error: zenoh: could not connect to {router[1]} within 2 s: no router answered, "
                                "or it refused this client (wrong user, password or certificate"), lines
    assert len(lines) == 2 and "Traceback" not in proc.stderr
    assert took < 40  # 2 s of connecting plus the interpreter's start-up on a loaded machine


# --- the ROS 2 profile's keys ------------------------------------------------------------------


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fmt", ["bridge", "rmw_zenoh"])
def test_ros2_keys_pass_the_acl_for_their_own_agent_only(certs, router, fmt):
    """Issue 14: under the default-deny router the ROS 2 profile's cmd_vel of robot 1 passes
    from agent1 (to robot 1's bridge and to the simulator), not from agent2 or any other
    identity; robot 1's pose passes from its bridge to agent1, and agent2 may not subscribe to
    it. Both key formats (zenoh-bridge-ros2dds, rmw_zenoh)."""
    from runtime.keys import topic_key
    from runtime.vehicle.ros2_profile import encode_pose_stamped, encode_twist

    def key(name: str) -> str:
        base = topic_key("robot1", name)
        return base if fmt == "bridge" else f"0/{base}/geometry_msgs::msg::dds_::X_/RIHS01_0"

    with ExitStack() as stack:
        a1, a2, bridge, sim, st, robot2 = (stack.enter_context(client(certs, router, i))
                                           for i in ("agent1", "agent2", "robot1", "sim", "streamer", "robot2"))
        at_bridge, at_sim = Inbox(bridge, key("cmd_vel")), Inbox(sim, key("cmd_vel"))
        at_agent1, at_agent2 = Inbox(a1, key("pose")), Inbox(a2, key("pose"))
        legit = a1.declare_publisher(key("cmd_vel"))
        wait_matching(legit)
        for rogue in (a2, st, robot2):  # (a session's own subscribers hear its puts: the rogues have none)
            rogue.put(key("cmd_vel"), encode_twist(9.0, 9.0))
        real = encode_twist(0.1, 0.0)
        legit.put(real)
        at_bridge.wait_for(real)
        at_sim.wait_for(real)
        assert at_bridge.payloads() == [real] and at_sim.payloads() == [real]
        pose_pub = bridge.declare_publisher(key("pose"))
        wait_matching(pose_pub)
        for rogue in (st, robot2):  # nobody else may pose as robot 1
            rogue.put(key("pose"), encode_pose_stamped(1.0, 9.0, 9.0, 0.0))
        pose = encode_pose_stamped(2.0, 0.5, 0.0, 0.0)
        pose_pub.put(pose)
        at_agent1.wait_for(pose)
        assert at_agent1.payloads() == [pose]
        assert pose not in at_agent2.payloads()  # its subscription to robot 1's pose was denied


@pytest.mark.timeout(60)
def test_ros2_graph_tokens_pass_for_their_own_node_only(certs, router):
    """rmw_zenoh's graph tokens (runtime/vehicle/ros2_graph.py): agent1 announces its node
    ``/robot1/atugv_agent_1``, robot 1's side any node in ``/robot1``, the simulator ``/atugv_sim``;
    every identity (a ROS 2 tool behind the monitor identity) sees them. Agent 2 cannot announce
    agent 1's node, nor robot 2 a node in robot 1's namespace."""
    from runtime.vehicle.ros2_graph import GraphNode, agent_node, sim_node
    from runtime.vehicle.ros2_profile import Ros2Settings

    r2 = Ros2Settings(key_format="rmw_zenoh")
    with ExitStack() as stack:
        a1, a2, robot1, robot2, sim, mon = (stack.enter_context(client(certs, router, i))
                                            for i in ("agent1", "agent2", "robot1", "robot2", "sim", "monitor"))
        seen: set[str] = set()
        cond = threading.Condition()

        def on_token(sample):
            with cond:
                seen.add(str(sample.key_expr))
                cond.notify_all()

        sub = mon.liveliness().declare_subscriber("@ros2_lv/**", on_token, history=True)
        driver = GraphNode("x3_driver", "/robot1", ())
        rogue = [(a2, agent_node(r2, 1)), (robot2, driver)]
        legit = [(a1, agent_node(r2, 1)), (robot1, driver), (sim, sim_node(r2, (1, 2)))]
        tokens, want, spoofed = [], set(), set()
        for group, keyset in ((rogue, spoofed), (legit, want)):  # the spoofs first: the legit ones are the barrier
            for s, node in group:
                ks = node.tokens(0, str(s.info.zid()))
                keyset.update(ks)
                tokens += [s.liveliness().declare_token(k) for k in ks]
        with cond:
            assert cond.wait_for(lambda: want <= seen, 20), sorted(want - seen)
        assert not (seen & spoofed), sorted(seen & spoofed)
        # a liveliness query through the router sometimes comes back empty right after the tokens
        # are seen (measured: 1 in 3 runs after another test): asked again until it holds them
        deadline, replies = time.monotonic() + 20.0, set()
        while not want <= replies and time.monotonic() < deadline:
            replies = {str(r.ok.key_expr) for r in mon.liveliness().get("@ros2_lv/**", timeout=5.0) if r.ok is not None}
        assert want <= replies and not (replies & spoofed), (sorted(want - replies), sorted(replies & spoofed))
        sub.undeclare()
        for t in tokens:
            t.undeclare()
