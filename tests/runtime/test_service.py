"""Planner service over real Zenoh sessions on loopback (random ports, multicast off)."""

from __future__ import annotations

import copy
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_port, wait_until
from conftest import only_error as error_of
from conftest import scenario_table as table

from planner.api import Planner
from planner.errors import BadInput, Infeasible, SolverFailure
from planner.request.parse import check_request_table
from planner.verification.report import failed_checks
from runtime import keys
from runtime.client import fetch_plan_bytes, request_plan, request_plan_bytes, wait_for_service
from runtime.service.archive import ArchiveThread, PlanArchive
from runtime.service.server import PlannerService, ServiceSettings
from runtime.service.worker import _WORKER, solve_job
from runtime.wire import PlanQuery
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"
TIMEOUT = 60.0








class Pair:
    """A listening session (the service's) and a client session connected to it."""

    def __init__(self) -> None:
        port = free_port()
        self._a = open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"]))
        self.server = self._a.__enter__()
        self._b = open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"]))
        self.client = self._b.__enter__()
        self.port = port

    def close(self) -> None:
        self._b.__exit__(None, None, None)
        self._a.__exit__(None, None, None)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    pair = Pair()
    archive = tmp_path_factory.mktemp("archive") / "plans.sqlite"
    service = PlannerService(pair.server, ServiceSettings(archive=archive, workers=2)).start()
    # the client sees the service once its liveliness token arrives
    assert wait_for_service(pair.client, 10), "service token not seen"
    try:
        yield pair, service, archive
    finally:
        service.close()
        pair.close()


# --- bad requests ---------------------------------------------------------------------------


def _door_with(**changes):
    t = copy.deepcopy(table("door"))
    t.update(changes)
    return t


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "payload, match",
    [
        (None, r"request: the query payload must be a request \(JSON\); it is empty"),
        (b"{not json", r"request: not valid JSON"),
        (b"[1, 2]", r"request: expected an object, got list"),
        (json.dumps({**table("door"), "method": "fast"}).encode(), r"PlanQuery.method: 'fast' is not one of: ipopt, linear, ocp"),
        (json.dumps({**table("door"), "rate_hz": -5}).encode(), r"PlanQuery.rate_hz: expected float > 0.0, got -5"),
        (json.dumps({**table("door"), "method": "linear", "colour": 1}).encode(), r"request\.colour: unknown key \(allowed: vehicle, "),
        (json.dumps({**_door_with(vehicle="no_such_vehicle"), "method": "linear"}).encode(),
         r"vehicle: not a shipped vehicle name \(known: four_cell, seven_cell\); over the service a vehicle is a name or an inline table, never a path"),
        (json.dumps({**_door_with(goal={"lambda1": 0.1, "lambda2": 0.1}), "method": "linear"}).encode(),
         r"goal\.lambda1: 0\.1 outside the strain bounds"),
    ],
)
def test_bad_request_replies(svc, payload, match):
    pair, _, _ = svc
    kwargs = {} if payload is None else {"payload": payload}
    err = error_of(pair.client.get(keys.PLANNER_PLAN, timeout=TIMEOUT, **kwargs))
    assert err.kind == "bad_request"
    import re

    assert re.search(match, err.message), err.message
    with pytest.raises(BadInput):
        raise err.to_exception()


@pytest.mark.timeout(60)
def test_infeasible_narrow_door(svc):
    pair, _, _ = svc
    t = table("door")
    t["corridor"][1]["vertices"] = [[-0.5, -4.0], [0.5, -4.0], [0.5, 4.0], [-0.5, 4.0]]
    with pytest.raises(Infeasible, match=r"corridor\[1\] is 1\.0000 m wide"):
        request_plan(pair.client, PlanQuery(t, "ocp", 50.0), timeout=TIMEOUT)


def _zero_slack_door() -> dict:
    from planner.constraints import narrowest_width
    from planner.model.vehicle import load_vehicle

    t = table("door")
    h = narrowest_width(load_vehicle("seven_cell"), 0.05) / 2
    t["corridor"][1]["vertices"] = [[-h, -4.0], [h, -4.0], [h, 4.0], [-h, 4.0]]
    return t


AGREEMENT = [
    pytest.param(lambda: _zero_slack_door(), r"slack 0\.0000 m", id="zero-slack door (pre-check)"),
    pytest.param(lambda: {**table("paper_simulation"), "objective": {"minimize": "effort", "duration": 3.0}},
                 r"objective\.duration 3\.000 s is below the lower bound 5\.807 s", id="effort below the lower bound"),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("make, match", AGREEMENT)
def test_cli_and_service_agree_on_infeasible(svc, tmp_path, capsys, make, match):
    """The same request is ``infeasible`` from the service and exit 3 from ``atugv plan``,
    with the same reason."""
    import re

    import atugv_cli

    pair, _, _ = svc
    t = make()
    with pytest.raises(Infeasible, match=match):
        request_plan(pair.client, PlanQuery(t, "ocp", 50.0), timeout=TIMEOUT)
    spec = tmp_path / "req.json"
    spec.write_text(json.dumps(t))
    assert atugv_cli.main(["plan", str(spec)]) == Infeasible.exit_code
    out = capsys.readouterr().out
    assert out.startswith("status      infeasible") and re.search(match, out), out


# --- valid requests -------------------------------------------------------------------------


def _goal_variants() -> list[dict]:
    base = table("paper_simulation")
    out = []
    for k in range(4):
        t = copy.deepcopy(base)
        t["goal"]["d"] = [1.0 + 0.25 * k, 1.0 - 0.2 * k]
        t["goal"]["sigma_r"] = 0.1 * k
        out.append(t)
    return out


@pytest.mark.timeout(120)
def test_four_concurrent_requests_all_answered(svc):
    pair, service, _ = svc
    tables = _goal_variants()
    # the expected plans, computed locally: plan ids hash the request and the samples
    local = Planner()
    expected = [local.plan(t, method="linear", rate_hz=50.0).plan["id"] for t in tables]
    assert len(set(expected)) == 4
    handlers = [pair.client.get(keys.PLANNER_PLAN, payload=PlanQuery(t, "linear", 50.0).to_bytes(), timeout=TIMEOUT)
                for t in tables]  # all in flight at once; get() does not block
    got = []
    for h in handlers:
        replies = list(h)
        assert len(replies) == 1 and replies[0].ok is not None, replies[0].err.payload.to_bytes() if replies else "no reply"
        got.append(json.loads(replies[0].ok.payload.to_bytes()))
    assert [d["id"] for d in got] == expected
    for doc, t in zip(got, tables, strict=True):
        assert doc["status"] == "optimal" and doc["method"] == "linear"
        assert doc["goal"]["d"] == t["goal"]["d"]
        assert doc["verification"]["passed"] is True
    assert service.in_flight == 0


@pytest.mark.timeout(60)
def test_plan_fetched_by_id_equals_served(svc):
    pair, _, archive = svc
    t = table("paper_simulation")
    served = request_plan_bytes(pair.client, PlanQuery(t, "linear", 20.0), timeout=TIMEOUT)
    doc = json.loads(served)
    assert doc["samples"]["rate_hz"] == 20.0
    assert fetch_plan_bytes(pair.client, doc["id"]) == served
    # the archive on disk is WAL and holds the row with the request as received
    with sqlite3.connect(archive) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        row = db.execute("SELECT request, plan FROM plans WHERE plan_id = ?", (doc["id"],)).fetchone()
    assert json.loads(row[0]) == {**t, "method": "linear", "rate_hz": 20.0}
    assert bytes(row[1]) == served


def test_a_plan_handed_in_is_verified_then_archived_and_a_tampered_one_refused(svc):
    """keys.PLANNER_STORE (a streamer's replans): the service verifies the plan itself before it
    archives it; the archive then serves the very bytes handed in."""
    from runtime.client import store_plan
    from runtime.wire import dumps

    pair, _, _ = svc
    plan = Planner().plan(check_request_table(table("paper_simulation")).parsed(), method="linear", rate_hz=25.0).plan
    assert plan is not None
    body = dumps(plan)
    with pytest.raises(BadInput, match=r"archive: unknown plan id"):
        fetch_plan_bytes(pair.client, plan["id"])  # not planned by this service
    assert store_plan(pair.client, body, timeout=TIMEOUT) == plan["id"]
    assert fetch_plan_bytes(pair.client, plan["id"]) == body
    tampered = copy.deepcopy(plan)
    cell = next(iter(tampered["samples"]["cells"]))
    tampered["samples"]["cells"][cell][len(tampered["samples"]["t"]) // 2] = [40.0, 40.0]  # far outside the corridor
    tampered["id"] = "0123456789abcdef"
    with pytest.raises(BadInput, match=r"stored plan 0123456789abcdef failed verification: .*corridor"):
        store_plan(pair.client, dumps(tampered), timeout=TIMEOUT)
    with pytest.raises(BadInput, match=r"archive: unknown plan id '0123456789abcdef'"):
        fetch_plan_bytes(pair.client, "0123456789abcdef")
    with pytest.raises(BadInput, match=r"stored plan\.id: required"):  # named field, one line
        store_plan(pair.client, b'{"schema": "atugv.plan/1"}', timeout=TIMEOUT)


def _inline_map_request(gap_rows: tuple[int, int]) -> dict:
    """A 6 x 4 m room at 5 cm with a wall across it at x = 2.9-3.1 m and a gap in it (rows)."""
    import base64
    import io

    import numpy as np
    from PIL import Image

    px = np.full((80, 120), 254, dtype=np.uint8)
    px[:, 58:62] = 0
    px[gap_rows[0]:gap_rows[1], 58:62] = 254
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="PNG")
    return {"vehicle": "four_cell", "start": {"d": [1.0, 2.0]}, "goal": {"d": [5.0, 2.0]},
            "map": {"image_base64": base64.b64encode(buf.getvalue()).decode(), "resolution": 0.05}}


@pytest.mark.timeout(120)
def test_service_plans_on_an_inline_map_and_names_a_narrow_gap(svc):
    pair, _, _ = svc
    plan = request_plan(pair.client, PlanQuery(_inline_map_request((20, 60)), "ocp"), timeout=TIMEOUT)
    assert plan["status"] == "optimal" and plan["verification"]["passed"]
    assert plan["map"]["path"] == "(inline)" and len(plan["map"]["digest"]) == 64
    assert len(plan["corridor"]) >= 2 and "map" not in plan["request"]
    with pytest.raises(Infeasible, match=r"narrowest gap is 0\.750 m wide at \([23]\.\d\d, [12]\.\d\d\), the vehicle needs 1\.101 m"):
        request_plan(pair.client, PlanQuery(_inline_map_request((30, 45)), "ocp"), timeout=TIMEOUT)


def test_service_plans_on_a_map_of_its_maps_folder_and_reads_no_other_path(svc):
    """A request may name a map of the service's maps folder (the shipped configs/maps by
    default); an absolute path, one that leaves the folder or one not there is refused in the
    callback, naming map.path and the maps the folder has."""
    pair, _, _ = svc
    table = {"vehicle": "four_cell", "start": {"d": [2.0, 7.5]}, "goal": {"d": [6.0, 7.5]}, "map": "depot.yaml"}
    plan = request_plan(pair.client, PlanQuery(table, "ocp"), timeout=TIMEOUT)
    assert plan["status"] == "optimal" and plan["verification"]["passed"]
    from planner.maps.occupancy import load_map

    assert plan["map"]["digest"] == load_map(ROOT / "configs" / "maps" / "depot.yaml").digest
    for name, match in (("/etc/depot.yaml", r"map\.path: '/etc/depot\.yaml': give a map of the service's maps folder by its name"),
                        ("../vehicles/four_cell.toml", r"map\.path: '\.\./vehicles/four_cell\.toml' is outside the service's maps folder"),
                        ("nowhere.yaml", r"map\.path: 'nowhere\.yaml' is not in the service's maps folder \(it has: .*depot\.yaml")):
        with pytest.raises(BadInput, match=match):
            request_plan(pair.client, PlanQuery({**table, "map": name}), timeout=TIMEOUT)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("key, match", [
    (keys.archive_key("0123456789abcdef"), r"archive: unknown plan id '0123456789abcdef'"),
    (keys.PLANNER_ARCHIVE + "/*", r"archive: give one plan id"),
])
def test_archive_errors(svc, key, match):
    pair, _, _ = svc
    err = error_of(pair.client.get(key, timeout=TIMEOUT))
    assert err.kind == "bad_request"
    import re

    assert re.search(match, err.message), err.message


# --- robustness -----------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_service_survives_a_worker_killed_mid_solve(tmp_path):
    pair = Pair()
    try:
        with PlannerService(pair.server, ServiceSettings(archive=tmp_path / "a.sqlite", workers=1)) as service:
            assert wait_for_service(pair.client, 10)
            (pid,) = service.worker_pids
            # a long solve (IPOPT on the door: its build alone takes about a second) to kill mid-way
            slow = pair.client.get(keys.PLANNER_PLAN, payload=PlanQuery(table("door"), "ipopt", 50.0).to_bytes(),
                                   timeout=TIMEOUT)
            # killed once it solves this query (a query still queued when its worker dies is
            # solved again on the new pool instead)
            wait_until(lambda: service.solving.get(pid), 30, "the worker to start the solve")
            os.kill(pid, signal.SIGKILL)
            err = error_of(slow)
            assert err.kind == "failed" and "worker process died" in err.message
            # the service is still there with a fresh pool and serves the next request
            doc = request_plan(pair.client, PlanQuery(table("paper_simulation"), "linear", 50.0), timeout=TIMEOUT)
            assert doc["status"] == "optimal"
            assert service.restarts == 1
            wait_until(lambda: len(service.worker_pids) == 1, 30, "the new worker's pid")
            assert service.worker_pids != {pid}
    finally:
        pair.close()


@pytest.mark.timeout(120)
def test_serve_command_in_a_subprocess(tmp_path):
    port = free_port()
    archive = tmp_path / "cli.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-m", "atugv_cli", "serve", "--workers", "1", "--archive", str(archive),
         "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )
    try:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            alive = threading.Event()
            gone = threading.Event()

            def on_token(sample):
                (alive if str(sample.kind).endswith("PUT") else gone).set()

            sub = client.liveliness().declare_subscriber(keys.ALIVE_PLANNER, on_token, history=True)
            assert alive.wait(60), "atugv serve never declared its liveliness token"
            doc = request_plan(client, PlanQuery(table("paper_simulation"), "linear", 50.0), timeout=TIMEOUT)
            assert doc["status"] == "optimal"
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(30) == 0
            assert gone.wait(10), "token not withdrawn at exit"
            sub.undeclare()
        assert doc["id"] in PlanArchive(archive).ids()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stderr = proc.stderr.read() if proc.stderr else ""
    assert "atugv serve: ready" in stderr and "atugv serve: stopped" in stderr, stderr


# --- the worker job and the archive in-process ----------------------------------------------


class _Report:
    def __init__(self, passed: bool, checks: list[dict]) -> None:
        self.passed = passed
        self._checks = checks

    def to_dict(self) -> dict:
        return {"passed": self.passed, "checks": self._checks}


def test_solve_job_serves_only_verified_plans(monkeypatch):
    monkeypatch.setitem(_WORKER, "planner", Planner())
    checks = [{"name": "corridor", "passed": False}, {"name": "speed", "passed": True}, {"name": "overlap", "passed": False}]
    monkeypatch.setitem(_WORKER, "verify", lambda doc, request: _Report(False, checks))
    with pytest.raises(SolverFailure, match=r"failed verification: corridor; overlap$"):
        solve_job(check_request_table(table("paper_simulation")), "linear", 50.0)
    monkeypatch.setitem(_WORKER, "verify", lambda doc, request: _Report(True, checks[1:2]))
    plan_id, payload = solve_job(check_request_table(table("paper_simulation")), "linear", 50.0)
    doc = json.loads(payload)
    assert doc["id"] == plan_id and doc["verification"] == {"passed": True, "checks": checks[1:2]}


def test_failed_checks_shapes():
    assert failed_checks({"checks": {"a": {"passed": False}, "b": {"passed": True}, "c": False}}) == ["a", "c"]
    assert failed_checks({"checks": [{"name": "x", "passed": False}, {"passed": False},
                                     {"name": "s", "passed": False, "skipped": True}]}) == ["x", "1"]
    assert failed_checks({"failed": ["corridor"], "checks": [
        {"name": "corridor", "passed": False, "worst": 0.3125, "limit": 0.0, "unit": "m", "where": "cell 2", "time": 4.2}]}) \
        == ["corridor (worst 0.3125 m, limit 0 m, cell 2, t=4.2 s)"]
    assert failed_checks({}) == []


@pytest.mark.timeout(60)
def test_unverified_plan_is_refused_naming_the_check(svc):
    """The paper's linear baseline ignores the corridor: through the door it hits the wall."""
    pair, _, _ = svc
    with pytest.raises(SolverFailure, match=r"failed verification: .*corridor \(worst"):
        request_plan(pair.client, PlanQuery(table("door"), "linear", 50.0), timeout=TIMEOUT)


def test_archive_store_and_thread(tmp_path):
    path = tmp_path / "x.sqlite"
    with PlanArchive(path) as a:
        assert a.journal_mode == "wal"
        a.insert("p1", "{}", b"plan-one", 10.0)
        a.insert("p2", "{}", b"plan-two", 11.0)
        a.insert("p1", '{"again": 1}', b"plan-one-b", 12.0)  # same id: replaced
        assert a.get("p1").plan == b"plan-one-b" and a.get("p1").request == '{"again": 1}'
        assert a.get("nope") is None
        assert a.ids() == ["p2", "p1"]
    with ArchiveThread(path) as t:
        futs = [t.insert(f"q{k}", "{}", bytes([k]), 20.0 + k) for k in range(20)]
        for f in futs:
            f.result(5)
        assert t.get("q7").result(5).plan == bytes([7])
        assert len(t.ids().result(5)) == 22


def test_archive_unopenable_is_bad_input(tmp_path):
    (tmp_path / "dir.sqlite").mkdir()
    with pytest.raises(BadInput, match=r"--archive .*dir\.sqlite: cannot open SQLite archive"):
        ArchiveThread(tmp_path / "dir.sqlite")


def test_settings_reject_bad_workers():
    with pytest.raises(BadInput, match=r"--workers: must be an integer >= 1, got 0"):
        ServiceSettings(workers=0)


@pytest.mark.parametrize("nice", [-1, 20, 1.5, True])
def test_settings_reject_bad_worker_nice(nice):
    with pytest.raises(BadInput, match=rf"--worker-nice: must be an integer in 0..19, got {nice!r}"):
        ServiceSettings(worker_nice=nice)


def test_solver_workers_run_at_lower_priority(svc):
    """The default service's workers (fixture ``svc``) are niced ``worker_nice`` above it, so a
    solve beside the streamer and agents yields the CPU to them."""
    _, service, _ = svc
    own = os.getpriority(os.PRIO_PROCESS, 0)
    want = min(19, own + ServiceSettings().worker_nice)
    assert service.worker_pids
    assert {os.getpriority(os.PRIO_PROCESS, pid) for pid in service.worker_pids} == {want}


@pytest.mark.timeout(120)
def test_one_log_line_per_query(svc, caplog):
    pair, _, _ = svc
    with caplog.at_level("INFO", logger="atugv.service"):
        doc = request_plan(pair.client, PlanQuery(table("paper_experiment"), "linear", 50.0, client="log-test"), timeout=TIMEOUT)
        error_of(pair.client.get(keys.PLANNER_PLAN, timeout=TIMEOUT, payload=b'{"vehicle": "seven_cell", "colour": 1}'))
        wait_until(lambda: len([r for r in caplog.records if r.name == "atugv.service"]) >= 2, 10, "two log lines")
    lines = [r.getMessage() for r in caplog.records if r.name == "atugv.service"]
    ok = [m for m in lines if f"plan={doc['id']}" in m]
    assert len(ok) == 1 and ok[0].startswith("plan query client=log-test method=linear plan=") and ": ok, " in ok[0], lines
    bad = [m for m in lines if "bad_request" in m]
    assert len(bad) == 1 and "request.colour: unknown key" in bad[0] and "\n" not in bad[0], lines


def test_the_service_holds_the_abort_in_force_until_an_arm(svc):
    """The service drives nothing but answers the abort latch (runtime.abort.AbortHolder): a party
    that restarts while every other is down still learns the abort; an arm clears it."""
    from runtime.abort import new_abort
    from runtime.wire import AbortLatch, Arm

    pair, _, _ = svc

    def latched():
        for reply in pair.client.get(keys.abort_latch_key("service"), timeout=5.0):
            if reply.ok is not None:
                return AbortLatch.from_bytes(reply.ok.payload.to_bytes())
        return None

    abort = new_abort("service latch test")
    wait_until(lambda: (pair.client.put(keys.CONTROL_ABORT, abort.to_bytes()) or True)
               and (got := latched()) is not None and got.abort is not None and got.abort.abort_id == abort.abort_id,
               10, "the service holding the abort")
    assert latched() == AbortLatch("service", abort)
    arm = Arm("0123456789abcdef", abort.t + 60.0)
    wait_until(lambda: (pair.client.put(keys.CONTROL_ARM, arm.to_bytes()) or True) and (got := latched()) is not None
               and got.abort is None, 10, "the arm clearing it")


def test_serve_stops_at_once_even_when_a_worker_cannot_exit_by_itself(tmp_path):
    """SIGTERM of ``atugv serve`` while its worker is stopped (SIGSTOP: a starved nice-10 worker
    beside busy cores, in the extreme): the worker is given 2 s, then killed; serve exits 0 well
    within a supervisor's 5 s and leaves no worker behind (seen in the demo: serve SIGKILLed after
    5 s waiting for an idle worker at load 8)."""
    import re

    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "atugv_cli", "serve", "--workers", "1", "--archive", str(tmp_path / "a.sqlite"),
         "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "atugv serve: ready" in line:
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    worker = None
    try:
        assert ready.wait(120), "".join(lines)
        worker = int(re.search(r"pids \[(\d+)\]", next(x for x in lines if "atugv serve: ready" in x)).group(1))
        os.kill(worker, signal.SIGSTOP)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, "".join(lines)
        assert time.monotonic() - t0 < 5.0 * 3  # 2 s of grace, the kill, the session's close; loaded-machine margin
        reader.join(10)
        assert "atugv serve: stopped" in "".join(lines)
        with pytest.raises(ProcessLookupError):
            os.kill(worker, 0)
    finally:
        if worker is not None:
            try:
                os.kill(worker, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if proc.poll() is None:
            proc.kill()
            proc.wait()
