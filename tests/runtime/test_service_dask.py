"""The planner service on a real Dask cluster (``atugv serve --scheduler``): a ``dask scheduler``
and two ``dask worker --nthreads 1`` processes on 127.0.0.1 started here (tests/dask_support.py),
the service with real Zenoh sessions on loopback; verified plans, ``busy``, the solve-time limit,
a worker SIGKILLed mid-solve, a job that kills every worker it runs on, the address rules."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import free_port, only_error, wait_until
from conftest import scenario_table as table
from dask_support import dask_cluster, dask_processes, die_job, make_certificates, scheduler_pid, worker_pids

import atugv_cli
from planner.api import Planner
from planner.errors import SolverFailure
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.service.server import PlannerService, ServiceSettings
from runtime.service.worker import WorkerJob
from runtime.wire import PlanQuery
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT = 120.0


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with dask_cluster(free_port(), workers=2, log_dir=tmp_path_factory.mktemp("dask-logs")) as address:
        yield address


@contextmanager
def served(address: str, archive: Path, **extra):
    """(client session, service) of a service on ``address`` with the settings ``extra``."""
    port = free_port()
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            with PlannerService(server, ServiceSettings(archive=archive, scheduler=address, **extra)) as service:
                assert wait_for_service(client, 30.0), "service token not seen"
                yield client, service


def _get(client, t: dict, method: str, rate: float = 50.0):
    return client.get(keys.PLANNER_PLAN, payload=PlanQuery(t, method, rate).to_bytes(), timeout=TIMEOUT)


def _ok(handler) -> dict:
    replies = list(handler)
    assert len(replies) == 1 and replies[0].ok is not None, replies[0].err.payload.to_bytes() if replies else "no reply"
    return json.loads(replies[0].ok.payload.to_bytes())


def _variants(n: int) -> list[dict]:
    out = []
    for k in range(n):
        t = table("paper_simulation")
        t["goal"]["d"] = [1.0 + 0.25 * k, 1.0 - 0.2 * k]
        out.append(t)
    return out


@pytest.mark.timeout(300)
def test_plans_are_solved_on_the_cluster_and_verified(cluster, tmp_path):
    tables = _variants(3)
    local = Planner()
    expected = [local.plan(t, method="linear", rate_hz=50.0).plan["id"] for t in tables]
    with served(cluster, tmp_path / "a.sqlite") as (client, service):
        assert service.worker_pids == set(worker_pids(cluster))  # each worker warmed and reported
        assert os.getpid() not in service.worker_pids
        got = [_ok(h) for h in [_get(client, t, "linear") for t in tables]]  # all in flight at once
        assert [d["id"] for d in got] == expected
        for doc in got:
            assert doc["status"] == "optimal" and doc["verification"]["passed"] is True
        assert service.in_flight == 0 and service.solving == {}


@pytest.mark.timeout(300)
def test_busy_when_the_queue_is_full(cluster, tmp_path):
    with served(cluster, tmp_path / "a.sqlite", max_queue=1) as (client, service):
        slow = _get(client, table("door"), "ipopt")  # seconds on a worker: it holds the queue's one place
        wait_until(lambda: service.in_flight == 1, 30, "the first query to be admitted")
        err = only_error(_get(client, table("paper_experiment"), "linear"))
        assert err.kind == "busy" and "--max-queue 1" in err.message, err.message
        assert _ok(slow)["status"] == "optimal"
        # the place is free again
        assert request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)["status"] == "optimal"


@pytest.mark.timeout(300)
def test_solve_time_limit_answers_failed_restarts_its_worker_and_the_next_query_is_served(cluster, tmp_path):
    from distributed import Client

    # fresh workers: IPOPT's solver build for the door (about 1 s, never under 0.3 s) is then the
    # part of the solve that the planner's own time limit cannot interrupt
    with Client(cluster, timeout=60, set_as_default=False) as c:
        c.restart_workers(list(c.nthreads()), timeout=120)
    with served(cluster, tmp_path / "a.sqlite", max_solve_s=0.3) as (client, service):
        assert service.cluster is not None
        before = set(worker_pids(cluster))
        t0 = time.monotonic()
        with pytest.raises(SolverFailure, match=r"^solve time limit 0.3 s exceeded \(atugv serve --max-solve-s\)"):
            request_plan(client, PlanQuery(table("door"), "ipopt"), timeout=TIMEOUT)
        elapsed = time.monotonic() - t0
        # answered at the limit, not at the solve's end: this solve takes 3.9 s idle in a fresh
        # process (2.2 s warm); 0.3 s plus the trips through Zenoh and the scheduler leave room
        assert elapsed < 3.0, f"the limit did not stop the solve in time ({elapsed:.1f} s)"
        assert service.cluster.time_limit_kills == 1
        # the worker that ran it is restarted by its nanny (a new process), the other one stays
        after = wait_until(lambda: (p := set(worker_pids(cluster, restarting=True))) != before and len(p) == 2 and p, 120,
                           "the worker past its limit to be restarted")
        assert len(after & before) == 1
        doc = request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)
        assert doc["status"] == "optimal"
        assert service.in_flight == 0


@pytest.mark.timeout(300)
def test_a_worker_killed_mid_solve_fails_at_most_its_query(cluster, tmp_path):
    with served(cluster, tmp_path / "a.sqlite") as (client, service):
        slow = _get(client, table("door"), "ipopt")
        (pid,) = wait_until(lambda: set(service.solving), 60, "a worker to start the door")
        others = [_get(client, t, "linear") for t in _variants(3)]
        os.kill(pid, signal.SIGKILL)
        assert all(_ok(h)["status"] == "optimal" for h in others)
        replies = list(slow)
        assert len(replies) == 1
        if replies[0].ok is None:  # its own query may fail, naming the death; nothing else does
            err = only_error(iter(replies))
            assert err.kind == "failed" and "worker process died" in err.message, err.message
        else:  # or the scheduler ran it again on the other worker
            assert json.loads(replies[0].ok.payload.to_bytes())["status"] == "optimal"
        wait_until(lambda: len(p := worker_pids(cluster, restarting=True)) == 2 and pid not in p, 120, "the nanny to restart the worker")
        assert request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)["status"] == "optimal"
        assert service.in_flight == 0


@pytest.mark.timeout(300)
def test_a_job_that_kills_every_worker_it_runs_on_fails_alone(cluster, tmp_path):
    with served(cluster, tmp_path / "a.sqlite") as (_, service):
        assert service.cluster is not None
        futs = {item: service.cluster.solve(WorkerJob(die_job, (item,))) for item in ("a", "poison", "b", "c")}
        for item in ("a", "b", "c"):
            assert futs[item].result(TIMEOUT) == (item, item.encode())
        with pytest.raises(SolverFailure, match=r"^planner worker process died during the solve, each time the Dask "
                                                r"cluster ran it \(KilledWorker: 2 workers died, the last tcp://127\.0\.0\.1:\d+\); given up$"):
            futs["poison"].result(TIMEOUT)
    wait_until(lambda: len(worker_pids(cluster, restarting=True)) == 2, 120, "the nannies to restart the workers")


@pytest.mark.timeout(300)
def test_a_lost_scheduler_is_answered_at_once_and_the_service_reconnects(tmp_path):
    port = free_port()
    with dask_cluster(port, workers=1) as address:
        with served(address, tmp_path / "a.sqlite") as (client, service):
            assert service.cluster is not None
            assert request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)["status"] == "optimal"
            os.kill(scheduler_pid(address), signal.SIGKILL)
            # answered at once, whether the loss was seen before the query or during its solve
            err = only_error(_get(client, table("paper_experiment"), "linear", 20.0))
            assert err.kind == "failed" and re.search(r"the connection to the Dask scheduler was lost; reconnecting|"
                                                      r"the solve was lost with the Dask scheduler's connection; reconnecting", err.message), err.message
            with dask_processes(address, port, workers=1):
                wait_until(lambda: service.cluster.reconnects == 1, 180, "the service to reconnect")
                doc = request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)
                assert doc["status"] == "optimal" and doc["verification"]["passed"] is True
            assert service.in_flight == 0


@pytest.mark.timeout(300)
def test_a_scheduler_over_tls_serves_and_plain_tcp_to_it_is_refused(tmp_path, capsys):
    from planner.batch.address import TlsFiles

    files = make_certificates(tmp_path / "certs")
    port = free_port()
    with dask_cluster(port, workers=1, tls=files) as address:
        assert address.startswith("tls://")
        with served(address, tmp_path / "a.sqlite", scheduler_tls=TlsFiles(*files)) as (client, _):
            doc = request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=TIMEOUT)
            assert doc["status"] == "optimal" and doc["verification"]["passed"] is True
        # the same scheduler without TLS: refused by it, one line, exit 2 (what the service above
        # logged, when an earlier test left a stderr handler on the root logger, is read first)
        capsys.readouterr()
        code = atugv_cli.main(["serve", "--scheduler", f"tcp://127.0.0.1:{port}", "--archive", str(tmp_path / "b.sqlite"),
                               "--listen", f"tcp/127.0.0.1:{free_port()}"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "cannot reach" in err, err


@pytest.mark.timeout(60)
@pytest.mark.parametrize("argv, match", [
    (["--scheduler", "tcp://192.0.2.1:8786"], r"--scheduler: tcp://192\.0\.2\.1:8786 is beyond loopback without TLS: .*or --insecure$"),
    (["--scheduler", "udp://127.0.0.1:8786"], r"--scheduler: scheme 'udp://' is not one of: tcp://, tls://$"),
    (["--scheduler", "tls://127.0.0.1:8786"], r"--scheduler: tls://127\.0\.0\.1:8786 is TLS: give --tls-ca, --tls-cert and --tls-key$"),
    (["--tls-ca", "ca.pem", "--tls-cert", "c.pem", "--tls-key", "k.pem"], r"--tls-ca/--tls-cert/--tls-key: only with --scheduler$"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--tls-ca", "ca.pem"], r"--tls-ca, --tls-cert, --tls-key: give all three or none$"),
])
def test_scheduler_addresses_refused_with_exit_2_and_one_line(argv, match, tmp_path, capsys):
    port = free_port()
    code = atugv_cli.main(["serve", "--archive", str(tmp_path / "a.sqlite"), "--listen", f"tcp/127.0.0.1:{port}", *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and re.search(r"^atugv serve: error: " + match, err), err
    assert not (tmp_path / "a.sqlite").exists()  # refused before anything was opened


@pytest.mark.timeout(300)
def test_serve_command_with_a_scheduler_in_a_subprocess(cluster, tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "serve", "--scheduler", cluster, "--archive",
                             str(tmp_path / "cli.sqlite"), "--listen", f"tcp/127.0.0.1:{port}"],
                            cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            alive = threading.Event()
            sub = client.liveliness().declare_subscriber(keys.ALIVE_PLANNER, lambda s: alive.set(), history=True)
            assert alive.wait(120), "atugv serve never declared its liveliness token"
            doc = request_plan(client, PlanQuery(table("paper_simulation"), "linear", 50.0), timeout=TIMEOUT)
            assert doc["status"] == "optimal" and doc["verification"]["passed"] is True
            sub.undeclare()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stderr = proc.stderr.read() if proc.stderr else ""
    assert f"atugv serve: ready (scheduler {cluster}" in stderr and "atugv serve: stopped" in stderr, stderr


@pytest.mark.timeout(120)
def test_an_unreachable_scheduler_is_exit_2_and_leaves_nothing_open(tmp_path, capsys):
    nobody = free_port()  # nothing listens there
    code = atugv_cli.main(["serve", "--scheduler", f"tcp://127.0.0.1:{nobody}", "--archive", str(tmp_path / "a.sqlite"),
                           "--listen", f"tcp/127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and re.search(rf"^atugv serve: error: --scheduler: cannot reach tcp://127\.0\.0\.1:{nobody} "
                                                    r"within 10 s", err), err
    assert not (tmp_path / "a.sqlite").exists()
