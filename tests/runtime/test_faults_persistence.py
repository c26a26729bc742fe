"""Faults against what must never be lost: the planner service killed while solving (the
client gets an answer, the workers go, the archive is intact and served again after a
restart); the archive and the run log written by processes SIGKILLed at random moments."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

from planner.errors import SolverFailure
from planner.formats.schema import load_table_file
from runtime.client import fetch_plan_bytes, request_plan_bytes, wait_for_service
from runtime.wire import PlanQuery
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"


def children_of(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie of ours counts as gone
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        out = pred()
        if out:
            return out
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)  # polling a process's state: there is no event to wait on


def serve(archive: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "atugv_cli", "serve", "--archive", str(archive), "--workers", "1",
                             "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, cwd=ROOT)


def reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)
    if proc.stderr is not None:
        proc.stderr.close()


@pytest.mark.timeout(120)
def test_planner_service_killed_while_solving(tmp_path):
    archive = tmp_path / "plans.sqlite"
    port = free_port()
    proc = serve(archive, port)
    workers: list[int] = []
    try:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            assert wait_for_service(client, 30.0), "service not up"
            served = request_plan_bytes(client, PlanQuery(load_table_file(SCENARIOS / "paper_experiment.toml"), "linear"),
                                        timeout=30)
            plan_id = json.loads(served)["id"]
            workers = wait_until(lambda: [p for p in children_of(proc.pid) if cpu_s(p) > 0], 10, "the worker")
            base = {p: cpu_s(p) for p in workers}
            # IPOPT on the door takes seconds (its build alone about one); kill the service once
            # its worker is busy with it
            replies = client.get("atugv/planner/plan", payload=PlanQuery(load_table_file(SCENARIOS / "door.toml"), "ipopt").to_bytes(),
                                 timeout=60)
            wait_until(lambda: any(cpu_s(p) - base[p] > 0.5 for p in workers), 30, "the solve to start")
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            # reported: the client's query ends without a reply, long before its 60 s timeout
            from runtime.client import one_reply as _one_reply

            with pytest.raises(SolverFailure, match=r"no reply \(is `atugv serve` running and reachable\?\)"):
                _one_reply(replies, "planner service")
            assert time.monotonic() - t_kill < 15.0
            # the orphaned worker exits by itself (it watches its parent)
            wait_until(lambda: not any(alive(p) for p in workers), 5.0, "the orphaned worker to exit")
        # nothing lost: the archive is intact, and a restarted service serves the same bytes
        with sqlite3.connect(archive) as db:
            assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert [r[0] for r in db.execute("SELECT plan_id FROM plans")] == [plan_id]
        proc = serve(archive, port)
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            assert wait_for_service(client, 30.0), "restarted service not up"
            assert fetch_plan_bytes(client, plan_id, timeout=10) == served
    finally:
        reap(proc)
        for p in workers:
            if alive(p):
                os.kill(p, signal.SIGKILL)


ARCHIVE_WRITER = r"""
import json, sys, time
from runtime.service.archive import PlanArchive
a = PlanArchive(sys.argv[1])
k = int(sys.argv[2])
while True:
    pid = f"{k:016x}"
    plan = json.dumps({"id": pid, "samples": list(range(k % 997 * 20))})  # 0..100 kB rows
    a.insert(pid, "{}", plan.encode(), time.time())
    print(pid, flush=True)
    k += 1
"""


@pytest.mark.timeout(120)
def test_archive_survives_sigkill_at_any_moment(tmp_path):
    """A writer inserting plans in a loop is SIGKILLed at random moments (mostly mid-insert):
    every insert it acknowledged is there, byte-exact, and the database is never corrupt."""
    path = tmp_path / "archive.sqlite"
    rng = random.Random(6)
    acknowledged: list[str] = []
    for round_ in range(6):
        proc = subprocess.Popen([sys.executable, "-c", ARCHIVE_WRITER, str(path), str(len(acknowledged) + 10 * round_)],
                                stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            for _ in range(rng.randint(3, 60)):
                line = proc.stdout.readline()
                assert line, "writer died"
                acknowledged.append(line.strip())
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            proc.stdout.close()
        with sqlite3.connect(path) as db:
            assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            rows = dict(db.execute("SELECT plan_id, plan FROM plans").fetchall())
        missing = [p for p in acknowledged if p not in rows]
        assert not missing, f"round {round_}: acknowledged inserts lost: {missing}"
        for pid, blob in rows.items():
            assert json.loads(blob)["id"] == pid  # no torn row
    assert len(acknowledged) >= 18


RUNLOG_WRITER = r"""
import sys, time
from runtime.observe.runlog import RunLogger
from runtime.wire import dumps
from runtime.zenoh_bridge import open_session, peer_settings
with open_session(peer_settings(listen=[sys.argv[2]])) as s:
    log = RunLogger(s, sys.argv[1]).start()
    pub = s.declare_publisher("atugv/test/counter")
    k = 0
    while True:
        pub.put(dumps({"t": time.time(), "k": k}))
        if k % 50 == 0:
            print(k, flush=True)
        k += 1
        time.sleep(0.002)
"""


@pytest.mark.timeout(120)
def test_run_log_survives_sigkill(tmp_path):
    """A logging process SIGKILLed mid-run leaves a partial file; ``recover_runlog`` turns it
    into a valid MCAP holding every message up to the last flush (0.2 s), gap-free."""
    from runtime.observe.runlog import partial_runlogs, read_runlog, recover_runlog

    path = tmp_path / "run.mcap"
    proc = subprocess.Popen([sys.executable, "-c", RUNLOG_WRITER, str(path), f"tcp/127.0.0.1:{free_port()}"],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        last = 0
        while last < 600:
            line = proc.stdout.readline()
            assert line, "logger died"
            last = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
    assert not path.exists() and len(partial_runlogs(path)) == 1
    kept = recover_runlog(path)
    assert kept is not None and not partial_runlogs(path)
    ks = [m["k"] for _, m in read_runlog(path)["atugv/test/counter"]]
    assert ks == list(range(len(ks))) and len(ks) == kept  # a gap-free prefix
    # published at ~400/s and flushed every 0.2 s: at most ~0.5 s of messages are missing
    assert kept >= last - 200, (kept, last)
    assert recover_runlog(path) is None  # nothing left to recover
