"""The typed plan document: its one reader, its errors, its JSON Schema."""

from __future__ import annotations

import copy
import importlib.util
import json
import math

import numpy as np
import pytest
from conftest import ROOT, SCENARIOS

from planner.documents.plan_document import PlanDocument, PlanStatus, read_plan
from planner.documents.plan_file import plan_id, write_plan
from planner.errors import BadInput


@pytest.fixture(scope="module")
def linear_plans(planner_instance) -> dict[str, dict]:
    """A plan of every shipped scenario (the linear method: a plan of the same format, fast)."""
    from planner.request.parse import load_request

    return {name: planner_instance.plan(load_request(ROOT / "configs" / "scenarios" / f"{name}.toml"), method="linear").plan
            for name in SCENARIOS}


@pytest.fixture()
def plan(linear_plans) -> dict:
    return copy.deepcopy(linear_plans["paper_experiment"])


def test_every_scenario_plan_reads_and_round_trips(linear_plans):
    for name, table in linear_plans.items():
        doc = PlanDocument.of(table)
        assert doc.status is PlanStatus.OPTIMAL and doc.optimal, name
        assert doc.to_dict() == json.loads(json.dumps(table)), name
        assert plan_id(doc) == table["id"], name
        assert doc.vehicle.ids == tuple(c["id"] for c in table["vehicle"]["cells"])
        np.testing.assert_array_equal(doc.samples.coordinates(), np.asarray(table["samples"]["q"]))
        c = doc.vehicle.powered[0]
        np.testing.assert_array_equal(doc.samples.position(c), np.asarray(table["samples"]["cells"][str(c)]))


def test_motorized_links_and_cells(plan):
    doc = PlanDocument.of(plan)
    want = tuple(f"{c['id']}-{j}" for c in plan["vehicle"]["cells"] for j in c["motorized"])
    assert doc.vehicle.motorized_links == want
    assert set(doc.vehicle.powered) | set(doc.vehicle.unpowered) == set(doc.vehicle.ids)


def test_read_plan_file(plan, tmp_path):
    path = write_plan(tmp_path / "p.json", plan)
    doc = read_plan(path)
    assert doc.id == plan["id"]
    assert read_plan(write_plan(tmp_path / "q.json", doc)) == doc  # a typed document writes as it reads


def _edit(plan: dict, path: tuple, value) -> dict:
    out = copy.deepcopy(plan)
    node = out
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


@pytest.mark.parametrize("path, value, match", [
    (("extra",), 1, r"^plan\.extra: unknown key \(allowed: schema, id, status, .*samples, verification, map, start_velocity\)$"),
    (("samples", "extra"), 1, r"^plan\.samples\.extra: unknown key \(allowed: rate_hz, t, q, cells, "),
    (("samples",), KeyError, r"^plan\.samples: required$"),
    (("schema",), "atugv.plan/0", r"^plan\.schema: 'atugv\.plan/0' is not one of: atugv\.plan/1$"),
    (("status",), "great", r"^plan\.status: 'great' is not one of: optimal, infeasible, failed$"),
    (("id",), "", r"^plan\.id: expected str of length >= 1, got ''$"),
    (("duration",), "long", r"^plan\.duration: expected float, got str$"),
    (("vehicle", "cells", 1, "id"), 0, r"^plan\.vehicle\.cells\[1\]\.id: expected int >= 1, got 0$"),
    (("vehicle", "cells", 1, "id"), 1, r"^plan\.vehicle\.cells: cell ids must be unique$"),
    (("vehicle", "cell_radius"), -0.1, r"^plan\.vehicle\.cell_radius: expected float > 0\.0, got -0\.1$"),
    (("corridor", 0, "vertices"), [[0, 0], [1, 0]], r"^plan\.corridor\[0\]\.vertices: expected array of length >= 3$"),
    (("samples", "t", 1), "x", r"^plan\.samples\.t\[1\]: expected float, got str$"),
    (("samples", "t", 1), 0.0, r"^plan\.samples\.t: must be finite and strictly increasing$"),
    (("samples", "q", 0), [1, 1, 0, 0, 0], r"^plan\.samples\.q\[0\]: expected array of length 6, got 5$"),
    (("samples", "cells", "1", 2, 0), math.inf, r"^plan\.samples\.cells\.1: must be finite$"),
    (("samples", "cell_acceleration", "2"), KeyError, r"^plan\.samples\.cell_acceleration: no cell 2$"),
    (("samples", "rate_hz"), 0, r"^plan\.samples\.rate_hz: expected float > 0\.0, got 0$"),
    (("duration",), 1e3, r"^plan\.duration: 1000\.0 s, but the samples span "),
    (("phases", 0, "region"), -1, r"^plan\.phases\[0\]\.region: expected int >= 0, got -1$"),
])
def test_bad_plans_name_the_field(plan, path, value, match):
    with pytest.raises(BadInput, match=match):
        PlanDocument.of(_edit(plan, path, value))


def test_missing_motorized_link(plan):
    link = PlanDocument.of(plan).vehicle.motorized_links[0]
    with pytest.raises(BadInput, match=rf"^plan\.samples\.elbows: no motorized link {link}$"):
        PlanDocument.of(_edit(plan, ("samples", "elbows", link), KeyError))


def test_sample_count_mismatch(plan):
    short = copy.deepcopy(plan)
    n = len(short["samples"]["t"])
    link = next(iter(short["samples"]["elbow_rates"]))
    short["samples"]["elbow_rates"][link] = short["samples"]["elbow_rates"][link][:-1]
    with pytest.raises(BadInput, match=rf"^plan\.samples\.elbow_rates\.{link}: expected {n} samples \(one per t\), got {n - 1}$"):
        PlanDocument.of(short)


@pytest.mark.parametrize("content, match", [
    (b"{", r"p\.json: plan: not valid JSON"),
    (b'{"schema": "atugv.plan/1", "duration": NaN}', r"p\.json: plan: not valid JSON"),
    (b"[]", r"p\.json: plan: expected object, got array"),
    (b'{"schema": "atugv.plan/1"}', r"p\.json: plan\.\w+: required"),
])
def test_read_plan_errors(tmp_path, content, match):
    path = tmp_path / "p.json"
    path.write_bytes(content)
    with pytest.raises(BadInput, match=match):
        read_plan(path)
    with pytest.raises(BadInput, match=r"nope\.json: file not found"):
        read_plan(tmp_path / "nope.json")


def test_control_characters_in_keys_stay_on_one_line(plan):
    with pytest.raises(BadInput) as err:
        PlanDocument.of({**plan, "bad\nkey": 1})
    assert "\n" not in str(err.value) and "bad\\nkey" in str(err.value)


def test_unusable_warm_start_is_reported(planner_instance, plan):
    from planner.request.parse import load_request

    req = load_request(ROOT / "configs" / "scenarios" / "paper_experiment.toml")
    bad = _edit(plan, ("samples", "t"), "soon")
    result = planner_instance.plan(req, method="ocp", warm_start=bad, quality="fast")
    assert result.info["warm_start"] == "unusable, ignored: warm start.samples.t: expected array, got str"


@pytest.mark.parametrize("path, value, match", [
    (("phases",), KeyError, r"^warm start.phases: required$"),
    (("samples",), "soon", r"^warm start.samples: expected object, got str$"),
    (("samples", "q"), KeyError, r"^warm start.samples.q: required$"),
    (("samples", "t"), [0.0, 0.0], r"^warm start.samples.t: must be finite and strictly increasing$"),
    (("samples", "q", 0), [1.0, 1.0, 0.0, 0.0, 0.0], r"^warm start.samples.q\[0\]: expected array of length 6, got 5$"),
    (("samples", "q", 1, 2), float("nan"), r"^warm start.samples.q: must be finite$"),
    (("phases", 0, "t1"), "later", r"^warm start.phases\[0\].t1: expected float, got str$"),
])
def test_what_a_warm_start_reads_is_checked_as_in_the_document(plan, path, value, match):
    """``PlanTrajectory`` reads only phases, times and coordinates, with the document's checks."""
    from planner.documents.plan_document import PlanTrajectory

    view = PlanTrajectory.of(plan, "warm start")
    np.testing.assert_array_equal(view.samples.coordinates(), PlanDocument.of(plan).samples.coordinates())
    with pytest.raises(BadInput, match=match):
        PlanTrajectory.of(_edit(plan, path, value), "warm start")
    PlanTrajectory.of(_edit(plan, ("samples", "cells"), "anything"), "warm start")  # the rest is not read


# --- the JSON Schema ------------------------------------------------------------------------


def _gen_schemas():
    spec = importlib.util.spec_from_file_location("gen_schemas", ROOT / "scripts" / "gen_schemas.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_schema_files_match_the_code():
    gen = _gen_schemas()
    for name, text in gen.rendered().items():
        path = ROOT / "docs" / "schemas" / name
        assert path.exists() and path.read_text() == text, f"{name} is stale: run python scripts/gen_schemas.py"
    assert gen.main(["--check"]) == 0


def test_plan_schema_validates_every_scenario_plan_and_rejects_bad_ones(linear_plans, plan):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((ROOT / "docs" / "schemas" / "plan.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    for name, table in linear_plans.items():
        errors = list(validator.iter_errors(json.loads(json.dumps(table))))
        assert not errors, (name, errors[:1])
    for path, value in [(("extra",), 1), (("samples",), KeyError), (("status",), "great"), (("samples", "t", 1), "x"),
                        (("vehicle", "cells", 1, "id"), 0), (("samples", "q", 0), [1, 1, 0, 0, 0])]:
        assert not validator.is_valid(_edit(plan, path, value)), path


def test_message_schemas_validate_encoded_messages():
    jsonschema = pytest.importorskip("jsonschema")
    from runtime.wire import AgentState, Arm, CellSetpoint, ElbowState, ErrorReply, GatewayState, GatewayStatus, Mode

    samples = {
        "CellSetpoint": CellSetpoint("p", 0, 1.0, (0.0, 1.0), (0.0, 0.0), (0.0, 0.0)),
        "Arm": Arm("p", 2.0),
        "AgentState": AgentState(1.0, 2, Mode.DEADMAN, None, -1, (0.0, 0.0), None, 0, 0),
        "GatewayStatus": GatewayStatus(1.0, GatewayState.HOLD, "setpoints stale", "p"),
        "ElbowState": ElbowState(1.0, {"5-1": 2.0}, True),
        "ErrorReply": ErrorReply("busy", "queue full"),
    }
    for name, msg in samples.items():
        schema = json.loads((ROOT / "docs" / "schemas" / f"message.{name}.schema.json").read_text())
        jsonschema.validate(json.loads(msg.to_bytes()), schema)
    bad = json.loads(samples["CellSetpoint"].to_bytes()) | {"seq": -1}
    schema = json.loads((ROOT / "docs" / "schemas" / "message.CellSetpoint.schema.json").read_text())
    assert not jsonschema.Draft202012Validator(schema).is_valid(bad)


def test_request_and_vehicle_schemas_validate_every_shipped_file_and_reject_bad_ones():
    jsonschema = pytest.importorskip("jsonschema")
    from conftest import scenario_table

    from planner.formats.schema import load_table_file

    request = jsonschema.Draft202012Validator(json.loads((ROOT / "docs" / "schemas" / "request.schema.json").read_text()))
    vehicle = jsonschema.Draft202012Validator(json.loads((ROOT / "docs" / "schemas" / "vehicle.schema.json").read_text()))
    for name in SCENARIOS:
        table = scenario_table(name)
        assert not list(request.iter_errors(table)), name
        for path, value in [(("speed",), 3), (("corridor", 0, "vertices", 0), [0, "x"]), (("objective",), {"minimize": "fun"}),
                            (("start",), {"lambda1": 0}), (("limits",), {"a_max": -0.5})]:
            assert not request.is_valid(_edit(table, path, value)), (name, path)
    for path in sorted((ROOT / "configs" / "vehicles").glob("*.toml")):
        table = load_table_file(path)
        assert not list(vehicle.iter_errors(table)), path.name
        assert not vehicle.is_valid({**table, "colour": "red"})
        assert not vehicle.is_valid(_edit(table, ("cells", 0, "powered"), "yes"))
