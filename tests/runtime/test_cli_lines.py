"""What `atugv agent` and `atugv sim` print (issue 14): a start-up line saying what they do
and where, state lines (the agent's mode changes, the simulator's resets), a last line at
exit. Real processes on a loopback port."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import pytest
from conftest import ROOT, free_port

from planner.formats.tables import PoseTable
from runtime import keys
from runtime.simulator.reset import request_reset
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]


class Lines:
    """A child process whose stderr lines are collected as they come."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], cwd=ROOT, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, text: str, timeout: float = 60.0) -> str:
        with self._cond:
            found = self._cond.wait_for(lambda: next((x for x in self.lines if text in x), None), timeout)
        assert found, f"{text!r} not printed; got {self.lines}"
        return found

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


@pytest.mark.timeout(120)
def test_agent_and_sim_say_what_they_do():
    port = free_port()
    conn = ["--connect", f"tcp/127.0.0.1:{port}"]
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as hub:
        mocap = threading.Event()
        sub = hub.declare_subscriber(keys.mocap_pose_key(1), lambda sample: mocap.set())
        agent = Lines(["agent", "--cell", "1", "--vehicle", "four_cell", *conn])
        sim = Lines(["sim", "--vehicle", "four_cell", *conn])
        try:
            ready = agent.wait_for("atugv agent: cell 1 of four_cell ready")
            assert "profile native" in ready and "atugv/setpoint/cell/1" in ready and "atugv/alive/agent/1" in ready
            agent.wait_for("INFO atugv.agent: cell 1: ")  # its first mode
            ready = sim.wait_for("atugv sim: simulating four_cell ready")
            assert "3 robots" in ready and "motion capture at 100 Hz" in ready
            # the simulator's queryable is declared before its first pose: once a pose came, it is known here
            assert mocap.wait(60), "no motion capture from the simulator"
            request_reset(hub, PoseTable(d=(0.5, 0.0)), timeout=20.0)
            assert "1: (" in sim.wait_for("INFO atugv.sim: reset: every robot at rest at")
        finally:
            codes = agent.stop(), sim.stop()
            sub.undeclare()
    assert codes == (0, 0)
    agent.wait_for("atugv agent: cell 1 stopped", 5.0)
    sim.wait_for("atugv sim: stopped", 5.0)
