"""Hardening (issue 10): no server paths from the wire, bounded work before allocation, the
service's queue, client deadlines, worker deaths, archive quota and reply cap, safe Zenoh
defaults, and clean one-line errors from the CLI — each case from the adversarial review."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port, only_error, wait_until
from conftest import scenario_table as table

import atugv_cli
from planner.errors import BadInput
from planner.solvers.nlp_solve import SolverCache
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.service.server import PlannerService, ServiceSettings
from runtime.wire import PlanQuery, decode_plan_reply
from runtime.zenoh_bridge import ZenohSettings, check_exposure, open_session, peer_settings

pytestmark = [pytest.mark.slow]

SCENARIOS = ROOT / "configs" / "scenarios"
TIMEOUT = 60.0








@pytest.fixture
def service(tmp_path, request):
    """(client session, service, second client session) with ``request.param`` settings."""
    port = free_port()
    extra = getattr(request, "param", {})
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client, \
                open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as other:
            # worker_nice 0: these tests are about queueing; a niced worker beside two busy loops
            # got ~5 % of a core and its 3.7 s IPOPT solve ran into the 50 s limit (a loaded run)
            settings = ServiceSettings(archive=tmp_path / "plans.sqlite", **{"workers": 1, "worker_nice": 0, **extra})
            with PlannerService(server, settings) as svc:
                assert wait_for_service(client, 10.0) and wait_for_service(other, 10.0)
                yield client, svc, other


# ---- no server paths from the wire ---------------------------------------------------------
@pytest.mark.timeout(60)
def test_vehicle_paths_are_refused_and_reveal_nothing(service):
    client, svc, _ = service
    replies = []
    for path in ("/etc/shadow", "/no/such/file.toml", "../configs/vehicles/seven_cell.toml", str(ROOT / "configs/vehicles/seven_cell.toml")):
        err = only_error(client.get(keys.PLANNER_PLAN, payload=json.dumps({**table("door"), "vehicle": path}).encode(), timeout=30))
        assert err.kind == "bad_request"
        replies.append(err.message)
    # the same words whether the file exists, is secret or is a shipped vehicle's path
    assert len(set(replies)) == 1 and replies[0].startswith("vehicle: not a shipped vehicle name (known: four_cell, seven_cell)")
    doc = request_plan(client, PlanQuery({**table("paper_experiment"), "vehicle": "four_cell"}, "linear"), timeout=TIMEOUT)
    assert doc["status"] == "optimal"  # names and inline tables still work


# ---- bounded work before allocation (service and CLI alike) ----------------------------------
def _far_goal() -> dict:
    t = table("paper_simulation")
    t["goal"] = {**t["goal"], "d": [10_000.0, 0.0]}
    t["corridor"] = [{"vertices": [[-2e6, -2e6], [2e6, -2e6], [2e6, 2e6], [-2e6, 2e6]]}]
    return t


def _inline_vehicle(**limits) -> dict:
    from planner.model.vehicle import load_vehicle

    v = load_vehicle("four_cell").to_table()
    v["limits"] = {**v["limits"], **limits}
    return {**table("paper_experiment"), "vehicle": v}


BOUNDED = [
    pytest.param(_far_goal(), "ocp", 50.0, r"goal\.d: \(10000, 0\) is 1e\+04 m from the origin, more than 1000 vehicle sizes \(1932 m\)", id="10 km goal in a 2000 km room"),
    pytest.param(table("door"), "linear", 1e5, r"rate_hz: 100000 Hz outside the allowed range \[1, 1000\] Hz", id="rate 1e5"),
    pytest.param(table("door"), "linear", 1e-9, r"rate_hz: 1e-09 Hz outside the allowed range \[1, 1000\] Hz", id="rate 1e-9"),
    pytest.param({**table("door"), "corridor": [{"vertices": [[10 * __import__("math").cos(k / 318.3), 10 * __import__("math").sin(k / 318.3)] for k in range(2000)]}]},
                 "ocp", 50.0, r"corridor\[0\]\.vertices: 2000 vertices, more than the 64 allowed", id="2000-vertex corridor"),
    pytest.param(_inline_vehicle(v_max=1e-9), "ocp", 50.0, r"vehicle\.limits\.v_max: 1e-09 m/s outside the allowed range \[0\.001, 20\] m/s", id="v_max 1e-9"),
    pytest.param(_inline_vehicle(v_max=1e308), "ocp", 50.0, r"vehicle\.limits\.v_max: 1e\+308 m/s outside the allowed range", id="v_max 1e308"),
    pytest.param(_inline_vehicle(lambda_max=100.0), "ocp", 50.0, r"vehicle\.limits\.lambda_max: 100 outside the allowed range \[1, 2\]", id="lambda_max 100"),
    pytest.param({**table("door"), "limits": {"v_max": 2.0}}, "ocp", 50.0, r"limits\.v_max: 2 is above the vehicle's 0\.5; a request may only tighten", id="request loosens a limit"),
    pytest.param({**table("door"), "start": {"d": [1e300, 0.0]}}, "ocp", 50.0, r"start\.d: \(1e\+300, 0\) is 1e\+300 m from the origin", id="coordinates 1e300"),
    pytest.param({**table("paper_simulation"), "objective": {"minimize": "effort", "duration": 1e7}}, "ocp", 50.0,
                 r"objective\.duration: 1e\+07 s outside \(0, 3600\] s", id="effort duration 1e7"),
]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("request_table, method, rate, match", BOUNDED)
def test_bounded_work_is_refused_up_front_over_the_service(service, request_table, method, rate, match):
    import re

    client, svc, _ = service
    payload = json.dumps({**request_table, "method": method, "rate_hz": rate}).encode()
    t0 = time.monotonic()
    err = only_error(client.get(keys.PLANNER_PLAN, payload=payload, timeout=30))
    assert err.kind == "bad_request" and re.search(match, err.message), err.message
    assert "\n" not in err.message
    assert time.monotonic() - t0 < 10  # refused before any solve (a generous bound for a loaded machine)


@pytest.mark.parametrize("request_table, method, rate, match", BOUNDED)
def test_bounded_work_is_refused_up_front_by_the_cli(tmp_path, capsys, request_table, method, rate, match):
    import re

    spec = tmp_path / "req.json"
    spec.write_text(json.dumps(request_table))
    code = atugv_cli.main(["plan", str(spec), "--method", method, "--rate", str(rate), "-o", str(tmp_path / "p.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert re.search(match.replace("rate_hz", "rate"), err), err
    assert not (tmp_path / "p.json").exists()


def test_deeply_nested_documents_are_refused(tmp_path, capsys):
    spec = tmp_path / "deep.json"
    spec.write_text("[" * 100_000 + "]" * 100_000)
    assert atugv_cli.main(["plan", str(spec)]) == 2
    assert "nested too deeply" in capsys.readouterr().err
    from runtime.wire import WireError, loads

    with pytest.raises(WireError, match="nested too deeply"):
        loads(b"[" * 100_000 + b"]" * 100_000, "request")


def test_a_thousand_cell_chain_vehicle_is_a_clean_error():
    from planner.model.vehicle import vehicle_from_table

    cells = [{"id": i, "powered": True} for i in (1, 2, 3)] + [
        {"id": i, "powered": True, "neighbors": [i - 1, i - 2, i - 3]} for i in range(4, 1001)]
    with pytest.raises(BadInput, match=r"vehicle\.cells: 1000 cells, more than the 400 allowed"):
        vehicle_from_table({"cell_radius": 0.01, "arm_length": 0.5, "boundary": [[0, 0], [10, 0], [5, 8]], "cells": cells})


def test_angles_are_wrapped_so_a_hundred_radians_is_a_short_turn():
    from planner.api import Planner
    from planner.request.parse import request_from_table

    t = table("paper_simulation")
    t["goal"] = {**t["goal"], "sigma_r": 0.707 + 16 * 2 * 3.141592653589793}
    req = request_from_table(t)
    assert req.goal.sigma_r == pytest.approx(0.707)
    t0 = time.perf_counter()
    assert Planner().plan(req).ok
    assert time.perf_counter() - t0 < 30


# ---- the service's queue ---------------------------------------------------------------------
SLOW = PlanQuery(table("door"), "ipopt")  # a fresh worker builds IPOPT's solver first: seconds


@pytest.mark.timeout(120)
@pytest.mark.parametrize("service", [{"max_queue": 2, "max_per_client": 1}], indirect=True)
def test_busy_when_the_queue_or_a_clients_share_is_full(service):
    client, svc, other = service
    slow = client.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt", client="a").to_bytes(), timeout=TIMEOUT)
    wait_until(lambda: svc.in_flight == 1, 10, "the slow query to be admitted")
    # the same client again: its share (1) is full
    err = only_error(client.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear", client="a").to_bytes(), timeout=30))
    assert err.kind == "busy" and "client 'a'" in err.message
    # another client is admitted (queued behind the slow one), and then the queue (2) is full
    queued = other.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear", client="b").to_bytes(), timeout=TIMEOUT)
    wait_until(lambda: svc.in_flight == 2, 10, "the second query to be admitted")
    err = only_error(other.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear", client="c").to_bytes(), timeout=30))
    assert err.kind == "busy" and "--max-queue 2" in err.message
    with pytest.raises(Exception) as raised:  # the client helper raises the typed error
        from runtime.wire import ErrorReply as _E  # noqa: F401
        raise err.to_exception()
    assert type(raised.value).__name__ == "Busy" and raised.value.exit_code == 75
    assert all(r.ok is not None for r in slow) and all(r.ok is not None for r in queued)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("service", [{"workers": 2, "max_queue": 2, "max_per_client": 1}], indirect=True)
def test_a_bad_request_is_answered_at_once_whatever_the_queue(service, caplog):
    """Issue 14: a request with an unknown key is answered bad_request at once — validated in
    the callback, never queued — while two door solves run and fill the queue and the client's
    share. Tolerant of a loaded machine: the reply must come while both solves still run (they
    take seconds), and the service's own time for it (its log line) must be under 1 s."""
    import re

    client, svc, other = service
    a = client.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt", client="a").to_bytes(), timeout=TIMEOUT)
    b = other.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt", client="b").to_bytes(), timeout=TIMEOUT)
    wait_until(lambda: len(svc.solving) == 2, 30, "both door solves to start on their workers")
    full = only_error(other.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear", client="c").to_bytes(), timeout=30))
    assert full.kind == "busy" and "--max-queue 2" in full.message  # the queue is full
    bad = json.dumps({**table("door"), "method": "ipopt", "client": "a", "colour": 1}).encode()
    with caplog.at_level("INFO", logger="atugv.service"):
        t0 = time.monotonic()
        err = only_error(client.get(keys.PLANNER_PLAN, payload=bad, timeout=30))
        took = time.monotonic() - t0
        running = len(svc.solving)
        assert err.kind == "bad_request" and err.message.startswith("request.colour: unknown key"), err.message
        assert running == 2, f"answered after a solve ended ({took:.2f} s): queued behind the solves?"
        line = wait_until(lambda: next((r.getMessage() for r in caplog.records if "unknown key" in r.getMessage()), None), 10,
                          "the service's log line of the bad request")
    served = float(re.search(r": bad_request in ([0-9.]+) s: ", line).group(1))
    assert served < 1.0, line
    assert all(r.ok is not None for r in a) and all(r.ok is not None for r in b)


@pytest.mark.timeout(120)
def test_an_abandoned_query_is_not_solved(service):
    client, svc, _ = service
    slow = client.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt").to_bytes(), timeout=TIMEOUT)
    wait_until(lambda: svc.in_flight == 1, 10, "the slow query")
    # a query whose client gives up after 0.3 s, queued behind the slow solve
    gone = client.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_simulation"), "linear", timeout_s=0.3).to_bytes(), timeout=0.3)
    assert all(r.ok is not None for r in slow)
    wait_until(lambda: svc.abandoned == 1, 30, "the abandoned query to be dropped")
    list(gone)
    from runtime.service.archive import PlanArchive

    with PlanArchive(svc.settings.archive) as archive:
        assert len(archive.ids()) == 1  # only the slow plan: the abandoned one was never solved


@pytest.mark.timeout(120)
@pytest.mark.parametrize("service", [{"workers": 2}], indirect=True)
def test_a_fast_request_is_answered_while_a_slow_one_runs(service):
    client, svc, other = service
    slow = client.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt").to_bytes(), timeout=TIMEOUT)
    wait_until(lambda: sum(svc.solving.values()) == 1, 20, "the slow solve to start")
    t0 = time.monotonic()
    doc = request_plan(other, PlanQuery(table("paper_simulation"), "linear"), timeout=TIMEOUT)
    fast = time.monotonic() - t0
    assert doc["status"] == "optimal"
    assert sum(svc.solving.values()) == 1, "the slow solve should still be running"
    assert fast < 20
    assert all(r.ok is not None for r in slow)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("service", [{"workers": 2}], indirect=True)
def test_a_worker_death_fails_only_its_own_query(service):
    client, svc, other = service
    a = client.get(keys.PLANNER_PLAN, payload=PlanQuery(SLOW.request, "ipopt", client="a").to_bytes(), timeout=120)
    b = other.get(keys.PLANNER_PLAN, payload=PlanQuery(table("corridor_turn"), "ipopt", client="b").to_bytes(), timeout=120)
    wait_until(lambda: len(svc.solving) == 2, 30, "both solves to start on their workers")
    c = other.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_simulation"), "linear", client="c").to_bytes(), timeout=120)
    wait_until(lambda: svc.in_flight == 3, 10, "the third query to be queued")
    victim = sorted(svc.solving)[0]
    os.kill(victim, signal.SIGKILL)
    outcomes = []
    for replies in (a, b, c):
        r = next(iter(replies))
        outcomes.append("ok" if r.ok is not None else decode_plan_reply(r.err.payload.to_bytes()).message)
    died = [o for o in outcomes if o != "ok"]
    assert len(died) == 1 and died[0].startswith("planner worker process died during the solve (exit code -9: SIGKILL"), outcomes
    assert outcomes[2] == "ok"  # the queued one was solved on the new pool
    assert svc.restarts == 1


# ---- service resources ----------------------------------------------------------------------
@pytest.mark.timeout(120)
@pytest.mark.parametrize("service", [{"archive_max_rows": 2}], indirect=True)
def test_archive_quota_keeps_the_newest_plans(service):
    client, svc, _ = service
    ids = []
    for dx in (0.5, 1.0, 1.5):
        t = table("paper_experiment")
        t["goal"] = {"d": [dx, 0.0]}
        ids.append(request_plan(client, PlanQuery(t, "linear"), timeout=TIMEOUT)["id"])
    from runtime.service.archive import PlanArchive

    with PlanArchive(svc.settings.archive) as archive:
        assert archive.ids() == ids[1:]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("service", [{"max_reply_bytes": 10_000}], indirect=True)
def test_reply_size_cap(service):
    client, svc, _ = service
    err = only_error(client.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear").to_bytes(), timeout=30))
    assert err.kind == "failed" and "more than the reply limit of 10000 bytes (atugv serve --max-reply-bytes" in err.message


@pytest.mark.timeout(120)
def test_worker_memory_stays_bounded_over_requests_that_differ_in_limits(service):
    client, svc, _ = service
    (pid,) = svc.worker_pids

    def rss_mb() -> float:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmRSS")

    request_plan(client, PlanQuery(table("door"), "ocp"), timeout=TIMEOUT)  # imports and first-use caches
    before = rss_mb()
    for k in range(20):
        t = table("door")
        t["limits"] = {"v_max": 0.5 - 0.01 * k}
        assert request_plan(client, PlanQuery(t, "ocp"), timeout=TIMEOUT)["status"] == "optimal"
    grew = rss_mb() - before
    assert grew < 60, f"worker RSS grew by {grew:.0f} MB over 20 requests"


def test_ipopt_solver_cache_is_bounded_lru():
    cache = SolverCache(maxsize=2)
    cache["a"], cache["b"] = 1, 2
    assert cache["a"] == 1  # a is now the most recent
    cache["c"] = 3
    assert "b" not in cache and "a" in cache and "c" in cache and len(cache) == 2


# ---- safe Zenoh defaults ----------------------------------------------------------------------
def test_an_insecure_listener_beyond_loopback_refuses_to_start():
    with pytest.raises(BadInput, match=r"zenoh: listening on tcp/0\.0\.0\.0:\d+ without TLS and authentication would let anyone"):
        with open_session(ZenohSettings(listen=(f"tcp/0.0.0.0:{free_port()}",))):
            pass
    # the check itself, without opening anything: --insecure accepts it (with a warning)
    check_exposure(ZenohSettings(listen=("tcp/192.0.2.1:7447",)).to_config(), insecure=True)
    with pytest.raises(BadInput, match=r"zenoh endpoint 'foo': expected PROTOCOL/HOST:PORT"):
        check_exposure(ZenohSettings(listen=("foo",)).to_config(), insecure=False)


@pytest.mark.parametrize("name", ["peer_loopback", "router", "client"])
def test_every_plain_shipped_configuration_stays_on_loopback(name):
    import zenoh

    check_exposure(zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / f"{name}.json5")), insecure=False)


@pytest.mark.timeout(60)
def test_serve_on_a_public_address_without_tls_exits_2():
    out = subprocess.run([sys.executable, "-m", "atugv_cli", "serve", "--archive", ":memory:", "--listen", f"tcp/0.0.0.0:{free_port()}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=50)
    assert out.returncode == 2
    assert "without TLS and authentication" in out.stderr and "Traceback" not in out.stderr


# ---- clean errors from the CLI ----------------------------------------------------------------
@pytest.mark.parametrize("flags, match", [
    (["--rate", "inf"], r"rate: must be a finite number of Hz, got inf"),
    (["--rate", "nan"], r"rate: must be a finite number of Hz, got nan"),
    (["--method", "linear", "--duration", "nan"], r"duration: nan s outside \(0, 3600\] s"),
])
def test_bad_numeric_flags_are_one_line_errors(capsys, flags, match):
    import re

    code = atugv_cli.main(["plan", str(SCENARIOS / "paper_experiment.toml"), *flags])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and re.search(match, err), err


def test_outputs_that_are_not_regular_files_are_refused(tmp_path, capsys):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    code = atugv_cli.main(["plan", str(SCENARIOS / "paper_experiment.toml"), "--method", "linear", "-o", str(fifo)])
    assert code == 2 and "exists and is not a regular file" in capsys.readouterr().err
    assert fifo.exists() and not fifo.is_file()  # left alone, never replaced by a file
    # a folder is a batch's output (issue 24): the plan goes into it under the request's name
    code = atugv_cli.main(["plan", str(SCENARIOS / "paper_experiment.toml"), "--method", "linear", "-o", str(tmp_path)])
    assert code == 0 and (tmp_path / "paper_experiment.json").is_file(), capsys.readouterr().err


def test_an_unwritable_output_or_plot_folder_fails_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "plan.json"
    code = atugv_cli.main(["plan", str(SCENARIOS / "paper_experiment.toml"), "--method", "linear", "-o", str(out),
                           "--plot", "/proc/atugv_no_plots/p"])
    assert code == 2 and "cannot write" in capsys.readouterr().err
    assert not out.exists()  # no half-done run: the plan is not written without its plots
    code = atugv_cli.main(["plan", str(SCENARIOS / "paper_experiment.toml"), "--method", "linear", "-o", "/proc/atugv_plan.json"])
    assert code == 2 and "cannot write" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_verify_into_a_closed_pipe_exits_quietly(tmp_path):
    from planner.api import Planner
    from planner.documents.plan_file import write_plan

    for dx in range(30):
        t = table("paper_experiment")
        t["goal"] = {"d": [0.5 + 0.01 * dx, 0.0]}
        write_plan(tmp_path / f"p{dx:02d}.json", Planner().plan(t, method="linear").plan)
    proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "verify", str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.readline()
    proc.stdout.close()  # `| head -1`
    err = proc.stderr.read().decode()
    assert proc.wait(60) in (0, 1, 141)
    assert "Traceback" not in err and "BrokenPipe" not in err


def test_control_characters_from_a_vehicle_name_are_escaped(tmp_path, capsys):
    v = (ROOT / "configs/vehicles/four_cell.toml").read_text().replace('name = "four_cell"', 'name = "evil\\u001b[2J"')
    path = tmp_path / "evil.toml"
    path.write_text(v)
    code = atugv_cli.main(["agent", "--vehicle", str(path), "--cell", "9"])
    err = capsys.readouterr().err
    assert code == 2 and "\x1b" not in err and "\\x1b[2J" in err


@pytest.mark.timeout(120)
def test_ctrl_c_on_serve_stops_it_without_worker_tracebacks(tmp_path):
    """Ctrl-C in a terminal signals the whole process group: the service and its workers."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "serve", "--workers", "1", "--archive", str(tmp_path / "a.sqlite"),
                             "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            assert wait_for_service(client, 60), "atugv serve never came up"
            assert request_plan(client, PlanQuery(table("paper_experiment"), "linear"), timeout=TIMEOUT)["status"] == "optimal"
            os.killpg(proc.pid, signal.SIGINT)
            assert proc.wait(60) == 0
        err = proc.stderr.read()
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-2000:]
        assert "atugv serve: stopped" in err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
