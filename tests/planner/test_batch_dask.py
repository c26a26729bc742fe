"""Batch verification and planning on the real Dask engine: a ``dask scheduler`` and two
``dask worker`` processes on 127.0.0.1 started here (tests/dask_support.py), the embedded
LocalCluster, a worker SIGKILLed mid-batch, a task that kills its worker every time, a tampered
plan caught and named."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import pytest
from conftest import free_port
from dask_support import dask_cluster, die_on, make_certificates, worker_pids

import atugv_cli
from planner.documents.plan_file import write_plan

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow

COPIES = 12


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with dask_cluster(free_port(), workers=2, log_dir=tmp_path_factory.mktemp("dask-logs")) as address:
        yield address


@pytest.fixture(scope="module")
def plan_folder(tmp_path_factory, scenario_plan) -> Path:
    """COPIES copies of a verified plan, one tampered copy, one file that is not a plan."""
    folder = tmp_path_factory.mktemp("plans")
    plan = scenario_plan("paper_simulation", "linear").plan
    for k in range(COPIES):
        write_plan(folder / f"plan_{k:02d}.json", plan)
    bad = json.loads(json.dumps(plan))
    bad["samples"]["cells"]["4"][100] = [50.0, 50.0]  # one cell of one sample moved far away
    write_plan(folder / "tampered.json", bad)
    (folder / "junk.json").write_text("[1, 2")
    return folder


def _plans_of(report: Path) -> list[dict]:
    return json.loads(report.read_text())["plans"]


def _verify(folder: Path, report: Path, *extra: str) -> int:
    return atugv_cli.main(["verify", str(folder), "--report", str(report), "--format", "json", *extra])


def test_batch_verify_through_a_scheduler_gives_the_local_report(cluster, plan_folder, tmp_path, capsys):
    assert _verify(plan_folder, tmp_path / "local.json", "--jobs", "1") == 1
    assert _verify(plan_folder, tmp_path / "remote.json", "--scheduler", cluster) == 1
    capsys.readouterr()
    local, remote = _plans_of(tmp_path / "local.json"), _plans_of(tmp_path / "remote.json")
    assert remote == local
    by_path = {Path(r["path"]).name: r for r in remote}
    assert by_path["tampered.json"]["status"] == "failed"
    assert "corridor" in by_path["tampered.json"]["failed"] and "positions_match_q" in by_path["tampered.json"]["failed"]
    assert by_path["junk.json"]["status"] == "unreadable" and "not JSON" in by_path["junk.json"]["reason"]
    assert sum(r["status"] == "passed" for r in remote) == COPIES


def test_batch_verify_on_the_embedded_cluster(plan_folder, tmp_path, capsys):
    assert _verify(plan_folder, tmp_path / "local.json", "--jobs", "1") == 1
    assert _verify(plan_folder, tmp_path / "embedded.json", "--jobs", "2") == 1
    assert _plans_of(tmp_path / "embedded.json") == _plans_of(tmp_path / "local.json")
    capsys.readouterr()


def _requests(folder: Path) -> Path:
    folder.mkdir()
    shutil.copy(ROOT / "configs/scenarios/paper_simulation.toml", folder / "sim.toml")
    shutil.copy(ROOT / "configs/scenarios/paper_experiment.toml", folder / "experiment.toml")
    (folder / "bad.toml").write_text('vehicle = "four_cell"\nspeed = 3\n')
    return folder


def _batch_rows(report: Path) -> list[tuple]:
    doc = json.loads(report.read_text())
    return [(r["name"], r["status"], r["plan_id"], r["samples"]) for r in doc["requests"]]


def test_batch_plan_through_a_scheduler_gives_the_local_plans(cluster, tmp_path, capsys):
    requests = _requests(tmp_path / "req")
    common = ["plan", str(requests), "--method", "linear"]
    assert atugv_cli.main([*common, "-o", str(tmp_path / "local"), "--jobs", "1", "--report", str(tmp_path / "l.json")]) == 1
    assert atugv_cli.main([*common, "-o", str(tmp_path / "remote"), "--scheduler", cluster, "--report", str(tmp_path / "r.json")]) == 1
    out = capsys.readouterr().out
    assert "bad_request" in out and "request.speed: unknown key" in out
    local, remote = _batch_rows(tmp_path / "l.json"), _batch_rows(tmp_path / "r.json")
    assert remote == local
    assert {r[0]: r[1] for r in remote} == {"bad": "bad_request", "experiment": "planned", "sim": "planned"}
    for name in ("sim", "experiment"):  # the same plan (timings aside)
        a, b = (json.loads((tmp_path / where / f"{name}.json").read_bytes()) for where in ("remote", "local"))
        assert a.pop("solver").keys() == b.pop("solver").keys()
        assert a == b
    # a re-run plans nothing again: both plans are there, verified
    assert atugv_cli.main([*common, "-o", str(tmp_path / "remote"), "--scheduler", cluster, "--report", str(tmp_path / "r2.json")]) == 1
    assert {r[0]: r[1] for r in _batch_rows(tmp_path / "r2.json")} == {"bad": "bad_request", "experiment": "skipped", "sim": "skipped"}
    capsys.readouterr()


def test_a_worker_killed_mid_batch_loses_nothing(cluster, plan_folder):
    from planner.batch.dask_executor import DaskExecutor
    from planner.batch.tasks import VerifyJob, verify_task

    paths = sorted(plan_folder.glob("plan_*.json")) * 4
    jobs = [VerifyJob(str(p), p.read_bytes()) for p in paths]
    before = worker_pids(cluster)
    killed = None
    seen = []
    with DaskExecutor.connect(cluster) as ex:
        for k, rep in ex.run(verify_task, jobs):
            seen.append((k, rep))
            if len(seen) == 3:
                killed = before[0]
                os.kill(killed, signal.SIGKILL)
    assert killed is not None
    assert sorted(k for k, _ in seen) == list(range(len(jobs)))
    assert all(rep.passed for _, rep in seen), [rep.reason for _, rep in seen if not rep.passed]
    assert killed not in worker_pids(cluster)  # the nanny started a new worker process


def test_a_task_that_kills_its_worker_every_time_is_reported_and_the_batch_goes_on(cluster):
    from planner.batch.dask_executor import DaskExecutor
    from planner.batch.executor import TaskError, TaskErrorKind

    items = ["a", "b", "poison", "c", "d"]
    with DaskExecutor.connect(cluster) as ex:
        results = dict(ex.run(die_on, items))
    assert [results[k] for k in (0, 1, 3, 4)] == ["a", "b", "c", "d"]
    assert isinstance(results[2], TaskError) and results[2].kind is TaskErrorKind.KILLED_WORKER
    assert "killed its worker" in results[2].message


def test_batch_verify_over_tls_and_plain_tcp_refused(plan_folder, tmp_path, capsys):
    files = make_certificates(tmp_path / "certs")
    port = free_port()
    with dask_cluster(port, workers=1, tls=files) as address:
        assert address.startswith("tls://")
        tls = ["--tls-ca", str(files[0]), "--tls-cert", str(files[1]), "--tls-key", str(files[2])]
        assert _verify(plan_folder, tmp_path / "local.json", "--jobs", "1") == 1
        assert _verify(plan_folder, tmp_path / "tls.json", "--scheduler", address, *tls) == 1
        assert _plans_of(tmp_path / "tls.json") == _plans_of(tmp_path / "local.json")
        capsys.readouterr()
        # the same scheduler without TLS: refused by it, a one-line error, exit 2
        assert _verify(plan_folder, tmp_path / "plain.json", "--scheduler", f"tcp://127.0.0.1:{port}") == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "cannot reach" in err, err
        assert not (tmp_path / "plain.json").exists()
