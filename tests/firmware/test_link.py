"""Driver against the emulated node through a real pyserial port: the CPython model on a
pseudo-terminal and on the loopback TCP line pyserial opens as ``socket://``, and (the same
tests) the reference firmware itself under the real MicroPython interpreter on a loopback TCP
line (``MicroPythonEmulator``)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading

import pytest

from firmware_iface.driver import LinkState, NodeDriver
from firmware_iface.emulator import PtyEmulator, SocketEmulator
from firmware_iface.errors import AngleOutOfRange, LinkDown, NodeRejected
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.micropython_emulator import MicroPythonEmulator
from firmware_iface.protocol import ErrorCode, StatusFlag
from firmware_iface.serial_port import serial_factory
from firmware_iface.testing import default_calibrations

pytestmark = pytest.mark.timeout(30)
ONE_DEG = math.radians(1.0)
CALS = default_calibrations(2, node=4)


@pytest.fixture
def link(tmp_path):
    return str(tmp_path / "ttyELBOW4")


def make_emulator(line: str, link: str, node: FirmwareNode, **kwargs) -> PtyEmulator | MicroPythonEmulator:
    if line == "micropython":
        return MicroPythonEmulator(node, **kwargs)
    return PtyEmulator(link, node, **kwargs) if line == "pty" else SocketEmulator(node, **kwargs)


@pytest.fixture(params=["pty", "tcp", "micropython"])
def line(request):
    return request.param


@pytest.fixture
def emulator(line, link):
    emu = make_emulator(line, link, FirmwareNode(4, 2, seed=1)).start()
    yield emu
    emu.stop()


@pytest.fixture
def driver(emulator):
    drv = NodeDriver(serial_factory(emulator.path), 4, CALS).start()
    assert drv.wait_connected(5)
    yield drv
    drv.close()


def reached(target):
    return lambda r: all(abs(a - t) < ONE_DEG for a, t in zip(r.angles_rad, target, strict=True))


def test_commanded_angles_are_reached_within_one_degree(driver, emulator) -> None:
    for target in ([0.8, 2.5], [2.9, 0.4], [1.2, 1.3]):
        seq = driver.set_angles(target)
        reading = driver.wait_reading(
            lambda r, seq=seq, target=target: r.seq == seq and not r.flags & StatusFlag.MOVING and reached(target)(r), 5)
        assert reading is not None, driver.latest()
        assert reading.flags & StatusFlag.CONFIGURED
        assert emulator.call(lambda n: n.positions_rad()) == pytest.approx(target, abs=2e-4)


def test_host_refuses_out_of_range_targets_and_sends_nothing(driver, emulator) -> None:
    driver.set_angles([1.0, 1.0])
    with pytest.raises(AngleOutOfRange, match="node 4 channel 1"):
        driver.set_angles([1.0, math.radians(175)])
    assert emulator.call(lambda n: [a.targets for a in n.applied]) == [(10000, 10000)]


def test_estop_is_acknowledged_and_refuses_targets_until_released(driver, emulator) -> None:
    driver.set_angles([1.0, 1.0])
    driver.estop(True)
    assert emulator.wait_for(lambda n: n.flags & StatusFlag.ESTOP, 2)
    with pytest.raises(NodeRejected) as err:
        driver.set_angles([1.1, 1.1])
    assert err.value.code == ErrorCode.ESTOPPED
    driver.estop(False)
    driver.set_angles([1.1, 1.1])
    assert driver.wait_reading(reached([1.1, 1.1]), 5)


def test_one_percent_corruption_never_applies_a_wrong_angle_and_the_link_keeps_working(line, link) -> None:
    node = FirmwareNode(4, 2, seed=3)
    with make_emulator(line, link, node, corrupt=0.01, seed=11) as emu, \
            NodeDriver(serial_factory(emu.path), 4, CALS, retries=5) as drv:
        assert drv.wait_connected(5)
        sent: dict[int, tuple[int, int]] = {}
        failures = 0
        for k in range(300):
            target = (0.5 + 0.007 * k, 2.8 - 0.006 * k)
            try:
                seq = drv.set_angles(target)
            except LinkDown:
                failures += 1
                continue
            sent[seq] = tuple(round(a / 1e-4) for a in target)
        final = target
        seq = drv.set_angles(final)
        sent[seq] = tuple(round(a / 1e-4) for a in final)
        assert drv.wait_reading(lambda r: r.seq == seq and reached(final)(r), 10) is not None
        applied = emu.call(lambda n: list(n.applied))
        line_stats = emu.line_stats()
        stats = drv.stats()
    # Every frame the node applied is exactly one the host sent with that seq.
    wrong = [a for a in applied if sent.get(a.seq) != a.targets]
    assert wrong == []
    # Every command the host saw ACKed was applied.
    assert set(sent) <= {a.seq for a in applied}
    assert failures <= 3, failures
    # The corruption really happened and was caught on both ends.
    assert line_stats.corrupted > 0.005 * (line_stats.bytes_in + line_stats.bytes_out)
    assert stats.frame_errors > 0 and emu.call(lambda n: n.naks_sent) > 0 and stats.resends > 0


def test_driver_reconnects_when_the_port_disappears_and_comes_back(driver, emulator) -> None:
    driver.set_angles([1.0, 1.0])
    emulator.close_line()
    if emulator.path.startswith("socket://"):
        assert not emulator.line_open  # the listener is closed: the next open is refused
    else:
        assert not os.path.exists(emulator.path)
    disconnected = threading.Event()
    with driver._cond:  # noqa: SLF001 - wait on the driver's own condition
        driver._cond.wait_for(lambda: driver.link_state is LinkState.DISCONNECTED, 5)
    disconnected.set()
    with pytest.raises(LinkDown):
        driver.set_angles([1.2, 1.2])
    # The node comes back power-cycled: unconfigured, so only a fresh handshake makes it work.
    emulator.reopen_line(FirmwareNode(4, 2, seed=2))
    assert driver.wait_connected(5, generation=2)
    seq = driver.set_angles([1.3, 1.4])
    assert driver.wait_reading(lambda r: r.seq == seq and reached([1.3, 1.4])(r), 5)
    assert emulator.call(lambda n: n.flags & StatusFlag.CONFIGURED)
    assert driver.stats().connects == 2


def test_watchdog_trips_half_a_second_after_the_host_goes_silent(driver, emulator) -> None:
    driver.set_angles([1.0, 1.0])
    stop = threading.Event()
    for _ in range(8):  # heartbeats at 10 Hz keep it quiet
        driver.heartbeat()
        stop.wait(0.1)
    assert emulator.call(lambda n: n.watchdog_trips) == 0
    assert emulator.call(lambda n: not n.flags & StatusFlag.WATCHDOG)
    silent_from = emulator.call(lambda n: n._last_contact)  # noqa: SLF001
    assert emulator.wait_for(lambda n: n.flags & StatusFlag.WATCHDOG, 3)
    tripped_at = emulator.call(lambda n: n._last_tick)  # noqa: SLF001
    assert 0.5 <= tripped_at - silent_from < 0.6
    reading = driver.wait_reading(lambda r: r.flags & StatusFlag.WATCHDOG, 2)
    assert reading is not None


def test_emulator_runs_as_a_separate_process(link) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "firmware_iface.emulator", "--link", link,
                             "--node", "4", "--seed", "5"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == f"ready {link}"
        with NodeDriver(serial_factory(link), 4, CALS) as drv:
            assert drv.wait_connected(5)
            seq = drv.set_angles([2.0, 0.9])
            assert drv.wait_reading(lambda r: r.seq == seq and reached([2.0, 0.9])(r), 5)
    finally:
        proc.terminate()
        assert proc.wait(timeout=5) == 0


def test_port_is_opened_with_dtr_and_rts_low_before_open(monkeypatch) -> None:
    import serial

    events: list[tuple[str, object]] = []

    class Recorder(serial.Serial):
        def __setattr__(self, name, value):
            if name in ("port", "baudrate", "dtr", "rts", "timeout"):
                events.append((name, value))
            super().__setattr__(name, value)

        def open(self):
            events.append(("open", None))

    monkeypatch.setattr(serial, "Serial", Recorder)
    serial_factory("/dev/ttyACM0", 115200)()
    names = [e[0] for e in events]
    assert ("dtr", False) in events and ("rts", False) in events
    assert names.index("dtr") < names.index("open") and names.index("rts") < names.index("open")
    assert ("port", "/dev/ttyACM0") in events and names[-1] == "open"
