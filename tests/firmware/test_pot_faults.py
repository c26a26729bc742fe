"""Potentiometer faults of the simulated board, seen through the reference firmware under
MicroPython: a disconnected (open) pot raises POT_FAULT and clears when it is back; a pot stuck
inside its band freezes the measured angle (the protocol's band check cannot flag it: the host
sees the angle stop following the target)."""

from __future__ import annotations

import math

import pytest

from firmware_iface.driver import NodeDriver
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.micropython_emulator import MicroPythonEmulator
from firmware_iface.protocol import StatusFlag
from firmware_iface.serial_port import serial_factory
from firmware_iface.testing import default_calibrations

pytestmark = pytest.mark.timeout(30)
CALS = default_calibrations(2, node=4)


@pytest.fixture
def rig():
    with MicroPythonEmulator(FirmwareNode(4, 2)) as emu, NodeDriver(serial_factory(emu.path), 4, CALS) as drv:
        assert drv.wait_connected(10)
        yield emu, drv


def near(target):
    return lambda r: all(abs(a - t) < math.radians(1) for a, t in zip(r.angles_rad, target, strict=True))


def test_open_pot_raises_pot_fault_until_reconnected(rig) -> None:
    emu, drv = rig
    drv.set_angles([1.2, 1.3])
    assert drv.wait_reading(lambda r: near([1.2, 1.3])(r) and not r.flags & StatusFlag.POT_FAULT, 5)
    emu.set_pot(1, "open")
    assert drv.wait_reading(lambda r: r.flags & StatusFlag.POT_FAULT, 3), drv.latest()
    emu.set_pot(1, "ok")
    drv.heartbeat()
    assert drv.wait_reading(lambda r: not r.flags & StatusFlag.POT_FAULT and near([1.2, 1.3])(r), 3), drv.latest()


def test_stuck_pot_freezes_the_measured_angle_without_a_flag(rig) -> None:
    emu, drv = rig
    drv.set_angles([1.2, 1.3])
    assert drv.wait_reading(near([1.2, 1.3]), 5)
    emu.set_pot(0, "stuck")  # returns once the board applied it
    seq = drv.set_angles([1.8, 1.3])
    assert emu.wait_for(lambda n: n.positions_rad()[0] == pytest.approx(1.8, abs=1e-4), 5)  # commanded moved
    reading = drv.wait_reading(lambda r: r.seq == seq and not r.flags & StatusFlag.MOVING, 3)
    assert reading is not None
    assert abs(reading.angles_rad[0] - 1.2) < math.radians(1)  # the pot still says 1.2 rad
    assert not reading.flags & StatusFlag.POT_FAULT
