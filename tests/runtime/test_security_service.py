"""The planner service's limits, over real Zenoh sessions on loopback: a request longer than
``max_request_bytes`` is refused before it is parsed, a solve longer than ``max_solve_s`` is
stopped (its worker killed, the pool rebuilt) and answered ``failed``; the service keeps serving."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from conftest import free_port, only_error
from conftest import scenario_table as table

from planner.errors import BadInput, SolverFailure
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.service.server import PlannerService, ServiceSettings
from runtime.wire import PlanQuery
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"






@pytest.fixture()
def service_pair(tmp_path, request):
    """(client session, service) with the settings given by ``request.param`` (a dict)."""
    port = free_port()
    extra = getattr(request, "param", {})
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server:
        with open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
            settings = ServiceSettings(archive=tmp_path / "plans.sqlite", workers=1, **extra)
            with PlannerService(server, settings) as service:
                assert wait_for_service(client, 10.0), "service token not seen"
                yield client, service


@pytest.mark.timeout(60)
@pytest.mark.parametrize("service_pair", [{"max_request_bytes": 4096}], indirect=True)
def test_oversized_request_refused_before_parsing(service_pair):
    client, service = service_pair
    small = PlanQuery(table("paper_experiment"), "linear").to_bytes()
    assert len(small) < 4096
    # padding inside a valid request, and a payload that is not even JSON: both are refused by
    # size alone (the message names the limit, not a field)
    padded = json.dumps({**table("paper_experiment"), "method": "linear", "pad": "x" * 5000}).encode()
    for payload in (padded, b"\xff" * 100_000):
        err = only_error(client.get(keys.PLANNER_PLAN, payload=payload, timeout=30))
        assert err.kind == "bad_request"
        assert err.message == (f"request: {len(payload)} bytes is more than the limit of 4096 bytes "
                               "(atugv serve --max-request-bytes)")
        with pytest.raises(BadInput):
            raise err.to_exception()
    # a request under the limit is still served
    doc = request_plan(client, PlanQuery(table("paper_experiment"), "linear"), timeout=30)
    assert doc["status"] == "optimal"
    assert service.in_flight == 0


@pytest.mark.timeout(60)
def test_default_request_limit_is_far_above_a_124_cell_vehicle(service_pair):
    """The default limit (1 MiB) leaves room: the largest vehicle's resolved table (124 cells,
    every cell's neighbours, arms and reference) is a small fraction of it."""
    from planner.model.vehicle import subdivided_vehicle
    from runtime.service.server import DEFAULT_MAX_REQUEST_BYTES

    _, service = service_pair
    assert service.settings.max_request_bytes == DEFAULT_MAX_REQUEST_BYTES == 1 << 20
    vehicle = subdivided_vehicle(5)
    assert len(vehicle.ids) == 124
    size = len(PlanQuery({**table("paper_experiment"), "vehicle": vehicle.to_dict()}, "linear").to_bytes())
    assert size < DEFAULT_MAX_REQUEST_BYTES / 10, size


@pytest.mark.timeout(120)
# worker_nice 0: this is about the kill and the recovery, and a niced worker on a loaded machine
# takes more than the 0.3 s limit for any solve (as it should: it yields to real-time work)
@pytest.mark.parametrize("service_pair", [{"max_solve_s": 0.3, "worker_nice": 0}], indirect=True)
def test_solve_time_limit_kills_the_solve_and_the_service_recovers(service_pair):
    client, service = service_pair
    pids_before = service.worker_pids
    t0 = time.monotonic()
    # IPOPT alone on the door: its solver build in a fresh worker (about 1 s, never under
    # 0.3 s) is the part that the planner's own time limit cannot interrupt; the service's
    # kill must stop it
    with pytest.raises(SolverFailure, match=r"^solve time limit 0.3 s exceeded \(atugv serve --max-solve-s\)"):
        request_plan(client, PlanQuery(table("door"), "ipopt"), timeout=60)
    elapsed = time.monotonic() - t0
    assert elapsed < 5.0, f"the limit did not stop the solve in time ({elapsed:.1f} s)"
    assert service.time_limit_kills == 1
    # the pool was rebuilt with new workers and serves the next request
    # a small answer (linear, 20 Hz) to stay well inside 0.3 s when loaded
    doc = request_plan(client, PlanQuery(table("paper_experiment"), "linear", 20.0), timeout=60)
    assert doc["status"] == "optimal"
    assert service.restarts == 1
    assert service.worker_pids and not (service.worker_pids & pids_before)
    assert service.in_flight == 0


@pytest.mark.timeout(30)
@pytest.mark.parametrize("kwargs, match", [
    ({"max_request_bytes": 0}, r"--max-request-bytes: must be an integer >= 1, got 0"),
    ({"max_request_bytes": 1.5}, r"--max-request-bytes: must be an integer >= 1, got 1\.5"),
    ({"max_solve_s": 0}, r"--max-solve-s: must be a finite number > 0 \(s\), got 0"),
    ({"max_solve_s": float("inf")}, r"--max-solve-s: must be a finite number > 0 \(s\), got inf"),
    ({"max_solve_s": float("nan")}, r"--max-solve-s: must be a finite number > 0 \(s\), got nan"),
])
def test_limit_settings_validated(kwargs, match):
    with pytest.raises(BadInput, match=match):
        ServiceSettings(archive=":memory:", **kwargs)
