"""Fault injection in the closed-loop simulation, with real processes on loopback.

The rig (module scope): a listening peer session (the "hub", random port) holding the
simulator; the servo gateway on emulated hardware (``atugv gateway --emulate``) and one
``atugv agent`` per powered cell of the four-cell vehicle as child processes; the streamer
in-process on its own session. Each test plans a short linear move (4.5 s), homes the elbows,
streams, injects one fault once every agent tracks, and asserts what the vehicle does, what is
reported, and that no command is ever unsafe. Every child is reaped (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import collections
import copy
import json
import math
import os
import signal
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port

from planner.api import Planner
from planner.errors import BadInput
from planner.model.vehicle import load_vehicle
from planner.request.parse import request_from_table
from planner.verification import verify_document
from runtime import keys
from runtime.abort import AbortStatus
from runtime.demo import SERVO_MAP, Children, Readiness, _home_elbows
from runtime.simulator.models import SimSettings
from runtime.simulator.sim import Simulator
from runtime.streaming.outcome import StreamOutcome, StreamSettings
from runtime.streaming.schedule import check_plan
from runtime.streaming.streamer import Streamer
from runtime.vehicle.agent import AgentState, Mode, decode_sim_command, encode_mocap_pose
from runtime.wire import CellSetpoint
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow, pytest.mark.realtime]

VEHICLE = load_vehicle("four_cell")
POWERED = tuple(VEHICLE.powered_ids)
DEADMAN_S = 0.5  # the required bound: every commanded velocity is zero this long after a fault
REQUEST = {
    "vehicle": "four_cell",
    "goal": {"lambda1": 0.95, "lambda2": 0.9, "sigma_r": 0.1, "sigma_d": 0.0, "d": [0.6, 0.3]},
    "objective": {"minimize": "effort", "duration": 6.0},
    "corridor": [{"vertices": [[-2.5, -2.5], [2.5, -2.5], [2.5, 2.5], [-2.5, 2.5]]}],
}


@pytest.fixture(scope="module")
def plan() -> dict:
    doc = Planner().plan(REQUEST, method="linear").plan
    doc["verification"] = verify_document(doc, request_from_table(REQUEST)).to_dict()
    assert doc["verification"]["passed"]
    return doc


class Rig:
    """The hub session, the children, and what the hub hears."""

    def __init__(self, tmp: Path) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.stack = ExitStack()
        self.hub = self.stack.enter_context(open_session(peer_settings(listen=[self.endpoint])))
        self.children = Children(tmp / "logs")
        self.stack.callback(self.children.stop, None, 5.0)
        self.ready = Readiness(self.hub)
        self.stack.callback(self.ready.close)
        self.cond = threading.Condition()
        self.stream_box: dict = {}  # the last stream's result or error (the loop fixture)
        self.cmds: list[tuple[float, int, float, float]] = []  # (mono, cell, vx, vy)
        self.states: list[tuple[float, AgentState]] = []
        self.gateway_state: str | None = None
        self._decls = [
            self.hub.declare_subscriber("atugv/sim/cmd/*", self._on_cmd),
            self.hub.declare_subscriber("atugv/state/agent/*", self._on_state),
            self.hub.declare_subscriber(keys.GATEWAY_STATUS, self._on_gateway_status),
        ]
        for name in ("gateway", *(f"agent{c}" for c in POWERED)):
            self.spawn(name)

    def args(self, name: str) -> list[str]:
        conn = ["--connect", self.endpoint]
        if name == "gateway":
            return ["gateway", "--emulate", "--map", str(SERVO_MAP), "--vehicle", "four_cell", *conn]
        return ["agent", "--cell", name[len("agent"):], "--vehicle", "four_cell", *conn]

    def spawn(self, name: str):
        if name == "gateway":
            with self.cond:
                self.gateway_state = None  # only the new gateway's status counts
        return self.children.spawn(name, self.args(name))

    def ensure_all(self) -> None:
        """Restart whatever a previous test killed (reaping it first)."""
        for name in ("gateway", *(f"agent{c}" for c in POWERED)):
            proc = self.children.procs.get(name)
            if proc is None or proc.poll() is not None:
                if proc is not None:
                    self.children.stop([name], 5.0)
                self.spawn(name)

    def kill(self, name: str) -> float:
        """SIGKILL a child (no clean-up runs in it); the monotonic time of the kill."""
        proc = self.children.procs[name]
        t = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        self.children.stop([name], 1.0)  # reaped and recorded
        return t

    def _on_cmd(self, sample) -> None:
        try:
            _, vx, vy = decode_sim_command(sample.payload.to_bytes())
        except Exception:
            return
        cell = int(str(sample.key_expr).rsplit("/", 1)[1])
        with self.cond:
            self.cmds.append((time.monotonic(), cell, vx, vy))
            self.cond.notify_all()

    def _on_state(self, sample) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except Exception:
            return
        with self.cond:
            self.states.append((time.monotonic(), st))
            self.cond.notify_all()

    def _on_gateway_status(self, sample) -> None:
        try:
            state = json.loads(sample.payload.to_bytes())["state"]
        except Exception:
            return
        with self.cond:
            self.gateway_state = state
            self.cond.notify_all()

    def wait(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                out = pred()
                if out:
                    return out
                left = deadline - time.monotonic()
                assert left > 0, f"timed out waiting for {what}"
                self.cond.wait(min(left, 0.1))

    def latest_state(self, cell: int) -> AgentState | None:
        for _, st in reversed(self.states):
            if st.cell == cell:
                return st
        return None

    def wait_tracking(self, plan_id: str, cells=POWERED, timeout: float = 10.0) -> float:
        def all_tracking():
            return all((st := self.latest_state(c)) is not None and st.plan_id == plan_id and st.mode is Mode.TRACKING
                       for c in cells)

        try:
            self.wait(all_tracking, timeout, f"agents {cells} tracking {plan_id}")
        except AssertionError:
            streamer = self.stream_box.get("result", self.stream_box.get("error", "still running"))
            raise AssertionError(f"agents not tracking {plan_id}: {[self.latest_state(c) for c in cells]}; "
                                 f"gateway {self.gateway_state}; {len(self.cmds)} commands heard; streamer: {streamer}") from None
        return time.monotonic()

    def assert_stopped_after(self, t0: float, cells, bound: float = DEADMAN_S) -> None:
        """Every command of ``cells`` received from ``t0 + bound`` on is exactly zero, and each
        cell keeps publishing (a silent agent would leave an X3 running)."""
        self.wait(lambda: all(any(t > t0 + bound + 0.2 and c == cell for t, c, _, _ in self.cmds) for cell in cells),
                  5.0, f"commands of {cells} after the fault")
        with self.cond:
            late = [(t - t0, c, vx, vy) for t, c, vx, vy in self.cmds if c in cells and t > t0 + bound]
        moving = [x for x in late if (x[2], x[3]) != (0.0, 0.0)]
        assert not moving, f"non-zero commands more than {bound} s after the fault: {moving[:5]}"

    def assert_commands_within_limits(self) -> None:
        with self.cond:
            speeds = [math.hypot(vx, vy) for _, _, vx, vy in self.cmds]
        assert speeds and max(speeds) <= VEHICLE.limits.v_max * (1 + 1e-9)

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()
        self.stack.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("faults"))
    try:
        yield r
    finally:
        r.close()
        for info in r.children.finished.values():  # every child reaped
            with pytest.raises(ProcessLookupError):
                os.kill(info["pid"], 0)


class Geometry:
    """Watches the simulator's true positions: the smallest pair distance and wall clearance."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.min_pair = math.inf
        self.min_wall = math.inf
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        r = VEHICLE.cell_radius
        while not self._stop.wait(0.01):  # sampling period of the watcher
            pos = np.array(list(self.sim.positions().values()))
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[np.triu_indices(len(pos), 1)]
            self.min_pair = min(self.min_pair, float(d.min()))
            self.min_wall = min(self.min_wall, float((2.5 - np.abs(pos)).min() - r))

    def stop(self) -> None:
        self._stop.set()
        self._th.join()


class FaultySim(Simulator):
    """The simulator with a motion-capture fault for one cell: ``drop`` or ``delay`` (s)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.fault_cell: int | None = None
        self.fault: str | None = None
        self.delay_s = 0.0
        self._delayed: collections.deque = collections.deque()

    def _publish_mocap(self, now, placed) -> None:
        cell = self.fault_cell
        if self.fault is None or cell is None:
            return super()._publish_mocap(now, placed)
        super()._publish_mocap(now, {c: p for c, p in placed.items() if c != cell})
        if self.fault == "delay":  # stamped now, delivered delay_s later
            self._delayed.append((time.monotonic() + self.delay_s, encode_mocap_pose(now, *placed[cell], 0.0)))
            while self._delayed and self._delayed[0][0] <= time.monotonic():
                self._pubs[cell].put(self._delayed.popleft()[1])


@pytest.fixture()
def loop(rig, plan):
    """A fresh simulator (robots with a 0.3 s command watchdog unless a test says otherwise),
    everything alive, elbows homed to the plan's start; yields a function that starts the
    streamer on its own session and returns (thread, box)."""
    rig.ensure_all()
    with ExitStack() as stack:
        def make(sim_cls=Simulator, watchdog: float | None = 0.3):
            sim = stack.enter_context(sim_cls(rig.hub, VEHICLE, settings=SimSettings(command_timeout_s=watchdog)))
            need = {keys.ALIVE_GATEWAY, *(keys.alive_agent_key(c) for c in POWERED)}
            rig.ready.wait(lambda r: need <= r.alive and {keys.mocap_pose_key(c) for c in VEHICLE.ids} <= r.poses,
                           30.0, rig.children, "gateway, agents and motion capture")
            # a (re)started gateway takes an arm once its nodes answered (not while "starting")
            rig.wait(lambda: rig.gateway_state not in (None, "starting", "fault"), 15.0, "the gateway to be ready")
            stop = threading.Event()
            stack.callback(stop.set)
            _home_elbows(rig.hub, plan, rig.ready, rig.children, stop, timeout=10.0)
            geometry = Geometry(sim)
            stack.callback(geometry.stop)
            with rig.cond:
                rig.cmds.clear()
                rig.states.clear()
            return sim, geometry

        def stream(session_settings=None, doc=None, verify=True):
            session = stack.enter_context(open_session(session_settings or peer_settings(connect=[rig.endpoint])))
            # a fresh peer meshes with the others by gossip: wait until it sees every token
            need = {keys.ALIVE_GATEWAY, *(keys.alive_agent_key(c) for c in POWERED)}
            seen: set = set()
            cond = threading.Condition()

            def on_token(sample):
                with cond:
                    seen.add(str(sample.key_expr))
                    cond.notify_all()

            sub = session.liveliness().declare_subscriber(keys.ALIVE_PREFIX + "/**", on_token, history=True)
            with cond:
                assert cond.wait_for(lambda: need <= seen, 10.0), f"streamer session sees only {seen}"
            sub.undeclare()
            # lead 0.1 s (not one period): this streamer shares its process (and the GIL) with the
            # simulator and the watchers; on a loaded machine its ticks woke > 20 ms late and were
            # all skipped (never sent late), leaving the agents armed without a setpoint
            streamer = Streamer(session, doc or plan, StreamSettings(start_in=0.5, alive_timeout=3.0, verify=verify,
                                                                     lead=0.1))
            box: dict = {}
            rig.stream_box = box  # for wait_tracking's failure message

            def run():
                try:
                    box["result"] = streamer.run()
                except BaseException as exc:  # surfaced by the test
                    box["error"] = exc

            th = threading.Thread(target=run, daemon=True)
            th.start()
            stack.callback(th.join, 15.0)
            stack.callback(streamer.stop, "test teardown")
            return streamer, th, box, session

        yield make, stream


def finished(th, box, timeout: float = 10.0):
    th.join(timeout)
    assert not th.is_alive(), "streamer did not return"
    if "error" in box:
        raise box["error"]
    return box["result"]


def test_agent_killed_and_restarted_mid_run(rig, loop, plan):
    make, stream = loop
    sim, geometry = make()
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    t_kill = rig.kill("agent2")
    result = finished(th, box)
    # reported: the streamer aborts the others at once, naming who was lost
    assert result.outcome is StreamOutcome.AGENT_LOST
    assert result.message.startswith("agent of cell 2 lost (atugv/alive/agent/2); abort confirmed by 3 of 4"), result.message
    assert result.abort.missing == {"agent of cell 2": "not alive"}  # the others confirmed; the lost one is named
    rig.assert_stopped_after(t_kill, cells=(1, 3))
    for c in (1, 3):
        assert rig.latest_state(c).mode is Mode.ABORTED
    # the killed agent's robot stops on its own command watchdog (0.3 s + the robot's lag)
    rig.wait(lambda: time.monotonic() > t_kill + DEADMAN_S, 5.0, "the deadman bound")
    assert float(np.hypot(*sim.robots[2].v)) < 1e-3
    # restarted: it learns the abort in force from the others (runtime.abort.LatchKeeper), comes
    # up aborted with that abort's id and commands zero; it follows no plan until a new arm
    rig.spawn("agent2")
    t_restart = time.monotonic()
    abort_id = result.abort.abort.abort_id
    st = rig.wait(lambda: (s := rig.latest_state(2)) is not None and s.mode is Mode.ABORTED and s, 15.0,
                  "agent 2 back, holding the abort in force")
    assert st.abort_id == abort_id and st.plan_id is None, st
    rig.assert_stopped_after(t_restart, cells=(2,), bound=0.0)
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0
    rig.assert_commands_within_limits()


def test_agent_killed_without_robot_watchdog_keeps_moving_until_restarted(rig, loop, plan):
    """The ROSMASTER X3 driver has no command timeout: the killed agent's robot keeps its
    last command (this is why deployments need a robot-side watchdog); the restarted agent
    stops it with its first (zero) command; the other robots were stopped by the abort."""
    make, stream = loop
    sim, geometry = make(watchdog=None)
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    # killed while its robot moves (tracking starts at rest: a kill then leaves nothing to measure)
    rig.wait(lambda: float(np.hypot(*sim.robots[2].v)) > 0.02, 10.0, "robot 2 moving")
    t_kill = rig.kill("agent2")
    assert finished(th, box).outcome is StreamOutcome.AGENT_LOST
    rig.assert_stopped_after(t_kill, cells=(1, 3))
    rig.wait(lambda: time.monotonic() > t_kill + DEADMAN_S, 5.0, "the deadman bound")
    assert float(np.hypot(*sim.robots[2].v)) > 1e-3  # still moving: the hazard, measured
    # the killed agent's last command may still be in flight at t_kill (its timestamp is taken
    # before the signal): the restarted agent's commands are those heard after the spawn, and
    # nothing of cell 2 is heard between (a dead agent is silent)
    t_spawn = time.monotonic()
    with rig.cond:
        between = [t - t_kill for t, c, _, _ in rig.cmds if c == 2 and t_kill + 0.2 < t < t_spawn]
    assert not between, f"cell 2 commands heard while its agent was dead: {between[:5]}"
    rig.spawn("agent2")
    rig.wait(lambda: any(c == 2 and t > t_spawn for t, c, _, _ in rig.cmds), 15.0, "agent 2's first command")
    t_back = min(t for t, c, _, _ in rig.cmds if c == 2 and t > t_spawn)
    # the restarted agent commands zero from its first command on; the robot then stops within
    # its own deceleration (0.6 m/s^2 in the model: ~0.3 s from 0.2 m/s; the simulator runs in
    # this process, so on a loaded machine its clock may lag: wait for the stop, bounded)
    rig.wait(lambda: float(np.hypot(*sim.robots[2].v)) < 1e-2, 5.0, "robot 2 stopped by the restarted agent")
    with rig.cond:
        after = [(vx, vy) for t, c, vx, vy in rig.cmds if c == 2 and t >= t_back]
    assert after and all(v == (0.0, 0.0) for v in after), after[:5]
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0


def test_servo_gateway_killed(rig, loop, plan):
    make, stream = loop
    sim, geometry = make()
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    t_kill = rig.kill("gateway")
    result = finished(th, box)
    assert result.outcome is StreamOutcome.AGENT_LOST
    assert result.message.startswith("servo gateway lost (atugv/alive/gateway); abort confirmed by 3 of 4"), result.message
    assert result.abort.missing == {"servo gateway": "not alive"}
    rig.assert_stopped_after(t_kill, cells=POWERED)
    rig.wait(lambda: not sim.gateway_alive or None, 5.0, "the simulator to see the gateway gone")
    held = sim.elbow_angles()
    rig.wait(lambda: time.monotonic() > t_kill + DEADMAN_S + 0.2, 5.0, "the deadman bound")
    assert sim.elbow_angles() == pytest.approx(held, abs=1e-9)  # the elbows hold where they were
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0


def test_gateway_reports_fault_mid_run(rig, loop, plan):
    """The gateway stays alive but its elbows stop following (a node stops answering: FAULT,
    ESTOP on every node): the robots must not go on alone. The status is injected on the
    gateway's key (the hub is trusted here); the real gateway had acknowledged the plan."""
    make, stream = loop
    sim, geometry = make()
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    rig.wait(lambda: rig.gateway_state == "running", 5.0, "the gateway running the plan")
    t_fault = time.monotonic()
    rig.hub.put(keys.GATEWAY_STATUS, json.dumps({"t": time.time(), "state": "fault",
                                                 "message": "node 7: no STATE for more than 0.30 s"}).encode())
    result = finished(th, box)
    assert result.outcome is StreamOutcome.AGENT_LOST
    assert result.message.startswith("servo gateway in fault (node 7: no STATE for more than 0.30 s); abort confirmed by 4 of 4")
    assert result.abort.status is AbortStatus.CONFIRMED
    rig.assert_stopped_after(t_fault, cells=POWERED)
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0


def test_streamer_link_cut_and_restored(rig, loop, plan):
    make, stream = loop
    sim, geometry = make()
    streamer, th, box, session = stream()
    rig.wait_tracking(plan["id"])
    t_cut = time.monotonic()
    session.close()  # the streamer's link is gone: no more setpoints, no abort can be sent
    result = finished(th, box)
    assert result.outcome is StreamOutcome.LINK_LOST, result
    # every agent stops on its deadman (no setpoints for 0.3 s)
    rig.assert_stopped_after(t_cut, cells=POWERED)
    for c in POWERED:
        assert rig.latest_state(c).mode is Mode.DEADMAN
    # restored: a new session re-arms the plan; the agents follow it again, then it is stopped
    streamer2, th2, box2, _ = stream()
    rig.wait_tracking(plan["id"])
    t_stop = time.monotonic()
    streamer2.stop("operator stop")
    assert finished(th2, box2).outcome is StreamOutcome.ABORTED
    rig.assert_stopped_after(t_stop, cells=POWERED)
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0
    rig.assert_commands_within_limits()


@pytest.mark.parametrize("fault", ["drop", "delay"])
def test_motion_capture_dropped_or_delayed_for_one_robot(rig, loop, plan, fault):
    make, stream = loop
    sim, geometry = make(FaultySim)
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    t_fault = time.monotonic()
    sim.delay_s = 0.5  # twice the agent's --max-pose-age
    sim.fault_cell, sim.fault = 2, fault
    result = finished(th, box)
    assert result.outcome is StreamOutcome.AGENT_LOST
    assert result.message.startswith("agent of cell 2 stopped (deadman")
    rig.assert_stopped_after(t_fault, cells=POWERED)
    rig.wait(lambda: (st := rig.latest_state(2)) is not None and st.mode in (Mode.DEADMAN, Mode.ABORTED), 5.0,
             "agent 2 in deadman or aborted")
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0


def test_nan_and_absurd_setpoints(rig, loop, plan):
    make, stream = loop
    sim, geometry = make()
    streamer, th, box, _ = stream()
    rig.wait_tracking(plan["id"])
    pid = plan["id"]
    key = keys.cell_setpoint_key(2)
    now = time.time()
    # NaN (not valid in the wire format) and an absurd speed: counted, never applied
    rig.hub.put(key, json.dumps({"plan_id": pid, "seq": 10**6, "t_exec": now + 0.05, "p": [float("nan"), 0.0],
                                 "v": [0.0, 0.0], "a": [0.0, 0.0]}).encode())
    rig.hub.put(key, CellSetpoint(pid, 10**6 + 1, now + 0.05, (0.0, 0.0), (1e6, 0.0), (0.0, 0.0)).to_bytes())
    st = rig.wait(lambda: (s := rig.latest_state(2)) is not None and s.bad >= 1 and s.refused >= 1 and s, 5.0,
                  "agent 2 to count the bad and refused setpoints")
    assert st.mode is Mode.TRACKING and "result" not in box  # the run goes on
    streamer.stop("next case")
    assert finished(th, box).outcome is StreamOutcome.ABORTED
    # an absurd position from the stream itself (a corrupted plan that claims to be verified):
    # from 1 s on, cell 2's setpoints are 1 km away. The streamer refuses such a plan (its own
    # verification); past that check (verify=False, the agent's defence in depth is what is
    # tested here) the agent does not drive towards them (its tracking-error cut-off): it
    # reports deadman and the streamer stops the whole vehicle
    bad = copy.deepcopy(plan)
    track = bad["samples"]["cells"]["2"]
    for k in range(50, len(track)):
        track[k] = [track[k][0] + 1000.0, track[k][1] + 1000.0]
    with pytest.raises(BadInput, match=r"independent verifier finds it failed: positions_match_q"):
        check_plan(bad)
    streamer, th, box, _ = stream(doc=bad, verify=False)
    rig.wait_tracking(plan["id"])
    result = finished(th, box)
    t_bad = time.monotonic() - (time.time() - (result.t_start + float(bad["samples"]["t"][50])))  # as monotonic
    assert result.outcome is StreamOutcome.AGENT_LOST and result.message.startswith("agent of cell 2 stopped")
    # the streamer heard agent 2's deadman on its own session; the hub hears it too, maybe later
    rig.wait(lambda: (st := rig.latest_state(2)) is not None and st.mode in (Mode.DEADMAN, Mode.ABORTED), 5.0,
             "agent 2 in deadman or aborted")
    rig.assert_stopped_after(t_bad, cells=POWERED)
    rig.assert_commands_within_limits()
    assert geometry.min_pair > 2 * VEHICLE.cell_radius and geometry.min_wall > 0
