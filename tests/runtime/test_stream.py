"""Streamer and abort over real Zenoh sessions on loopback; fake agents = liveliness tokens."""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import confirm_arm, free_port

from planner.api import Planner
from planner.documents.plan_file import write_plan
from planner.errors import BadInput
from runtime import keys
from runtime.abort import AbortStatus, send_abort
from runtime.streaming.cli import load_plan_arg
from runtime.streaming.outcome import StreamOutcome, StreamSettings
from runtime.streaming.schedule import AgentsMissing, build_schedule, check_plan
from runtime.streaming.streamer import Streamer
from runtime.wire import Abort, AgentState, Arm, CellSetpoint, ElbowSetpoints, GatewayState, GatewayStatus, Mode
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
ROOM = [{"vertices": [[-4.0, -4.0], [5.0, -4.0], [5.0, 5.0], [-4.0, 5.0]]}]
SEVEN_AGENTS = [keys.alive_agent_key(c) for c in (1, 2, 3, 4)] + [keys.ALIVE_GATEWAY]
MOTORIZED_SEVEN = ("5-1", "5-2", "6-2", "6-3", "7-1", "7-3")


def plan(dx: float, rate_hz: float = 50.0) -> dict:
    """A real (linear) seven-cell plan moving dx metres; verified when the verifier exists."""
    from planner.verification import verify_document

    doc = Planner().plan({"vehicle": "seven_cell", "corridor": ROOM, "goal": {"d": [dx, 0.0]}},
                         method="linear", rate_hz=rate_hz).plan
    doc["verification"] = verify_document(doc).to_dict()
    return doc


@pytest.fixture(scope="module")
def short_plan():
    return plan(0.05)  # 0.78 s, 40 samples at 50 Hz


@pytest.fixture(scope="module")
def long_plan():
    return plan(0.5)  # 2.42 s


@pytest.fixture(scope="module")
def other_plan():
    return plan(0.4)


@pytest.fixture
def net():
    """(streamer session, agents session, port): the first listens, the second connects."""
    port = free_port()
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as a:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as b:
            yield a, b, port


class FakeAgents:
    """Liveliness tokens plus recording subscribers, on the agents' session. Like the real
    parties they confirm an Arm (a state naming its plan, armed, with its ``Arm.t``) and an
    abort (its id); ``arm_misses[token key]`` Arms that party misses first (inf: all)."""

    def __init__(self, session, tokens, cells=(1, 2, 3, 4)) -> None:
        self.token_keys = list(tokens)
        self.tokens = [session.liveliness().declare_token(k) for k in tokens]
        self.setpoints: dict[int, list[tuple[float, CellSetpoint]]] = {c: [] for c in cells}
        self.elbows: list[tuple[float, ElbowSetpoints]] = []
        self.arms: "queue.Queue[Arm]" = queue.Queue()
        self.aborts: "queue.Queue[Abort]" = queue.Queue()
        self.first_setpoint = threading.Event()
        self.last_seen: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.cell_setpoint_key(c), self._cell(c)) for c in cells]
        self.subs.append(session.declare_subscriber(keys.ELBOW_SETPOINTS, self._elbow))
        self.subs.append(session.declare_subscriber(keys.CONTROL_ARM, self._arm))
        self.subs.append(session.declare_subscriber(keys.CONTROL_ABORT, self._abort))
        self._session = session
        self._abort_ids: set[str] = set()
        self._arms_seen: set[Arm] = set()
        self.arm_misses: dict[str, float] = {}
        self.arm_puts = 0  # every Arm received, repeats included
        self.confirm = True  # echo every abort's id like real agents and gateway (runtime.abort)
        self.done_seq: int | None = None
        self.done = threading.Event()
        self._done_keys: set[str] = set()
        self._n_keys = len(cells) + 1

    def expect_last(self, seq: int) -> None:
        self.done_seq = seq

    def _mark(self, key: str, seq: int) -> None:
        if self.done_seq is not None and seq == self.done_seq:
            with self._lock:
                self._done_keys.add(key)
                if len(self._done_keys) == self._n_keys:
                    self.done.set()

    def _cell(self, cell):
        def cb(sample):
            msg = CellSetpoint.from_bytes(sample.payload.to_bytes())
            with self._lock:
                self.setpoints[cell].append((time.time(), msg))
            self.first_setpoint.set()
            self._mark(f"cell{cell}", msg.seq)

        return cb

    def _elbow(self, sample):
        msg = ElbowSetpoints.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.elbows.append((time.time(), msg))
        self._mark("elbows", msg.seq)

    def _arm(self, sample) -> None:
        """Record each Arm once (it is repeated until confirmed); confirm it for every party
        whose token this fake holds, but for the Arms a party is to miss."""
        arm = Arm.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.arm_puts += 1
            first = arm not in self._arms_seen
            self._arms_seen.add(arm)
            deaf = {k for k, n in self.arm_misses.items() if n > 0}
            self.arm_misses = {k: n - 1 for k, n in self.arm_misses.items()}
        if first:
            self.arms.put(arm)
        hearing = set(self.token_keys) - deaf
        cells = [int(k.rsplit("/", 1)[1]) for k in hearing if k.startswith(keys.ALIVE_PREFIX + "/agent/")]
        confirm_arm(self._session, arm, cells, gateway=keys.ALIVE_GATEWAY in hearing)

    def _abort(self, sample) -> None:
        """Record each abort once (it is repeated until confirmed) and confirm it for every party
        whose token this fake holds."""
        abort = Abort.from_bytes(sample.payload.to_bytes())
        with self._lock:
            first = abort.abort_id not in self._abort_ids
            self._abort_ids.add(abort.abort_id)
        if first:
            self.aborts.put(abort)
        if not self.confirm:
            return
        for tok_key in self.token_keys:
            if tok_key == keys.ALIVE_GATEWAY:
                self._session.put(keys.GATEWAY_STATUS, GatewayStatus(time.time(), GatewayState.ESTOP, "abort",
                                                                    abort_id=abort.abort_id, abort_reason=abort.reason).to_bytes())
            elif tok_key.startswith(keys.ALIVE_PREFIX + "/agent/"):
                cell = int(tok_key.rsplit("/", 1)[1])
                self._session.put(keys.agent_state_key(cell), AgentState(
                    time.time(), cell, Mode.ABORTED, None, -1, (0.0, 0.0), None, 0, 0, abort_reason=abort.reason,
                    abort_id=abort.abort_id).to_bytes())

    def close(self) -> None:
        for e in self.subs + self.tokens:
            e.undeclare()


@pytest.fixture
def agents(net):
    made = []

    def make(tokens=SEVEN_AGENTS, **kw):
        fa = FakeAgents(net[1], tokens, **kw)
        made.append(fa)
        return fa

    yield make
    for fa in made:
        fa.close()


def run_in_thread(streamer: Streamer):
    out: "queue.Queue" = queue.Queue()

    def target():
        try:
            out.put(streamer.run())
        except BaseException as exc:  # surfaced by the test
            out.put(exc)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, out


# --- refusal --------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_refuses_when_an_agent_is_missing_and_names_it(net, agents, short_plan):
    a, _, _ = net
    agents(tokens=[keys.alive_agent_key(c) for c in (1, 2, 3)])  # no cell 4, no gateway
    streamer = Streamer(a, short_plan, StreamSettings(preflight=None, alive_timeout=1.0))
    with pytest.raises(AgentsMissing, match=r"not alive: agent of cell 4 \(atugv/alive/agent/4\), servo gateway "
                                            r"\(atugv/alive/gateway\)$") as info:
        streamer.run()
    assert info.value.exit_code == 5


@pytest.mark.timeout(30)
def test_refuses_when_only_the_gateway_is_missing(net, agents, short_plan):
    a, _, _ = net
    agents(tokens=SEVEN_AGENTS[:-1])
    with pytest.raises(AgentsMissing, match=r"not alive: servo gateway \(atugv/alive/gateway\)$"):
        Streamer(a, short_plan, StreamSettings(preflight=None, alive_timeout=1.0)).run()


def test_check_plan_refusals(short_plan):
    """The streamer verifies the document itself: its own ``verification`` field is not
    trusted either way."""
    import copy

    with pytest.raises(BadInput, match=r"status is 'failed', only 'optimal' plans are streamed"):
        check_plan({**short_plan, "status": "failed"})
    without = {k: v for k, v in short_plan.items() if k != "verification"}
    check_plan(without)  # verified here, no embedded report needed
    check_plan({**short_plan, "verification": {"passed": False}})  # a stale flag neither
    moved = copy.deepcopy(short_plan)  # cell 1 moved 0.45 m after verification (the case)
    moved["samples"]["cells"]["1"] = [[x + 0.45, y] for x, y in moved["samples"]["cells"]["1"]]
    with pytest.raises(BadInput, match=r"independent verifier finds it failed: .*positions_match_q"):
        check_plan(moved)
    edited = copy.deepcopy(short_plan)  # the coordinates edited: the id no longer matches
    edited["samples"]["q"][5][4] += 0.01
    with pytest.raises(BadInput, match=r"the id does not match its request and samples .*changed after it was made"):
        check_plan(edited)
    check_plan(moved, verify=False)  # transport benchmarks only


def _moved(plan: dict) -> dict:
    import copy

    moved = copy.deepcopy(plan)  # cell 1 moved 0.45 m after verification: the id still matches
    moved["samples"]["cells"]["1"] = [[x + 0.45, y] for x, y in moved["samples"]["cells"]["1"]]
    return moved


def _edited(plan: dict) -> dict:
    import copy

    edited = copy.deepcopy(plan)  # the coordinates edited: the id no longer matches
    edited["samples"]["q"][5][4] += 0.01
    return edited


@pytest.mark.parametrize("encode", ["json", "binary"])
@pytest.mark.parametrize("edit, match", [
    (lambda p: {**p, "status": "failed"}, r"status is 'failed', only 'optimal' plans are streamed"),
    (_moved, r"independent verifier finds it failed: .*positions_match_q"),
    (_edited, r"the id does not match its request and samples .*changed after it was made"),
    (lambda p: {**p, "samples": {**p["samples"], "t": p["samples"]["t"][:-1]}}, r"replan\.samples\.q: expected \d+ samples"),
])
def test_check_plan_bytes_refusals(short_plan, encode, edit, match):
    """A replan as the solver process sends it (either encoding) is refused as ``check_plan``
    refuses a document; the verifier reads the very bytes."""
    from planner.documents.plan_file import plan_binary_bytes
    from planner.typed import encode_json
    from runtime.streaming.schedule import check_plan_bytes

    to_bytes = encode_json if encode == "json" else plan_binary_bytes
    assert check_plan_bytes(to_bytes(short_plan), "replan").id == short_plan["id"]
    with pytest.raises(BadInput, match=match):
        check_plan_bytes(to_bytes(edit(short_plan)), "replan")


@pytest.mark.parametrize("settings, match", [
    (dict(start_in=-1.0), r"--start-in: must be a finite number >= 0 s"),
    (dict(rate_hz=0.0), r"--rate: must be > 0 Hz"),
    (dict(lead=float("nan")), r"--lead: must be a finite number >= 0 s"),
    (dict(alive_timeout=0), r"--alive-timeout: must be > 0 s"),
])
def test_settings_errors(settings, match):
    with pytest.raises(BadInput, match=match):
        StreamSettings(**settings)


def test_schedule_errors(short_plan):
    broken = json.loads(json.dumps(short_plan))
    del broken["samples"]["cell_velocity"]["3"]
    with pytest.raises(BadInput, match=r"plan\.samples\.cell_velocity: no cell 3"):
        build_schedule(broken)
    broken = json.loads(json.dumps(short_plan))
    broken["samples"]["elbows"]["6-3"] = broken["samples"]["elbows"]["6-3"][:-1]
    with pytest.raises(BadInput, match=r"plan\.samples\.elbows\.6-3: expected 40 samples \(one per t\), got 39"):
        build_schedule(broken)
    with pytest.raises(BadInput, match=r"neither a plan file nor a plan id"):
        load_plan_arg(None, "not-a-plan")


# --- the schedule ---------------------------------------------------------------------------


def test_schedule_takes_plan_samples_and_motorized_links_only(short_plan):
    s = build_schedule(short_plan)
    samples = short_plan["samples"]
    assert s.rate_hz == 50.0 and s.cells == (1, 2, 3, 4) and s.needs_gateway
    assert s.links == MOTORIZED_SEVEN
    assert np.array_equal(s.t, samples["t"])
    assert np.array_equal(s.p[:, 3], samples["cells"]["4"]) and np.array_equal(s.a[:, 0], samples["cell_acceleration"]["1"])
    assert np.array_equal(s.elbows[:, s.links.index("6-3")], samples["elbows"]["6-3"])


def test_schedule_rate_override_interpolates(short_plan):
    s = build_schedule(short_plan, rate_hz=25.0)
    t = np.asarray(short_plan["samples"]["t"])
    assert s.rate_hz == 25.0
    assert np.allclose(np.diff(s.t)[:-1], 0.04) and s.t[-1] == t[-1]
    # every other sample of the 50 Hz plan lies on the 25 Hz grid
    assert np.allclose(s.v[:, 1], np.asarray(short_plan["samples"]["cell_velocity"]["2"])[::2][: len(s.t) - 1].tolist()
                       + [short_plan["samples"]["cell_velocity"]["2"][-1]])


# --- streaming ------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_stream_setpoints_in_order_at_the_plan_rate(net, agents, short_plan):
    a, _, _ = net
    fa = agents()
    n = len(short_plan["samples"]["t"])
    fa.expect_last(n - 1)
    lead = 0.2
    streamer = Streamer(a, short_plan, StreamSettings(preflight=None, start_in=0.3, lead=lead))
    result = streamer.run()
    assert result.outcome is StreamOutcome.COMPLETED
    assert (result.published, result.skipped) == (n, 0)
    assert fa.done.wait(10), "last setpoints not received"
    arm = fa.arms.get(timeout=5)
    assert (arm.plan_id, arm.t_start, arm.armed_by, arm.replaces) == (short_plan["id"], result.t_start, str(a.zid()), None)
    assert arm.t <= result.t_start - 0.3 + 0.05  # when it was issued
    t_plan = np.asarray(short_plan["samples"]["t"])
    for cell, got in fa.setpoints.items():
        msgs = [m for _, m in got]
        assert [m.seq for m in msgs] == list(range(n))
        assert all(m.plan_id == short_plan["id"] for m in msgs)
        assert np.allclose([m.t_exec for m in msgs], result.t_start + t_plan, atol=1e-9, rtol=0)
        assert np.allclose([m.p for m in msgs], short_plan["samples"]["cells"][str(cell)])
        assert np.allclose([m.v for m in msgs], short_plan["samples"]["cell_velocity"][str(cell)])
        # paced: none published before (t_exec - lead); the whole stream spans the plan
        arrivals = np.array([t for t, _ in got])
        assert np.all(arrivals >= np.array([m.t_exec for m in msgs]) - lead - 0.005)
        assert arrivals[-1] - arrivals[0] >= t_plan[-1] - 0.05
    msgs = [m for _, m in fa.elbows]
    assert [m.seq for m in msgs] == list(range(n))
    assert all(tuple(m.angles) == MOTORIZED_SEVEN for m in msgs)
    assert np.allclose([m.angles["5-2"] for m in msgs], short_plan["samples"]["elbows"]["5-2"])


@pytest.mark.timeout(30)
def test_an_arm_a_party_missed_is_repeated_until_it_confirms(net, agents, short_plan):
    """A one-shot put can miss a subscriber (runtime.abort measured 2 of 12 for aborts): an agent
    that missed the Arm would stay idle while the others move. The streamer repeats it, and its
    first tick waits until every party has confirmed."""
    a, _, _ = net
    fa = agents()
    fa.arm_misses = {keys.alive_agent_key(3): 2, keys.ALIVE_GATEWAY: 1}
    n = len(short_plan["samples"]["t"])
    fa.expect_last(n - 1)
    result = Streamer(a, short_plan, StreamSettings(preflight=None, start_in=0.5, lead=0.2)).run()
    assert result.outcome is StreamOutcome.COMPLETED, result.message
    assert (result.published, result.skipped) == (n, 0)
    assert fa.done.wait(10)
    assert fa.arm_puts >= 3 and fa.arms.qsize() == 1  # the same Arm, put again


@pytest.mark.timeout(30)
def test_a_party_that_never_confirms_the_arm_stops_the_stream_before_any_setpoint(net, agents, short_plan):
    a, _, _ = net
    fa = agents()
    fa.arm_misses = {keys.alive_agent_key(2): float("inf")}
    result = Streamer(a, short_plan, StreamSettings(preflight=None, start_in=0.2, arm_confirm_s=0.5)).run()
    assert result.outcome is StreamOutcome.NOT_ARMED
    assert result.message.startswith(f"not armed: agent of cell 2 (nothing heard from it) did not confirm the arm of plan "
                                     f"{short_plan['id']} within 0.5 s (sent "), result.message
    assert (result.published, result.skipped) == (0, 0) and not fa.first_setpoint.is_set()
    assert result.abort is not None and result.abort.status is AbortStatus.CONFIRMED  # nothing is left armed
    assert fa.aborts.get(timeout=5).reason == result.message.split("; abort ")[0]
    sends = int(re.search(r"\(sent (\d+) times\)", result.message).group(1))
    assert 2 <= fa.arm_puts <= sends <= 6  # repeated, at most every 0.1 s for 0.5 s (fewer when the machine stalls it)


@pytest.mark.timeout(30)
def test_a_streamer_that_falls_behind_aborts_instead_of_reporting_completion(net, agents, long_plan):
    """With no lead every tick's t_exec has passed when its turn comes (each is skipped, never
    sent late): after max_late_s of that the streamer aborts, it does not call the run complete."""
    a, _, _ = net
    fa = agents()
    streamer = Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05, lead=0.0, max_late_s=0.2))
    result = streamer.run()
    assert result.outcome is StreamOutcome.FELL_BEHIND
    assert result.message.startswith("streamer fell behind: every tick for 0.2")
    assert result.published == 0 and 10 <= result.skipped < len(long_plan["samples"]["t"])
    assert result.abort is not None and result.abort.status is AbortStatus.CONFIRMED
    assert fa.aborts.get(timeout=5).reason == result.abort.abort.reason == result.message.split("; abort ")[0]


@pytest.mark.timeout(30)
def test_the_last_tick_is_sent_even_when_late(net, agents, short_plan):
    """Every tick late (no lead) on a plan shorter than ``max_late_s``: each is skipped but the
    last, the rest the plan ends at, which no later tick would bring (the agents would end in
    deadman, the gateway in hold)."""
    a, _, _ = net
    fa = agents()
    n = len(short_plan["samples"]["t"])
    fa.expect_last(n - 1)
    streamer = Streamer(a, short_plan, StreamSettings(preflight=None, start_in=0.3, lead=0.0, max_late_s=60.0))
    result = streamer.run()
    assert result.outcome is StreamOutcome.COMPLETED
    assert (result.published, result.skipped) == (1, n - 1)
    assert fa.done.wait(10), "the last setpoints were not received"
    for got in fa.setpoints.values():
        assert [(m.seq, m.last) for _, m in got] == [(n - 1, True)]
    assert [(m.seq, m.last) for _, m in fa.elbows] == [(n - 1, True)]


@pytest.mark.timeout(30)
def test_stop_publishes_abort(net, agents, long_plan):
    a, _, _ = net
    fa = agents()
    streamer = Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05))
    th, out = run_in_thread(streamer)
    assert fa.first_setpoint.wait(10)
    streamer.stop("test says stop")
    result = out.get(timeout=10)
    th.join(5)
    assert result.outcome is StreamOutcome.ABORTED
    assert result.message.startswith("test says stop; abort confirmed by 5 of 5"), result.message
    assert fa.aborts.get(timeout=5).reason == "test says stop"
    assert 0 < result.published < len(long_plan["samples"]["t"])


@pytest.mark.timeout(30)
def test_an_operators_abort_stops_the_streamer_and_keeps_its_reason(net, agents, long_plan):
    a, b, _ = net
    fa = agents()
    streamer = Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05))
    th, out = run_in_thread(streamer)
    assert fa.first_setpoint.wait(10)
    report = send_abort(b, "operator: person in the room")  # another session, another tool
    assert report.status is AbortStatus.CONFIRMED, report.summary()
    result = out.get(timeout=10)
    th.join(5)
    assert result.outcome is StreamOutcome.OPERATOR_ABORT
    assert result.message == "aborted by an operator: operator: person in the room"
    assert fa.aborts.get(timeout=5).reason == "operator: person in the room"
    with pytest.raises(queue.Empty):  # and no second abort that would overwrite its reason
        fa.aborts.get(timeout=0.5)
    assert 0 < result.published < len(long_plan["samples"]["t"])


@pytest.mark.timeout(30)
def test_stop_event_aborts(net, agents, long_plan):
    a, _, _ = net
    fa = agents()
    stop = threading.Event()
    out: "queue.Queue" = queue.Queue()
    th = threading.Thread(target=lambda: out.put(Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05)).run(stop)))
    th.start()
    assert fa.first_setpoint.wait(10)
    stop.set()
    assert out.get(timeout=10).outcome is StreamOutcome.ABORTED
    th.join(5)
    assert fa.aborts.get(timeout=5).reason == "stop requested"


@pytest.mark.timeout(30)
def test_a_newer_plan_preempts_the_running_one(net, agents, long_plan, other_plan):
    a, b, _ = net
    fa = agents()
    first = Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05))
    th1, out1 = run_in_thread(first)
    assert fa.first_setpoint.wait(10)
    second = Streamer(b, other_plan, StreamSettings(preflight=None, start_in=0.05))  # another operator, another session
    th2, out2 = run_in_thread(second)
    r1 = out1.get(timeout=10)
    assert r1.outcome is StreamOutcome.PREEMPTED and other_plan["id"] in r1.message
    th1.join(5)
    # the second keeps streaming; its setpoints arrive after the first one stopped
    seen_second = threading.Event()
    wait_sub = a.declare_subscriber(keys.cell_setpoint_key(1), lambda s: seen_second.set()
                                    if CellSetpoint.from_bytes(s.payload.to_bytes()).plan_id == other_plan["id"] else None)
    try:
        assert seen_second.wait(10)
    finally:
        wait_sub.undeclare()
    second.stop("done")
    assert out2.get(timeout=10).outcome is StreamOutcome.ABORTED
    th2.join(5)
    # the only abort is the second's (preemption does not abort)
    assert fa.aborts.get(timeout=5).reason == "done"
    assert fa.aborts.empty()
    arms = [fa.arms.get(timeout=5), fa.arms.get(timeout=5)]
    assert [x.plan_id for x in arms] == [long_plan["id"], other_plan["id"]]


@pytest.mark.timeout(30)
def test_agents_following_another_plan_preempt_when_its_arm_was_not_heard(net, agents, long_plan, other_plan):
    """In a peer mesh a one-shot Arm can reach the agents and miss a streamer (the real rig's
    preemption test once ran the older plan on for 10 s while the agents followed the newer).
    Here no Arm of the other plan is put at all: the agents' states alone tell the streamer (an
    agent's state of another plan before it followed ours is no preemption: tests/runtime/test_arming.py)."""
    a, b, _ = net
    fa = agents()
    first = Streamer(a, long_plan, StreamSettings(preflight=None, start_in=0.05))
    th, out = run_in_thread(first)
    assert fa.first_setpoint.wait(10)  # every agent has confirmed ours: it follows our plan
    pub = b.declare_publisher(keys.agent_state_key(2))
    pub.put(AgentState(time.time(), 2, Mode.ARMED, other_plan["id"], 5, (0.0, 0.0), 0.01, 0, 0).to_bytes())
    result = out.get(timeout=10)
    th.join(5)
    pub.undeclare()
    assert result.outcome is StreamOutcome.PREEMPTED
    assert result.message == f"preempted by plan {other_plan['id']} (the agent of cell 2 follows it; its Arm was not heard here)"
    assert fa.aborts.empty()  # a preemption publishes no abort


# --- the CLI --------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_abort_command_exits_0_when_every_party_confirms(net, agents):
    _, _, port = net
    fa = agents()
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "abort", "--reason", "cli test",
                           "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert fa.aborts.get(timeout=10).reason == "cli test"
    assert "atugv abort: confirmed (cli test): confirmed by 5 of 5" in proc.stderr, proc.stderr


@pytest.mark.timeout(60)
def test_abort_command_names_who_did_not_confirm_and_exits_9(net, agents):
    """A party that is alive (its token) but never echoes the abort's id is named, exit 9."""
    _, _, port = net
    agents()
    silent = agents(tokens=[keys.alive_agent_key(7)], cells=(7,))
    silent.confirm = False
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "abort", "--reason", "one is deaf", "--confirm-timeout", "0.5",
                           "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 9, proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("atugv abort: NOT CONFIRMED by everyone (one is deaf): confirmed by 5 of 6"), line
    assert "not confirmed by agent of cell 7 (no confirmation within 0.5 s)" in line, line
    assert silent.aborts.get(timeout=5).reason == "one is deaf"  # it was told, it did not answer


@pytest.mark.timeout(60)
def test_abort_command_with_nobody_listening_exits_5(net):
    _, _, port = net
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "abort", "--reason", "unheard",
                           "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 5, proc.stderr
    assert "no agent or gateway alive to confirm it" in proc.stderr


@pytest.mark.timeout(60)
def test_send_abort_repeats_until_every_party_confirms(net, agents):
    """In process: the abort is repeated until confirmed; each party is told (once recorded)."""
    a, _, _ = net
    fa = agents()
    report = send_abort(a, "in process")
    assert report.status is AbortStatus.CONFIRMED and not report.missing
    assert set(report.confirmed) == {"agent of cell 1", "agent of cell 2", "agent of cell 3", "agent of cell 4", "servo gateway"}
    assert fa.aborts.get(timeout=5).reason == "in process" and report.sends >= 1


def test_send_abort_without_parties_says_nobody(net):
    a, _, _ = net
    report = send_abort(a, "nobody there", timeout_s=0.3)
    assert report.status is AbortStatus.NOBODY and report.confirmed == {} and report.elapsed_s >= 0.3


@pytest.mark.timeout(90)
def test_stream_command_sigterm_publishes_abort(net, agents, long_plan, tmp_path):
    _, _, port = net
    fa = agents()
    path = write_plan(tmp_path / "plan.json", long_plan)
    proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "stream", str(path), "--start-in", "0.2",
                             "--no-preflight", "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        assert fa.first_setpoint.wait(60), "no setpoint from `atugv stream`"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 130
        assert fa.aborts.get(timeout=10).reason == "streamer interrupted (SIGTERM)"
        assert fa.arms.get(timeout=5).plan_id == long_plan["id"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err = proc.stderr.read()
    assert "atugv stream: aborted" in err, err


@pytest.mark.timeout(60)
def test_stream_command_missing_agents_exit_5(net, tmp_path, short_plan):
    _, _, port = net
    path = write_plan(tmp_path / "plan.json", short_plan)
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "stream", str(path), "--alive-timeout", "1",
                           "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 5
    assert "not alive: agent of cell 1 (atugv/alive/agent/1)" in proc.stderr


@pytest.mark.timeout(90)
def test_stream_a_plan_by_id_from_the_service_archive(net, agents, tmp_path):
    """serve -> archive -> `stream PLAN_ID`: the plan fetched by id is the verified one served."""
    from runtime.client import request_plan, wait_for_service
    from runtime.service.server import PlannerService, ServiceSettings
    from runtime.wire import PlanQuery

    a, b, _ = net
    fa = agents()
    with PlannerService(a, ServiceSettings(archive=tmp_path / "a.sqlite", workers=1)):
        assert wait_for_service(b, 10)
        served = request_plan(b, PlanQuery({"vehicle": "seven_cell", "corridor": ROOM, "goal": {"d": [0.05, 0.0]}},
                                           "linear", 50.0), timeout=60)
        fetched = load_plan_arg(b, served["id"])
    assert fetched.to_dict() == served
    assert fetched.verification is not None and fetched.verification["passed"] is True
    n = len(fetched.samples.t)
    fa.expect_last(n - 1)
    result = Streamer(b, fetched, StreamSettings(preflight=None, start_in=0.2, lead=0.2)).run()
    assert result.outcome is StreamOutcome.COMPLETED and result.published == n
    assert fa.done.wait(10)
    assert [m.seq for _, m in fa.setpoints[2]] == list(range(n))


def test_gateway_status_is_matched_by_plan_id_never_by_its_words(short_plan):
    """A status about another plan never aborts, even when its message names ours; a fault
    about ours always does; after the gateway acknowledged ours, its stop states do too."""
    from types import SimpleNamespace

    pid = short_plan["id"]

    def status(**fields):
        body = json.dumps({"t": time.time(), "message": "", **fields}).encode()
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: body))

    def armed_watch():
        st = Streamer(None, short_plan)
        assert st.schedule.needs_gateway
        st.watch.armed(Arm(pid, time.time()), first=True)
        return st.watch

    w = armed_watch()
    w.on_gateway_status(status(state="fault", message=f"cannot arm plan {pid}: fault", plan_id="0123456789abcdef"))
    w.on_gateway_status(status(state="running", message=f"running plan {pid}", plan_id="0123456789abcdef"))
    w.on_gateway_status(status(state="hold", message="setpoints stale", plan_id=None))  # not acknowledged: not ours
    assert w.reasons().lost is None
    w.on_gateway_status(status(state="fault", message="node 5: no STATE", plan_id=pid))
    assert w.reasons().lost == "servo gateway in fault (node 5: no STATE)"

    w = armed_watch()
    w.on_gateway_status(status(state="running", message="whatever the words", plan_id=pid))  # the acknowledgement
    w.on_gateway_status(status(state="estop", message="abort: operator", plan_id=None))
    assert w.reasons().lost == "servo gateway in estop (abort: operator)"

    w = armed_watch()  # the gateway confirming our own abort is no reason to stop (again)
    w.on_gateway_status(status(state="running", message="", plan_id=pid))
    w.sending_abort("ours1")
    w.on_gateway_status(status(state="estop", message="abort: ours", plan_id=pid, abort_id="ours1"))
    assert w.reasons().lost is None


def test_a_verified_replan_is_served_as_the_json_of_the_plan_sent(short_plan):
    """The solver process sends the binary sibling; what the streamer serves and archives is the
    same plan as JSON (same id, same numbers)."""
    import msgspec

    from planner.documents.plan_file import plan_binary_bytes
    from runtime.streaming.replanning import verified_replan

    doc, body = verified_replan(plan_binary_bytes(short_plan))
    assert doc.id == short_plan["id"]
    assert msgspec.json.decode(body) == msgspec.json.decode(msgspec.json.encode(short_plan))
