"""Acknowledged, latched aborts on the walkthrough's seven-cell rig, all real processes.

The rig (module scope): a listening peer session in the test (the "hub", which only watches),
`atugv sim --vehicle seven_cell --scenario door`, one `atugv agent` per powered cell (1-4) and
`atugv gateway --emulate --vehicle seven_cell`, each a child process connected to the hub.
`atugv stream`, `atugv abort` and `atugv sim --reset` run as the docs say, as subprocesses.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
from conftest import free_port, wait_until

from planner.documents.plan_file import write_plan
from planner.model.vehicle import load_vehicle
from runtime import keys
from runtime.demo import SERVO_MAP, Children, Readiness
from runtime.wire import AgentState, Arm, GatewayState, GatewayStatus, Mode
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[2]
VEHICLE = load_vehicle("seven_cell")
CELLS = VEHICLE.powered_ids
TRIES = 4  # aborts in a row mid-stream (bench/abort_bench.py runs many more, with both cores busy)


def cli(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "atugv_cli", *argv], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


class States:
    """The latest state of every agent and of the gateway, heard on the hub."""

    def __init__(self, session) -> None:
        self.agents: dict[int, AgentState] = {}
        self.gateway: GatewayStatus | None = None
        self._lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", self._agent),
                     session.declare_subscriber(keys.GATEWAY_STATUS, self._gateway)]

    def _agent(self, sample) -> None:
        st = AgentState.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.agents[st.cell] = st

    def _gateway(self, sample) -> None:
        st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        with self._lock:
            self.gateway = st

    def agent(self, cell: int) -> AgentState | None:
        with self._lock:
            return self.agents.get(cell)

    def all_aborted(self, abort_id: str) -> bool:
        with self._lock:
            agents_ok = all(c in self.agents and self.agents[c].mode is Mode.ABORTED and self.agents[c].abort_id == abort_id
                            for c in CELLS)
            return agents_ok and self.gateway is not None and self.gateway.abort_id == abort_id

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.stack = ExitStack()
        self.hub = self.stack.enter_context(open_session(peer_settings(listen=[self.endpoint])))
        self.states = States(self.hub)
        self.stack.callback(self.states.close)
        self.children = Children(tmp / "logs")
        self.stack.callback(self.children.stop, None, 5.0)
        self.ready = Readiness(self.hub)
        self.stack.callback(self.ready.close)
        self.children.spawn("sim", ["sim", "--vehicle", "seven_cell", "--scenario", "door", *self.conn()])
        for c in CELLS:
            self.spawn_agent(c)
        self.spawn_gateway()
        need = {keys.alive_agent_key(c) for c in CELLS} | {keys.ALIVE_GATEWAY}
        self.ready.wait(lambda r: need <= r.alive, 90, self.children, "agents and gateway")
        wait_until(lambda: self.states.gateway is not None and self.states.gateway.state is not GatewayState.STARTING, 30,
                   "the gateway past starting")

    def conn(self) -> list[str]:
        return ["--connect", self.endpoint]

    def spawn_agent(self, cell: int, connect: str | None = None) -> None:
        self.children.spawn(f"agent{cell}", ["agent", "--cell", str(cell), "--vehicle", "seven_cell",
                                             "--connect", connect or self.endpoint])

    def spawn_gateway(self) -> None:
        self.children.spawn("gateway", ["gateway", "--emulate", "--map", str(SERVO_MAP), "--vehicle", "seven_cell", *self.conn()])

    def restart(self, name: str, token: str) -> None:
        self.children.stop([name], 5.0)
        wait_until(lambda: token not in self.ready.alive, 10, f"{name}'s token gone")
        (self.spawn_agent(int(name[5:])) if name.startswith("agent") else self.spawn_gateway())
        self.ready.wait(lambda r: token in r.alive, 60, self.children, f"{name} back")

    def at_door_start(self, plan: dict) -> bool:
        start = {int(c): xy[0] for c, xy in plan["samples"]["cells"].items()}
        for c in CELLS:
            st = self.states.agent(c)
            if st is None or st.pose is None or abs(st.pose[0] - start[c][0]) + abs(st.pose[1] - start[c][1]) > 0.03:
                return False
        return True


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("abort_rig"))
    try:
        yield r
    finally:
        r.stack.close()


@pytest.fixture(scope="module")
def door_file(scenario_plan, tmp_path_factory) -> tuple[Path, dict]:
    plan = scenario_plan("door").plan
    path = tmp_path_factory.mktemp("door") / "door.json"
    write_plan(path, plan)
    return path, plan


def abort_id_of(states: States) -> str:
    ids = {st.abort_id for st in states.agents.values()}
    assert len(ids) == 1, ids
    return next(iter(ids))


def test_an_abort_mid_stream_is_confirmed_by_every_process_every_time(rig, door_file):
    """`atugv abort` 1-2 s into a door stream, TRIES times in a row: exit 0 only once every agent
    and the gateway confirmed it, each of them reports `aborted` with that abort's id and reason,
    and the streamer stops with exit 7 (an operator's abort)."""
    path, plan = door_file
    for i in range(TRIES):
        proc = cli("sim", "--reset", "door", *rig.conn())
        assert proc.returncode == 0, proc.stderr
        wait_until(lambda: rig.at_door_start(plan), 20, "the vehicle back at the door's start")
        stream = subprocess.Popen([sys.executable, "-m", "atugv_cli", "stream", str(path), *rig.conn()], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            try:
                wait_until(lambda proc=stream: proc.poll() is not None or all(
                    (st := rig.states.agent(c)) is not None and st.mode is Mode.TRACKING and st.plan_id == plan["id"]
                    and st.seq > 25 for c in CELLS), 60, "every agent tracking")
            except AssertionError:
                stream.kill()
                raise AssertionError(f"not every agent tracking; the stream said: {stream.communicate()[1][-3000:]}") from None
            assert stream.poll() is None, f"the stream ended early: {stream.communicate()[1][-3000:]}"
            reason = f"hand on the e-stop, try {i}"
            t0 = time.monotonic()
            proc = cli("abort", "--reason", reason, *rig.conn())
            took = time.monotonic() - t0
            assert proc.returncode == 0, proc.stderr
            assert f"atugv abort: confirmed ({reason}): confirmed by 5 of 5" in proc.stderr, proc.stderr
            _, err = stream.communicate(timeout=30)
            assert stream.returncode == 7, err[-2000:]
            assert f"operator_abort: plan {plan['id']}" in err and reason in err, err[-2000:]
        finally:
            if stream.poll() is None:
                stream.kill()
                stream.wait()
        wait_until(lambda: len({st.abort_id for st in rig.states.agents.values()}) == 1, 5, "one abort id everywhere")
        abort_id = abort_id_of(rig.states)
        assert rig.states.all_aborted(abort_id), (rig.states.agents, rig.states.gateway)
        assert all(rig.states.agent(c).abort_reason == reason for c in CELLS)
        assert rig.states.gateway.state is GatewayState.ESTOP
        assert took < 30  # a process start and a confirmation, not the 1 s bound repeated


def test_an_abort_in_force_is_learned_by_an_agent_and_the_gateway_that_restart_and_an_arm_clears_it(rig):
    proc = cli("abort", "--reason", "latched", *rig.conn())
    assert proc.returncode == 0, proc.stderr
    wait_until(lambda: all((st := rig.states.agent(c)) is not None and st.abort_reason == "latched" for c in CELLS), 10,
               "every agent aborted")
    abort_id = abort_id_of(rig.states)
    rig.restart("agent2", keys.alive_agent_key(2))
    wait_until(lambda: (st := rig.states.agent(2)) is not None and st.mode is Mode.ABORTED and st.abort_id == abort_id, 20,
               "the restarted agent 2 obeying the abort in force")
    rig.restart("gateway", keys.ALIVE_GATEWAY)
    wait_until(lambda: (g := rig.states.gateway) is not None and g.state is GatewayState.ESTOP and g.abort_id == abort_id, 30,
               "the restarted gateway holding the abort in force")
    assert "an abort is in force" in rig.children.tail("gateway", 4000)
    # a new arm (here a bare one: no setpoints follow) clears it everywhere
    rig.hub.put(keys.CONTROL_ARM, Arm("0123456789abcdef", time.time() + 60.0).to_bytes())
    wait_until(lambda: all((st := rig.states.agent(c)) is not None and st.mode is not Mode.ABORTED for c in CELLS), 10,
               "the agents armed again")
    wait_until(lambda: (g := rig.states.gateway) is not None and g.state is GatewayState.ARMED and g.abort_id is None, 10,
               "the gateway armed again")
    assert cli("abort", "--reason", "tidy up", *rig.conn()).returncode == 0


def test_an_agent_whose_link_comes_up_after_an_abort_learns_it(rig):
    """Agent 4 restarted behind a link that is down (its only endpoint has no listener): the
    abort is confirmed by the four parties on the rig (agent 4 is not alive there). When its
    link comes up, agent 4 asks the others and obeys the abort in force."""
    bridge = f"tcp/127.0.0.1:{free_port()}"
    rig.children.stop(["agent4"], 5.0)
    wait_until(lambda: keys.alive_agent_key(4) not in rig.ready.alive, 10, "agent 4's token gone")
    rig.spawn_agent(4, connect=bridge)  # no listener there yet: the agent keeps trying
    proc = cli("abort", "--reason", "while agent 4 was away", *rig.conn())
    assert proc.returncode == 0, proc.stderr  # agent 4 is not alive on the rig: 4 of 4 confirm
    assert "confirmed by 4 of 4" in proc.stderr, proc.stderr
    abort_id = next(iter({rig.states.agent(c).abort_id for c in (1, 2, 3)}))
    with open_session(peer_settings(listen=[bridge], connect=[rig.endpoint])):  # the link comes up
        rig.ready.wait(lambda r: keys.alive_agent_key(4) in r.alive, 60, rig.children, "agent 4 on the rig")
        wait_until(lambda: (st := rig.states.agent(4)) is not None and st.mode is Mode.ABORTED and st.abort_id == abort_id,
                   20, "agent 4 obeying the abort it missed")
        rig.children.stop(["agent4"], 5.0)
    rig.spawn_agent(4)
    rig.ready.wait(lambda r: keys.alive_agent_key(4) in r.alive, 60, rig.children, "agent 4 back on the rig")


def test_an_abort_is_confirmed_with_nothing_streaming(rig):
    """Armed but nothing streaming: every party still confirms (an abort holds whatever is armed)."""
    rig.hub.put(keys.CONTROL_ARM, Arm("fedcba9876543210", time.time() + 60.0).to_bytes())
    wait_until(lambda: all((st := rig.states.agent(c)) is not None and st.mode is not Mode.ABORTED for c in CELLS), 10,
               "agents armed")
    proc = cli("abort", "--reason", "idle check", "--confirm-timeout", "2", *rig.conn())
    assert proc.returncode == 0 and "confirmed by 5 of 5" in proc.stderr, proc.stderr
