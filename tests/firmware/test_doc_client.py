"""A client written from docs/firmware_protocol.md alone (tests/doc_client.py) against the CPython
model and the MicroPython firmware on the direct loopback line, with the stand-in's default board:
the same verdict on both, check by check, for a calibrated node and for one whose adc band is
the ADC's full scale instead of what its pot reads (issue 25, item 4)."""

from __future__ import annotations

import ast
import math
import os
import statistics
import subprocess
from dataclasses import fields

import pytest
from doc_client import REACHED_DEG, Calibration, DocClient, run_checks

from firmware_iface.board_physics import BoardPhysics
from firmware_iface.emulator import SocketEmulator
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.micropython_emulator import (
    FIRMWARE_DIR,
    HOST_DIR,
    MicroPythonEmulator,
    find_micropython,
    node_config,
)

pytestmark = pytest.mark.timeout(60)
NODE = 4
TARGET_DEG = (100.0, 60.0)


def checks(kind: str, cal: Calibration):
    emu = (SocketEmulator(FirmwareNode(NODE, 2, seed=1)) if kind == "model"
           else MicroPythonEmulator(FirmwareNode(NODE, 2), direct=True, start_timeout_s=20.0)).start()
    client = DocClient(emu.path, NODE)
    try:
        return run_checks(client, cal, TARGET_DEG)
    finally:
        client.close()
        emu.stop()


def stand_in_defaults() -> dict[str, int]:
    """The ``Sim`` defaults of firmware/host/machine.py (its ``v = {...}`` literal)."""
    tree = ast.parse((HOST_DIR / "machine.py").read_text())
    sim = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Sim")
    init = next(n for n in sim.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    assign = next(n for n in init.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Dict))
    return ast.literal_eval(assign.value)


def test_the_models_board_is_the_firmware_stand_ins() -> None:
    sim = stand_in_defaults()
    physics = BoardPhysics()
    for f in fields(BoardPhysics):
        if f.name == "noise_counts":
            assert physics.noise_counts * 10 == sim["noise_x10"]
        else:
            assert getattr(physics, f.name) == sim[f.name], f.name
    assert physics.sim_settings() == ",".join(
        f"{k}={sim[k]}" for k in ("pot_us_lo", "pot_us_hi", "pot_lo", "pot_hi", "noise_x10", "start_us", "speed_us_s"))


def test_the_stand_ins_pot_noise_is_the_models(tmp_path) -> None:
    """The stand-in's pot at rest (limp servo at ``start_us``): zero-mean noise of
    ``noise_counts`` (1 sigma) around the truncated reading, as the model draws it."""
    (tmp_path / "config.py").write_text(node_config(NODE, 2))
    code = "import machine\na = machine.ADC(machine.Pin(0))\nprint(' '.join(str(a.read_u16() >> 4) for _ in range(4000)))"
    env = dict(os.environ, MICROPYPATH=os.pathsep.join((str(tmp_path), str(HOST_DIR), str(FIRMWARE_DIR))),
               ATUGV_SIM="seed=2")
    out = subprocess.run([find_micropython(), "-c", code], capture_output=True, text=True, env=env,
                         timeout=30, check=True)
    counts = [int(v) for v in out.stdout.split()]
    physics = BoardPhysics()
    assert abs(statistics.fmean(counts) - math.floor(physics.pot_counts(physics.start_us))) < 0.2
    assert statistics.pstdev(counts) == pytest.approx(physics.noise_counts, abs=0.15)


@pytest.mark.parametrize("kind", ["model", "micropython-direct"])
def test_a_calibrated_node_passes_every_check(kind) -> None:
    """The document's own calibration (section 7: adc = [200, 3900]) is the pot's band."""
    results = checks(kind, Calibration())
    assert [r.name for r in results if not r.ok] == [], [(r.name, r.detail) for r in results if not r.ok]
    assert len(results) == 11


@pytest.mark.parametrize("kind", ["model", "micropython-direct"])
def test_a_full_scale_adc_band_misses_channel_1_by_3_4_degrees_on_both(kind) -> None:
    cal = Calibration(adc=(0, 4095))
    results = checks(kind, cal)
    failed = [r for r in results if not r.ok]
    assert [r.name for r in failed] == [f"settles (CONFIGURED|TARGET_VALID) within {REACHED_DEG} deg"], \
        [(r.name, r.detail) for r in failed]
    # what section 4 predicts: theta(adc) under the band sent, of what the pot reads (200..3900
    # counts over 500..2500 us) at the pulse of the target
    pot = Calibration()
    predicted = [cal.theta_deg_at(math.floor(pot.adc_at(cal.pulse_us_at(t)))) for t in TARGET_DEG]
    assert predicted[1] - TARGET_DEG[1] == pytest.approx(3.4, abs=0.05)
    measured = failed[0].values
    assert all(abs(m - p) <= REACHED_DEG for m, p in zip(measured, predicted, strict=True)), (measured, predicted)
