"""Agents against the real streamer process: deadman on a killed streamer, abort, preemption.

In this process: a listening session, the simulator and one agent per cell of a three-cell
vehicle (all powered, so no servo gateway is needed). ``atugv stream`` / ``atugv abort`` run as
subprocesses connected to it.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
from conftest import THREE_CELL, free_port

from planner.api import Planner
from planner.documents.plan_file import write_plan
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.priority import PrioritySettings, role
from runtime.simulator.sim import Simulator
from runtime.vehicle.agent import AgentState, Mode, RobotAgent, decode_sim_command
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

CELLS = (1, 2, 3)


def _plan(goal_d, start_d=(0.0, 0.0), v_max=None):
    req = {
        "vehicle": THREE_CELL,
        "start": {"d": list(start_d)},
        "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": list(goal_d)},
        "corridor": [{"vertices": [[-3, -3], [3, -3], [3, 3], [-3, 3]]}],
    }
    if v_max is not None:
        req["limits"] = {"v_max": v_max}
    doc = Planner().plan(req, method="linear").plan
    from planner.verification import verify_document

    doc["verification"] = verify_document(doc).to_dict()
    assert doc["verification"]["passed"]
    return doc


@pytest.fixture(scope="module")
def plans(tmp_path_factory):
    d = tmp_path_factory.mktemp("plans")
    a, b = _plan((1.5, 0.0)), _plan((0.0, 1.2))
    assert a["id"] != b["id"] and a["duration"] > 4.0
    return (write_plan(d / "a.json", a), a), (write_plan(d / "b.json", b), b)


class Watch:
    """Latest agent states and every command, per cell, with a condition to wait on."""

    def __init__(self, session):
        self.cond = threading.Condition()
        self.states: dict[int, AgentState] = {}
        self.cmds: dict[int, list[tuple[float, float, float]]] = {c: [] for c in CELLS}
        self.subs = []
        for c in CELLS:
            self.subs.append(session.declare_subscriber(keys.agent_state_key(c), self._state_cb(c)))
            self.subs.append(session.declare_subscriber(keys.sim_command_key(c), self._cmd_cb(c)))

    def _state_cb(self, c):
        def cb(s):
            st = AgentState.from_bytes(s.payload.to_bytes())
            with self.cond:
                self.states[c] = st
                self.cond.notify_all()

        return cb

    def _cmd_cb(self, c):
        def cb(s):
            cmd = decode_sim_command(s.payload.to_bytes())
            with self.cond:
                self.cmds[c].append(cmd)
                self.cond.notify_all()

        return cb

    def wait(self, pred, timeout=10.0, what=""):
        with self.cond:
            assert self.cond.wait_for(lambda: pred(self), timeout), f"timed out: {what}: {self.states}"

    def all_states(self, pred):
        return len(self.states) == len(CELLS) and all(pred(s) for s in self.states.values())

    def close(self):
        for s in self.subs:
            s.undeclare()


@pytest.fixture
def rig():
    """Listening session with the simulator, three agents and a watcher; the endpoint. They run
    in this process in the class `atugv agent` and `atugv sim` take (runtime.priority)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    vehicle = load_vehicle(THREE_CELL)
    d = PrioritySettings()
    with role(d.realtime_priority, d.realtime_nice), open_session(peer_settings(listen=[ep])) as a, \
            open_session(peer_settings(connect=[ep])) as b:
        watch = Watch(b)
        with Simulator(a, vehicle, seed=3):
            agents = [RobotAgent(a, c, vehicle).start() for c in CELLS]
            try:
                watch.wait(lambda w: w.all_states(lambda s: s.mode is Mode.IDLE), what="agents idle")
                yield ep, watch
            finally:
                for ag in agents:
                    ag.stop()
                watch.close()


class Procs:
    """Subprocesses of one test, all killed and reaped at the end."""

    def __init__(self):
        self.procs = []

    def start(self, *argv):
        p = subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.communicate(timeout=10)


@pytest.fixture
def procs():
    ps = Procs()
    yield ps
    ps.close()


@pytest.mark.timeout(60)
def test_killed_streamer_every_agent_commands_zero_within_half_a_second(rig, plans, procs):
    ep, watch = rig
    (path_a, plan_a), _ = plans
    stream = procs.start("stream", str(path_a), "--start-in", "0.5", "--connect", ep)
    watch.wait(lambda w: w.all_states(lambda s: s.mode is Mode.TRACKING and s.plan_id == plan_a["id"] and s.seq > 50),
               what="tracking plan A")
    with watch.cond:
        assert all(any(abs(c[1]) > 0.01 for c in watch.cmds[cell][-10:]) for cell in CELLS)  # moving
    os.kill(stream.pid, signal.SIGKILL)
    t_kill = time.time()
    stream.wait(timeout=5)

    def zero_after_kill(w, cell):
        return any(t > t_kill and (vx, vy) == (0.0, 0.0) for t, vx, vy in w.cmds[cell])

    watch.wait(lambda w: all(zero_after_kill(w, c) for c in CELLS), timeout=3.0, what="zero commands")
    with watch.cond:
        for c in CELLS:
            first_zero = next(t for t, vx, vy in watch.cmds[c] if t > t_kill and (vx, vy) == (0.0, 0.0))
            assert first_zero - t_kill <= 0.5, (c, first_zero - t_kill)
        n = {c: len(watch.cmds[c]) for c in CELLS}
    # and they keep commanding zero (the robot driver has no timeout)
    watch.wait(lambda w: all(len(w.cmds[c]) >= n[c] + 10 for c in CELLS), what="more commands")
    with watch.cond:
        for c in CELLS:
            assert all((vx, vy) == (0.0, 0.0) for _, vx, vy in watch.cmds[c][n[c]:])
    assert watch.all_states(lambda s: s.mode is Mode.DEADMAN)


@pytest.mark.timeout(60)
def test_abort_stops_every_agent(rig, procs, tmp_path):
    ep, watch = rig
    long = _plan((2.2, 0.0))  # long enough that a slow `atugv abort` start still lands mid-plan
    assert long["duration"] > 6.0
    path_a = write_plan(tmp_path / "long.json", long)
    stream = procs.start("stream", str(path_a), "--start-in", "0.5", "--connect", ep)
    watch.wait(lambda w: w.all_states(lambda s: s.mode is Mode.TRACKING and s.seq > 20), what="tracking")
    abort = procs.start("abort", "--reason", "test abort", "--connect", ep)
    assert abort.wait(timeout=20) == 0
    watch.wait(lambda w: w.all_states(lambda s: s.mode is Mode.ABORTED), timeout=5.0, what="aborted")
    t = time.time()
    watch.wait(lambda w: all(any(tc > t for tc, _, _ in w.cmds[c]) for c in CELLS), what="commands after abort")
    with watch.cond:
        for c in CELLS:
            assert all((vx, vy) == (0.0, 0.0) for tc, vx, vy in watch.cmds[c] if tc > t)
    # the streamer sees the operator's abort: it stops at once, publishes no abort of its own
    # (the agents keep the operator's reason) and exits 7 naming it
    assert stream.wait(timeout=10) == 7
    out = stream.stdout.read().decode()  # stderr goes to stdout here
    assert "operator_abort" in out and "aborted by an operator: test abort" in out, out


@pytest.fixture(scope="module")
def preempt_plans(tmp_path_factory):
    """A: 0.6 m along +x, slowly (22 s), so it still runs whenever B's process gets to arm; B:
    from the middle of A's path along +y. Wherever A has carried the vehicle, B's start is at
    most 0.3 m away: within the agents' 0.5 m tracking-error cut-off."""
    d = tmp_path_factory.mktemp("preempt")
    a, b = _plan((0.6, 0.0), v_max=0.05), _plan((0.3, 1.0), start_d=(0.3, 0.0))
    assert a["duration"] > 15.0
    return (write_plan(d / "a.json", a), a), (write_plan(d / "b.json", b), b)


@pytest.mark.timeout(120)
def test_newer_plan_preempts(rig, preempt_plans, procs):
    """The test before this one (plan B from A's start, armed once A was 2.4 s along) failed on
    a busy machine: B's process took long enough to start that A had carried the vehicle more
    than 0.5 m from B's start, and every agent's tracking-error cut-off (deadman) stopped it,
    as it should. Here B's start is within reach of wherever A is."""
    ep, watch = rig
    (path_a, plan_a), (path_b, plan_b) = preempt_plans
    stream_a = procs.start("stream", str(path_a), "--start-in", "0.5", "--connect", ep)
    watch.wait(lambda w: w.all_states(lambda s: s.plan_id == plan_a["id"] and s.mode is Mode.TRACKING and s.seq > 50),
               timeout=30, what="A")
    # B starts where the vehicle may not be: pre-flight would refuse it (that is its job); this
    # test is about preemption, so it is skipped here
    stream_b = procs.start("stream", str(path_b), "--start-in", "0.3", "--no-preflight", "--connect", ep)
    watch.wait(lambda w: w.all_states(lambda s: s.plan_id == plan_b["id"] and s.mode is Mode.TRACKING), timeout=60, what="B")
    assert stream_a.wait(timeout=10) == 6  # the streamer of A saw the newer arm and stopped
    with watch.cond:
        y0 = {c: watch.states[c].pose[1] for c in CELLS}
    # the agents follow B: the vehicle moves along +y, which A never commands
    watch.wait(lambda w: w.all_states(lambda s: s.plan_id == plan_b["id"] and s.mode is Mode.TRACKING
                                      and s.pose[1] > y0[s.cell] + 0.05), timeout=30, what="B moving the vehicle along +y")
    stream_b.send_signal(signal.SIGTERM)
    assert stream_b.wait(timeout=10) == 130


@pytest.mark.timeout(60)
def test_check_passes_at_the_start_and_names_each_displaced_cell(rig, plans, procs, tmp_path):
    ep, watch = rig
    (path_a, plan_a), _ = plans
    ok = procs.start("check", str(path_a), "--connect", ep)
    assert ok.wait(timeout=30) == 0, ok.stdout.read().decode()
    assert "ready: 3 agents ready" in ok.stdout.read().decode()
    away = write_plan(tmp_path / "away.json", _plan((1.0, 0.0), start_d=(0.3, 0.0)))  # the vehicle sits at the origin
    for command in (["check"], ["stream", "--start-in", "0.2"]):
        proc = procs.start(*command, str(away), "--connect", ep)
        assert proc.wait(timeout=30) == 2
        out = proc.stdout.read().decode()
        assert "not ready to arm" in out and "(tolerance 0.05 m)" in out, out
        for c in CELLS:  # each cell named, about 0.3 m away (the simulated motion capture is noisy)
            assert re.search(rf"cell {c}: at \([-0-9.]+, [-0-9.]+\), 0\.(29|30|31)\d m from the plan's start", out), out
    assert watch.all_states(lambda s: s.mode is Mode.IDLE)  # refused before anything was armed
    loose = procs.start("check", str(away), "--start-tolerance", "0.5", "--connect", ep)
    assert loose.wait(timeout=30) == 0, loose.stdout.read().decode()
