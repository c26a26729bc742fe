"""End to end: ``atugv demo`` in the simulator (service, simulator, agents, emulated gateway as
processes), then the run's files checked independently; and Ctrl-C during a run.

Scenario: paper_simulation planned with method linear (fast). The door scenario needs the OCP
(its linear plan is not corridor-feasible) and takes minutes; it runs only with
``ATUGV_DOOR_E2E=1`` in the environment."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port
from mcap.reader import make_reader
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from runtime import keys
from runtime.observe.runlog import read_runlog

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def demo_cmd(out: Path, scenario: str = "paper_simulation", method: str = "linear",
             emulate: str = "model") -> list[str]:
    return [sys.executable, "-m", "atugv_cli", "demo", scenario, "--method", method, "-o", str(out),
            "--emulate", emulate, "--listen", f"tcp/127.0.0.1:{free_port()}"]


SCENARIOS = [
    pytest.param(("paper_simulation", "linear", 150, False, "model"), id="paper_simulation-linear"),
    pytest.param(("door", "ocp", 600, False, "model"), id="door-ocp"),  # the README's main job, end to end
    # the same with both cores kept busy while it streams (what a planner solving beside the streamer does), its
    # gateway driving the reference firmware itself (firmware/esp32c3 under the micropython
    # interpreter, one process per node: what a loaded machine can starve)
    pytest.param(("door", "ocp", 600, True, "micropython"), id="door-ocp-busy-micropython"),
]


@contextlib.contextmanager
def busy_cores(n: int = 2):
    """``n`` processes spinning at normal priority for as long as the block runs."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait()


def assert_reaped(summary):
    assert summary["children"], "no children recorded"
    for info in summary["children"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(info["pid"], 0)


def run_busy_while_streaming(cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
    """``cmd`` (an ``atugv demo``) with both cores kept busy from the moment it starts streaming
    (its "streaming plan" line) to its end: the load beside the streamer, not beside the plan's
    solve (a solve at the service's nice 10 beside two busy loops took 55 s: a minute of the
    suite's time that tested nothing more)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    out: list[str] = []
    streaming = threading.Event()

    def read_err() -> None:
        for line in proc.stderr:
            err.append(line)
            if "atugv demo: streaming plan" in line:
                streaming.set()
        streaming.set()  # ended without streaming: the test reads why

    readers = [threading.Thread(target=read_err, daemon=True),
               threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)]
    for r in readers:
        r.start()
    try:
        assert streaming.wait(timeout), "the demo never started streaming"
        with busy_cores(2) as spinners:
            proc.wait(timeout)
            assert all(p.poll() is None for p in spinners), "a busy loop ended before the demo did"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for r in readers:
        r.join(30)
    return subprocess.CompletedProcess(cmd, proc.returncode, "".join(out), "".join(err))


@pytest.fixture(scope="module", params=SCENARIOS)
def run(request, tmp_path_factory):
    scenario, method, timeout, busy, emulate = request.param
    out = tmp_path_factory.mktemp("demo") / scenario
    cmd = demo_cmd(out, scenario, method, emulate)
    if busy:
        return run_busy_while_streaming(cmd, timeout), out
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout), out


@pytest.mark.timeout(620)
def test_demo_completes_and_tracks_within_5_cm(run):
    proc, out = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    plan = json.loads((out / "plan.json").read_text())
    ticks = len(plan["samples"]["t"])
    assert summary["outcome"] == "completed"
    # every tick published, or skipped (never sent late) when the streamer ran late: on a loaded
    # 2-core machine an occasional tick is skipped by design
    assert summary["published"] + summary["skipped"] == ticks and summary["skipped"] <= 0.02 * ticks
    assert summary["plan_id"] == plan["id"] and summary["duration_s"] == plan["duration"]
    powered = [c["id"] for c in plan["vehicle"]["cells"] if c["powered"]]
    errs = summary["tracking_errors"]
    assert set(errs) == {str(c["id"]) for c in plan["vehicle"]["cells"]}
    for c in powered:
        e = errs[str(c)]
        assert e["samples"] > 0.9 * plan["duration"] * 100  # mocap at 100 Hz over the plan
        assert e["max_m"] <= 0.05, (c, e)
    assert summary["max_powered_error_m"] <= 0.05
    for c, a in summary["agents"].items():
        assert a["dropped"] <= 0.02 * ticks, (c, a)  # late setpoints are dropped, by design
        assert a["last_mode"] == "done", (c, a)  # a completed plan is not a deadman fault
    assert summary["gateway_last_state"] == "done", summary["gateway_last_state"]  # not "hold: setpoints stale"
    # the printed table has one row per cell
    assert sum(1 for line in proc.stdout.splitlines() if line.strip()[:1].isdigit()) == len(errs)
    # every child was stopped cleanly and reaped
    assert all(info["exit_code"] == 0 for info in summary["children"].values()), summary["children"]
    assert_reaped(summary)


@pytest.mark.timeout(620)
def test_actual_trajectory_has_no_overlap_and_no_wall_contact(run):
    """Independent of the demo's own numbers: mocap frames from the MCAP log, shapely disks. No
    overlap and no wall contact in any frame from the start on (the shutdown included); the
    demo's own separation is that of its window [t_start, t_end] (before it stops the rig)."""
    proc, out = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    plan = json.loads((out / "plan.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    r = plan["vehicle"]["cell_radius"]
    ids = [c["id"] for c in plan["vehicle"]["cells"]]
    msgs = read_runlog(out / "run.mcap")
    frames: dict[float, dict[int, tuple]] = {}
    for c in ids:
        for _, m in msgs[keys.mocap_pose_key(c)]:
            if m["t"] >= summary["t_start"]:
                frames.setdefault(m["t"], {})[c] = tuple(m["p"])
    full = [f for f in frames.values() if len(f) == len(ids)]
    assert len(full) > plan["duration"] * 90
    pts = np.array([[f[c] for c in ids] for f in full])
    d = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1) + np.eye(len(ids)) * 1e9
    assert d.min() > 2 * r, f"cells overlap: min centre distance {d.min():.4f} m <= {2 * r} m"
    times = np.array([t for t, f in frames.items() if len(f) == len(ids)])
    window = times <= summary["t_end"]
    assert int(window.sum()) == summary["mocap_frames"]
    assert d[window].min() == pytest.approx(summary["min_pair_distance_m"], abs=1e-9)
    union = unary_union([Polygon(reg["vertices"]) for reg in plan["corridor"]])
    for f in full[::10]:
        for c, p in f.items():
            assert union.contains(Point(p).buffer(r)), f"cell {c} at {p} touches a wall"


@pytest.mark.timeout(620)
def test_run_log_and_plot_files(run):
    proc, out = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        topics = {ch.topic: ch for ch in summ.channels.values()}
        for key in (keys.cell_setpoint_key(1), keys.mocap_pose_key(5), keys.sim_command_key(4), keys.ELBOW_SETPOINTS,
                    keys.ELBOW_STATE, keys.agent_state_key(2), keys.CONTROL_ARM):
            assert key in topics, sorted(topics)
            ch = topics[key]
            assert ch.message_encoding == "json"
            assert summ.schemas[ch.schema_id].encoding == "jsonschema"
            assert summ.statistics.channel_message_counts[ch.id] > 0
    png = (out / "tracks.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


@pytest.mark.timeout(160)
def test_ctrl_c_mid_run_aborts_and_leaves_no_process(tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(demo_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    streaming = threading.Event()
    lines: list[str] = []

    def read_stderr():
        for line in proc.stderr:
            lines.append(line)
            if "streaming plan" in line:
                streaming.set()

    th = threading.Thread(target=read_stderr, daemon=True)
    th.start()
    try:
        assert streaming.wait(120), "".join(lines)[-3000:]
        proc.send_signal(signal.SIGINT)  # to the demo only, not its process group
        assert proc.wait(timeout=60) == 130, "".join(lines)[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        th.join(timeout=10)
        proc.stdout.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "aborted" and summary["exit_code"] == 130
    assert_reaped(summary)
    # the streamer's abort reached the log
    assert read_runlog(out / "run.mcap").get(keys.CONTROL_ABORT), "no abort logged"
