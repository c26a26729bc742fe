"""The installed package works outside the checkout: its configurations are package data."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from conftest import ROOT

pytestmark = [pytest.mark.slow]


@pytest.mark.timeout(600)
def test_installed_wheel_plans_a_shipped_scenario_by_name(tmp_path):
    """``pip wheel .``, unpacked into a folder outside the checkout; run with ``python -S``
    (no site hooks, so the checkout's editable install is invisible) and the dependencies'
    site-packages on the path: ``atugv plan door`` finds the scenario and its vehicle."""
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(ROOT)],
                           capture_output=True, text=True, timeout=550)
    assert built.returncode == 0, built.stderr[-2000:]
    # issue 25: the build warned ~250 lines that each data folder is "absent from the packages configuration"
    backend = [line for line in built.stderr.splitlines() if "Warning" in line and not line.startswith("WARNING: Location")]
    assert backend == [], built.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("atugv-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(site)
        names = set(zf.namelist())
    tracked = subprocess.run(["git", "ls-files", "configs", "firmware"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    if tracked:  # every shipped data file is in the wheel
        wanted = {f.replace("configs/", "atugv_configs/", 1).replace("firmware/", "atugv_firmware/", 1)
                  for f in tracked if not f.endswith(".gitignore")}
        assert wanted - names == set()
    assert (site / "atugv_configs" / "vehicles" / "seven_cell.toml").is_file()
    assert (site / "atugv_firmware" / "esp32c3" / "node.py").is_file()  # --emulate micropython
    assert (site / "atugv_firmware" / "host" / "machine.py").is_file()
    env = {"PYTHONPATH": f"{site}:{sysconfig.get_paths()['purelib']}", "PATH": "/usr/bin:/bin"}
    where = subprocess.run([sys.executable, "-S", "-c", "import planner.configs as c; print(c.__file__); print(c.config_dir())"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    module, configs = where.stdout.split()
    assert Path(module).is_relative_to(site) and Path(configs) == site / "atugv_configs"
    out = tmp_path / "door.json"
    run = subprocess.run([sys.executable, "-S", "-m", "atugv_cli", "plan", "door", "-o", str(out)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.startswith("status      optimal") and out.is_file()
