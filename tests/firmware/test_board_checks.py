"""Checks the ESP32-C3 would impose on the reference firmware (firmware/esp32c3), run here:
every file compiles with the real MicroPython compiler for RISC-V (``mpy-cross -march=rv32imc``);
the control tick, a SET_ANGLES and a STATE allocate nothing (``gc.mem_alloc`` with gc off);
a short soak at 50 Hz SET_ANGLES under ``-X heapsize=160K`` keeps ``gc.mem_free`` bounded.
(The 10-minute soak is ``bench/firmware_bench.py --soak-s 600``; its result is in bench/RESULTS.md.)"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import pytest

from firmware_iface.driver import NodeDriver
from firmware_iface.errors import LinkDown
from firmware_iface.micropython_emulator import (
    FIRMWARE_DIR,
    HOST_DIR,
    MicroPythonEmulator,
    find_micropython,
    node_config,
)
from firmware_iface.serial_port import serial_factory
from firmware_iface.testing import default_calibrations

pytestmark = pytest.mark.timeout(90)
FILES = sorted(p.name for p in FIRMWARE_DIR.glob("*.py"))


def test_the_firmware_has_its_files() -> None:
    assert {"boot.py", "main.py", "config.py", "app.py", "node.py", "channel.py", "framing.py", "wire.py",
            "hw.py"} <= set(FILES)


@pytest.mark.parametrize("name", FILES)
def test_compiles_for_the_esp32c3_with_mpy_cross(name, tmp_path) -> None:
    exe = shutil.which("mpy-cross", path=os.pathsep.join((str(Path(find_micropython()).parent), os.environ["PATH"])))
    assert exe, "mpy-cross not installed (a dev dependency)"
    out = tmp_path / (name[:-3] + ".mpy")
    proc = subprocess.run([exe, "-march=rv32imc", "-o", str(out), str(FIRMWARE_DIR / name)],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0 and out.read_bytes()[:1] == b"M"


def run_tick_probe(tmp_path: Path, reps: int = 2000) -> dict:
    cfg = tmp_path / "config"
    cfg.mkdir()
    (cfg / "config.py").write_text(node_config(4, 2))
    env = dict(os.environ, MICROPYPATH=os.pathsep.join((str(cfg), str(HOST_DIR), str(FIRMWARE_DIR))))
    proc = subprocess.run([find_micropython(), "-X", "heapsize=160K", str(HOST_DIR / "tick_probe.py"), str(reps)],
                          capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_tick_set_angles_and_state_allocate_nothing(tmp_path) -> None:
    r = run_tick_probe(tmp_path)
    assert r["tick_alloc_bytes"] == 0, r
    assert r["set_angles_alloc_bytes"] == 0, r
    assert r["state_alloc_bytes"] == 0, r
    assert r["decode_frames_s"] > 500, r  # far above the 50 Hz a node needs, even on a loaded host


@pytest.mark.slow
def test_short_soak_at_50_hz_keeps_the_heap_bounded() -> None:
    """20 s of SET_ANGLES at 50 Hz under a 160 KB heap: no error, every command ACKed (within
    the driver's retries), heap free never below 10 KB and not trending down."""
    cals = default_calibrations(2, node=4)
    with MicroPythonEmulator(type("N", (), {"node_id": 4, "channel_count": 2})(), observe=False) as emu, \
            NodeDriver(serial_factory(emu.path), 4, cals, retries=5) as drv:
        assert drv.wait_connected(10)
        pace = threading.Event()
        failures = 0
        for k in range(1000):  # 20 s at 50 Hz
            try:
                drv.set_angles((1.0 + 0.5 * (k % 50) / 50, 2.0 - 0.5 * (k % 50) / 50))
            except LinkDown:
                failures += 1
            pace.wait(0.02)
        assert emu.error is None, emu.stderr_tail()
        free = emu.call(lambda n: list(n.heap_free))
        live = emu.call(lambda n: list(n.heap_live_free))
    assert failures <= 2, failures
    assert len(live) >= 15, live
    assert min(free) > 10_000, free  # garbage included, the heap never ran low
    half = len(live) // 2
    assert min(live[half:]) >= min(live[:half]) - 1024, live  # live data does not grow: no leak
