"""The operator's walkthrough of docs/runtime.md, steps 1-6, as the doc says, with real processes.

The seven-cell rig: ``atugv serve`` (listening on a free port instead of 7447),
``atugv sim --vehicle seven_cell --scenario door``, ``atugv agent --cell N --vehicle seven_cell``
for N = 1..4 and ``atugv gateway --emulate --vehicle seven_cell``, all connected to it. Then,
each a command line: plan the door, check, goto (it homes the elbows of the fresh gateway:
already there), then stream the door, goto back to its start (the plan from the measured pose
through the door the other way), check. Last a second stream from there with an operator's
abort mid-stream, ``atugv sim --reset door`` and at once a check: the reset's answer means the
vehicle is there. (Until 2026-12-21 the stream and the goto back ran twice; the second stream,
which starts where a goto back ended, is the one step 6 makes, so the repeat only cost 45 s.)

Before issue 20 the goto after a stream failed every time (a payload cell "moved" 1-2 cm in
0.3 s: the motion-capture noise at rest), the first goto half the time (its one-shot
liveliness query missed the gateway: the elbows were not homed) and the reset went
unanswered once in five.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest
from conftest import ROOT, free_port, wait_until

from runtime import keys
from runtime.demo import Children, Readiness
from runtime.wire import AgentState, GatewayStatus, Mode
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.timeout(900)]

DOOR = ROOT / "configs" / "scenarios" / "door.toml"


def cli(*argv: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "atugv_cli", *argv], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


class States:
    """The latest state of every agent and of the gateway, heard on the rig."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.agents: dict[int, AgentState] = {}
        self.gateway: GatewayStatus | None = None
        self._subs = [session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", self._on_agent),
                      session.declare_subscriber(keys.GATEWAY_STATUS, self._on_gateway)]

    def _on_agent(self, sample) -> None:
        st = AgentState.from_bytes(sample.payload.to_bytes())
        with self.lock:
            self.agents[st.cell] = st

    def _on_gateway(self, sample) -> None:
        st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        with self.lock:
            self.gateway = st

    def modes(self) -> dict[int, Mode]:
        with self.lock:
            return {c: st.mode for c, st in self.agents.items()}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Step 1: start the rig (every part a process, as the doc says)."""
    tmp = tmp_path_factory.mktemp("walkthrough")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conn = ["--connect", endpoint]
    children = Children(tmp / "logs")
    try:
        children.spawn("serve", ["serve", "--listen", endpoint, "--archive", str(tmp / "archive.sqlite")])
        children.spawn("sim", ["sim", "--vehicle", "seven_cell", "--scenario", "door", *conn])
        for c in (1, 2, 3, 4):
            children.spawn(f"agent{c}", ["agent", "--cell", str(c), "--vehicle", "seven_cell", *conn])
        children.spawn("gateway", ["gateway", "--emulate", "--vehicle", "seven_cell", *conn])
        with open_session(peer_settings(connect=[endpoint])) as hub:
            ready = Readiness(hub)
            states = States(hub)
            try:
                need = {keys.alive_agent_key(c) for c in (1, 2, 3, 4)} | {keys.ALIVE_GATEWAY, keys.ALIVE_PLANNER}
                # seven processes starting together took more than 2 min at a load average of 80
                ready.wait(lambda r: need <= r.alive, 300, children, "the rig's liveliness tokens")
                wait_until(lambda: "idle: 3 node(s) ready, ESTOP held until arm" in children.tail("gateway", 4000), 30,
                           "the gateway's ready line")
                wait_until(lambda: "atugv serve: ready (2 workers" in children.tail("serve", 4000), 30,
                           "the service's ready line")  # printed just after its liveliness token
                yield {"conn": conn, "tmp": tmp, "children": children, "states": states}
            finally:
                states.close()
                ready.close()
    finally:
        codes = children.stop(None, 15.0)
        print("rig exit codes:", codes)


def run(*argv: str) -> subprocess.CompletedProcess:
    proc = cli(*argv)
    print(f"$ atugv {' '.join(argv)}  -> exit {proc.returncode}\n{proc.stderr[-1500:]}")
    return proc


def test_the_operators_walkthrough_every_time(rig):
    conn, tmp, states = rig["conn"], rig["tmp"], rig["states"]
    plan = tmp / "door.json"
    # step 2: plan
    proc = run("plan", str(DOOR), "-o", str(plan))
    assert proc.returncode == 0, proc.stderr
    # step 3: check
    proc = run("check", str(plan), *conn)
    assert proc.returncode == 0 and "ready: 4 agents ready" in proc.stderr, proc.stderr
    assert proc.stderr.rstrip().endswith(", gateway idle"), proc.stderr  # the state docs/runtime.md step 3 names
    # step 4: home; the fresh gateway holds its elbows at 90 deg: goto homes them, the vehicle
    # is then at the plan's start, and nothing stays armed
    proc = run("goto", str(plan), *conn)
    assert proc.returncode == 0 and "atugv goto: already there (every cell within 0.05 m)" in proc.stderr, proc.stderr
    assert ("plan home-goto disarmed, abort confirmed by 5 of 5" in proc.stderr  # 4 agents, the gateway
            and "atugv goto: already there, elbows homed (disarming plan home-goto)" in proc.stderr), proc.stderr
    proc = run("goto", str(plan), *conn)
    assert proc.returncode == 0 and "already there" in proc.stderr and "disarmed" not in proc.stderr, proc.stderr
    # step 5: run
    proc = run("stream", str(plan), *conn)
    assert proc.returncode == 0 and "completed" in proc.stderr, proc.stderr
    # step 4 from the door's far side: goto back to the plan's start, through the door
    proc = run("goto", str(plan), *conn)
    assert proc.returncode == 0, proc.stderr
    assert "corridor regions [2, 1, 0]" in proc.stderr and "atugv goto: completed: plan" in proc.stderr, proc.stderr
    proc = run("check", str(plan), *conn)
    assert proc.returncode == 0 and "ready: 4 agents ready" in proc.stderr, proc.stderr
    # step 6: an operator's abort mid-stream, then the simulator's reset, and at once a check
    stream = subprocess.Popen([sys.executable, "-m", "atugv_cli", "stream", str(plan), *conn], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        try:
            wait_until(lambda: all(st.mode is Mode.TRACKING and st.seq >= 150 for st in states.agents.values()), 90,
                       "three seconds of tracking")
        except AssertionError as exc:  # say what the stream said (it may have ended without tracking)
            if stream.poll() is None:
                stream.kill()
            _, err = stream.communicate(timeout=30)
            raise AssertionError(f"{exc}; agents {states.modes()}; stream exit {stream.returncode}: {err[-3000:]}") from None
        proc = run("abort", "--reason", "hand on the e-stop", *conn)
        assert proc.returncode == 0, proc.stderr
        assert stream.wait(30) == 7
    finally:
        if stream.poll() is None:
            stream.kill()
            stream.wait()
    wait_until(lambda: set(states.modes().values()) == {Mode.ABORTED}, 10, "every agent aborted")
    proc = run("sim", "--reset", "door", *conn)
    assert proc.returncode == 0 and "measured there after" in proc.stderr, proc.stderr
    proc = run("check", str(plan), *conn)
    assert proc.returncode == 0 and "ready: 4 agents ready" in proc.stderr, proc.stderr
    # the elbows stayed where the abort left them: goto homes them, and the vehicle is there
    proc = run("goto", str(plan), *conn)
    assert proc.returncode == 0 and "already there" in proc.stderr, proc.stderr
