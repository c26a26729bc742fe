"""Gateway end to end: real Zenoh sessions on loopback, real pyserial ports on ptys, emulated nodes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_iface.driver import NodeDriver
from firmware_iface.emulator import PtyEmulator
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.protocol import StatusFlag, rad_to_units
from firmware_iface.serial_port import serial_factory
from firmware_iface.servo_map import load_servo_map
from firmware_iface.testing import free_tcp_port
from runtime import keys
from runtime.gateway.core import GatewayConfig
from runtime.gateway.serve import serve_gateway
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.timeout(40), pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
MAP = ROOT / "configs" / "servo_map.toml"
ONE_DEG = math.radians(1.0)
PERIOD = 0.02


class Probe:
    """The test's side of Zenoh: publishes control messages, records what the gateway says."""

    def __init__(self, session) -> None:
        self.session = session
        self.cond = threading.Condition()
        self.statuses: list[dict] = []
        self.elbows: dict | None = None
        self.alive = False
        self.subs = [
            session.declare_subscriber(keys.GATEWAY_STATUS, self._status),
            session.declare_subscriber(keys.ELBOW_STATE, self._elbows),
            session.liveliness().declare_subscriber(keys.ALIVE_GATEWAY, self._alive, history=True),
        ]
        self.setpoints = session.declare_publisher(keys.ELBOW_SETPOINTS)
        self.seq = 0

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.setpoints.undeclare()

    def _status(self, sample) -> None:
        with self.cond:
            self.statuses.append(json.loads(sample.payload.to_bytes()))
            self.cond.notify_all()

    def _elbows(self, sample) -> None:
        with self.cond:
            self.elbows = json.loads(sample.payload.to_bytes())
            self.cond.notify_all()

    def _alive(self, sample) -> None:
        import zenoh

        with self.cond:
            self.alive = sample.kind == zenoh.SampleKind.PUT
            self.cond.notify_all()

    def wait(self, predicate, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)

    def wait_state(self, state: str, timeout: float = 10.0, since: int = 0) -> dict:
        ok = self.wait(lambda: any(s["state"] == state for s in self.statuses[since:]), timeout)
        assert ok, f"no status {state!r}; got {self.statuses[since:][-5:]}"
        return next(s for s in self.statuses[since:] if s["state"] == state)

    def mark(self) -> int:
        with self.cond:
            return len(self.statuses)

    def arm(self, plan: str) -> None:
        self.session.put(keys.CONTROL_ARM, json.dumps({"plan_id": plan, "t_start": time.time()}))

    def abort(self, reason: str) -> None:
        self.session.put(keys.CONTROL_ABORT, json.dumps({"reason": reason}))

    def send(self, plan: str, angles: dict, t_exec: float | None = None) -> int:
        self.seq += 1
        t = time.time() + PERIOD if t_exec is None else t_exec
        self.setpoints.put(json.dumps({"plan_id": plan, "seq": self.seq, "t_exec": t, "angles": angles}))
        return self.seq

    def stream_until(self, plan: str, angles: dict, predicate, timeout: float) -> bool:
        """Publish ``angles`` at the stream rate until ``predicate()`` holds."""
        pace = threading.Event()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.send(plan, angles)
            if predicate():
                return True
            pace.wait(PERIOD)
        return predicate()

    def measured_close_to(self, angles: dict):
        def check() -> bool:
            with self.cond:
                e = self.elbows
            return e is not None and e["ok"] and all(
                link in e["angles"] and abs(e["angles"][link] - a) < ONE_DEG for link, a in angles.items())
        return check


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_tcp_port()}"


class Rig:
    """Emulated nodes + drivers + an in-process gateway on its own Zenoh session + a probe."""

    def __init__(self, tmp: Path, endpoint: str, vehicle: str = "four_cell", corrupt: float = 0.0) -> None:
        self.map = load_servo_map(MAP, vehicle)
        self.emus = {
            n: PtyEmulator(str(tmp / f"ttyELBOW{n}"), FirmwareNode(n, len(self.map.channels(n)), seed=n),
                           corrupt=corrupt, seed=100 + n).start()
            for n in self.map.nodes
        }
        self.drivers = {n: NodeDriver(serial_factory(e.path), n, self.map.calibrations(n), retries=5).start()
                        for n, e in self.emus.items()}
        self.stop = threading.Event()
        self.gateway = None
        self._gw_cm = open_session(peer_settings(listen=[endpoint]))
        gw_session = self._gw_cm.__enter__()
        self._probe_cm = open_session(peer_settings(connect=[endpoint]))
        self.probe = Probe(self._probe_cm.__enter__())
        ready = threading.Event()

        def on_ready(gw) -> None:
            self.gateway = gw
            ready.set()

        self.thread = threading.Thread(
            target=serve_gateway, args=(gw_session, self.map, self.drivers, self.stop),
            kwargs=dict(config=GatewayConfig(), on_ready=on_ready), daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)
        self.probe.close()
        self._probe_cm.__exit__(None, None, None)
        self._gw_cm.__exit__(None, None, None)
        for d in self.drivers.values():
            d.close()
        for e in self.emus.values():
            e.stop()

    def applied(self, node: int) -> list:
        return self.emus[node].call(lambda n: list(n.applied))


@pytest.fixture
def rig(tmp_path, endpoint, request):
    r = Rig(tmp_path, endpoint, getattr(request, "param", "four_cell"))
    yield r
    r.close()


def units(angles: dict, links: list[str]) -> tuple[int, ...]:
    return tuple(rad_to_units(angles[l]) for l in links)


@pytest.mark.parametrize("rig", ["four_cell", "seven_cell"], indirect=True)
def test_setpoints_are_reached_within_one_degree_and_reported(rig) -> None:
    probe = rig.probe
    probe.wait_state("idle")
    assert probe.wait(lambda: probe.alive, 10), "no liveliness token"
    probe.arm("p1")
    probe.wait_state("armed")
    links = [a.link for a in rig.map.links]
    target = {link: 1.35 + 0.05 * k for k, link in enumerate(links)}
    assert probe.stream_until("p1", target, probe.measured_close_to(target), 10), probe.elbows
    probe.wait_state("running")
    for node in rig.map.nodes:
        node_links = [a.link for a in rig.map.channels(node)]
        assert rig.applied(node)[-1].targets == units(target, node_links)
        # Measured within 1 deg may still be slewing: the true position settles on the target.
        assert rig.emus[node].wait_for(lambda n: not n.flags & StatusFlag.MOVING, 5)
        positions = rig.emus[node].call(lambda n: n.positions_rad())
        assert positions == pytest.approx([target[l] for l in node_links], abs=2e-4)


def test_stale_setpoints_hold_position_and_heartbeats_keep_the_watchdog_quiet(rig) -> None:
    probe = rig.probe
    probe.wait_state("idle")
    probe.arm("p1")
    target = {"4-1": 1.4, "4-2": 1.7}
    assert probe.stream_until("p1", target, probe.measured_close_to(target), 10)
    mark = probe.mark()
    status = probe.wait_state("hold", 5, since=mark)
    assert "stale" in status["message"]
    emu = rig.emus[4]
    # Held, and still fed: no watchdog trip in the next 0.8 s (longer than the 0.5 s watchdog).
    assert not emu.wait_for(lambda n: n.watchdog_trips > 0, 0.8)
    assert emu.call(lambda n: n.targets_rad()) == pytest.approx((1.4, 1.7))
    # Fresh setpoints of the armed plan resume.
    again = {"4-1": 1.5, "4-2": 1.6}
    assert probe.stream_until("p1", again, probe.measured_close_to(again), 10)


def test_abort_estops_the_node_and_only_a_new_arm_resumes(rig) -> None:
    probe = rig.probe
    probe.wait_state("idle")
    probe.arm("p1")
    target = {"4-1": 1.4, "4-2": 1.7}
    assert probe.stream_until("p1", target, probe.measured_close_to(target), 10)
    mark = probe.mark()
    probe.abort("operator pressed stop")
    assert probe.wait_state("estop", since=mark)["message"] == "abort: operator pressed stop"
    emu = rig.emus[4]
    assert emu.wait_for(lambda n: n.flags & StatusFlag.ESTOP, 5)
    count = len(rig.applied(4))
    for _ in range(10):
        probe.send("p1", {"4-1": 1.2, "4-2": 1.2})
    probe.send("p1", {"4-1": 1.2, "4-2": 1.2})
    # The gateway's status stays estop and the node applied nothing more.
    assert not probe.wait(lambda: probe.statuses[-1]["state"] != "estop", 0.3)
    assert len(rig.applied(4)) == count
    mark = probe.mark()
    probe.arm("p2")
    probe.wait_state("armed", since=mark)
    assert emu.wait_for(lambda n: not n.flags & StatusFlag.ESTOP, 5)
    again = {"4-1": 1.5, "4-2": 1.6}
    assert probe.stream_until("p2", again, probe.measured_close_to(again), 10)


def test_late_setpoints_are_dropped_and_early_ones_applied_at_t_exec(rig) -> None:
    probe = rig.probe
    probe.wait_state("idle")
    probe.arm("p1")
    probe.wait_state("armed")
    late = probe.send("p1", {"4-1": 1.1, "4-2": 1.1}, t_exec=time.time() - 0.5)
    t_exec = time.time() + 0.3
    early = probe.send("p1", {"4-1": 1.3, "4-2": 1.3}, t_exec=t_exec)
    emu = rig.emus[4]
    assert emu.wait_for(lambda n: len(n.applied) > 0, 5)
    applied_wall = time.time()
    assert applied_wall >= t_exec - 0.005  # not before it was due (5 ms for clock reads)
    assert [a.targets for a in rig.applied(4)] == [(13000, 13000)]
    assert rig.gateway.counters().dropped_late == 1
    assert (late, early) == (1, 2)


def test_node_that_stops_answering_faults_the_gateway_until_it_is_back(rig) -> None:
    probe = rig.probe
    probe.wait_state("idle")
    probe.arm("p1")
    target = {"4-1": 1.4, "4-2": 1.7}
    assert probe.stream_until("p1", target, probe.measured_close_to(target), 10)
    mark = probe.mark()
    rig.emus[4].close_line()
    status = probe.wait_state("fault", 5, since=mark)
    assert "node 4" in status["message"]
    assert probe.wait(lambda: probe.elbows is not None and probe.elbows["ok"] is False, 5)
    mark = probe.mark()
    rig.emus[4].reopen_line()
    assert "re-arm" in probe.wait_state("estop", 10, since=mark)["message"]
    probe.arm("p2")
    again = {"4-1": 1.5, "4-2": 1.6}
    assert probe.stream_until("p2", again, probe.measured_close_to(again), 10)


def test_corrupted_line_never_applies_a_wrong_angle_through_the_gateway(tmp_path, endpoint) -> None:
    rig = Rig(tmp_path, endpoint, "four_cell", corrupt=0.01)
    try:
        probe = rig.probe
        probe.wait_state("idle")
        probe.arm("p1")
        probe.wait_state("armed")
        published = set()
        pace = threading.Event()
        for k in range(150):
            angles = {"4-1": 1.2 + 0.002 * k, "4-2": 1.9 - 0.002 * k}
            probe.send("p1", angles)
            published.add(units(angles, ["4-1", "4-2"]))
            pace.wait(PERIOD)
        final = {"4-1": 1.5, "4-2": 1.6}
        published.add(units(final, ["4-1", "4-2"]))
        assert probe.stream_until("p1", final, probe.measured_close_to(final), 10)
        applied = rig.applied(4)
        assert applied and all(a.targets in published for a in applied)
        assert len({a.targets for a in applied}) > 50  # the link kept working through the noise
        assert rig.emus[4].line_stats().corrupted > 0
        assert rig.drivers[4].stats().frame_errors > 0
    finally:
        rig.close()


def test_killed_gateway_process_trips_the_node_watchdog(tmp_path, endpoint) -> None:
    link = str(tmp_path / "ttyELBOW4")
    emu = PtyEmulator(link, FirmwareNode(4, 2, seed=4)).start()
    proc = subprocess.Popen(
        [sys.executable, "-m", "atugv_cli", "gateway", "--serial-port", link, "--map", str(MAP),
         "--listen", endpoint], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        with open_session(peer_settings(connect=[endpoint])) as session:
            probe = Probe(session)
            try:
                probe.wait_state("idle", 20)
                assert probe.wait(lambda: probe.alive, 10)
                probe.arm("p1")
                target = {"4-1": 1.45, "4-2": 1.65}
                assert probe.stream_until("p1", target, probe.measured_close_to(target), 10)
                assert emu.call(lambda n: n.watchdog_trips) == 0
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
                assert emu.wait_for(lambda n: n.flags & StatusFlag.WATCHDOG, 3)
                assert emu.call(lambda n: n.watchdog_trips) == 1
                assert emu.call(lambda n: n.targets_rad() == n.positions_rad())  # holding
                assert probe.wait(lambda: not probe.alive, 10), "liveliness token outlived the process"
            finally:
                probe.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stderr.close()
        emu.stop()


def test_gateway_process_drives_the_micropython_firmware(endpoint) -> None:
    """``atugv gateway --emulate micropython``: setpoints reach the reference firmware under the
    real interpreter and its simulated pots report them; SIGTERM leaves no firmware process."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "atugv_cli", "gateway", "--emulate", "micropython", "--map", str(MAP),
         "--listen", endpoint], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        assert "micropython pid" in first, first
        fw_pid = int(first.rsplit("pid ", 1)[1].rstrip(")\n"))
        with open_session(peer_settings(connect=[endpoint])) as session:
            probe = Probe(session)
            try:
                probe.wait_state("idle", 20)
                probe.arm("p1")
                target = {"4-1": 1.45, "4-2": 1.65}
                assert probe.stream_until("p1", target, probe.measured_close_to(target), 10), probe.elbows
                probe.wait_state("running")
            finally:
                probe.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        with pytest.raises(ProcessLookupError):
            os.kill(fw_pid, 0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stderr.close()


def test_gateway_micropython_refuses_a_pty_line() -> None:
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "gateway", "--emulate", "micropython",
                           "--emulate-line", "pty"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].endswith("--emulate-line pty: --emulate micropython runs on 'tcp' only")
    assert "Traceback" not in proc.stderr


def test_killed_gateway_leaves_no_micropython_process(endpoint) -> None:
    """SIGKILL of the gateway: its firmware processes notice (their stderr pipe breaks) and exit."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "atugv_cli", "gateway", "--emulate", "micropython", "--map", str(MAP),
         "--listen", endpoint], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        fw_pid = int(first.rsplit("pid ", 1)[1].rstrip(")\n"))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                os.kill(fw_pid, 0)
            except ProcessLookupError:
                break
            threading.Event().wait(0.05)
        else:
            os.kill(fw_pid, signal.SIGKILL)
            raise AssertionError("the firmware process outlived its gateway by 5 s")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stderr.close()
