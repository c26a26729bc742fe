"""Fast plan I/O: the msgspec writer, the verifier's array reader, and plans written before them.

``tests/regressions/old_plans/door_5hz.json`` was written by the previous writer (``json.dumps``,
commit e203160): it must read, hash and verify exactly as before.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_verify_support import plan_scenario

from planner.documents.plan_document import PlanDocument, read_plan
from planner.documents.plan_file import plan_bytes, plan_id, samples_as_lists, write_plan
from planner.verification import verify_document, verify_file
from planner.verification.read import _fast, load_plan_bytes

OLD = Path(__file__).parents[1] / "regressions" / "old_plans" / "door_5hz.json"


def _report(rep) -> dict:
    out = rep.to_dict()
    out.pop("path", None)
    return out


@pytest.fixture(scope="module")
def plan() -> dict:
    return plan_scenario("paper_simulation", "linear")


def test_a_plan_written_by_the_old_writer_reads_hashes_and_verifies_the_same(tmp_path):
    old_bytes = OLD.read_bytes()
    table = json.loads(old_bytes)
    assert plan_id(table) == table["id"] == "c4acc45871406b0d"
    doc = read_plan(OLD)
    assert plan_id(doc) == doc.id == table["id"]
    # the same document written again by the new writer: other bytes, the same plan
    again = write_plan(tmp_path / "again.json", doc)
    assert again.read_bytes() != old_bytes
    assert read_plan(again) == doc
    assert json.loads(again.read_bytes()) == table
    assert plan_id(read_plan(again)) == table["id"]
    old_report = verify_file(OLD)
    assert old_report.passed
    assert _report(old_report) == _report(verify_file(again)) == _report(verify_document(table))


def test_writer_round_trips_every_number_and_the_id(plan, tmp_path):
    path = write_plan(tmp_path / "p.json", plan)
    back = json.loads(path.read_bytes())
    assert back == json.loads(json.dumps(plan))
    assert plan_id(back) == plan["id"] == read_plan(path).id


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=1, max_size=50))
def test_every_finite_double_is_written_so_that_it_reads_back_bit_for_bit(values):
    a = np.array(values, dtype=float)
    doc = {"samples": {"t": a, "q": np.column_stack([a] * 6)}, "request": {}}
    back = msgspec.json.decode(plan_bytes(doc))
    for key, want in (("t", a), ("q", np.column_stack([a] * 6))):
        got = np.asarray(back["samples"][key], dtype=float)
        assert got.view(np.int64).tolist() == want.view(np.int64).tolist()
    assert plan_id(doc) == plan_id(back)


def test_arrays_and_lists_give_the_same_bytes_and_id(plan):
    arrays = copy.deepcopy(plan)
    arrays["samples"] = {k: (np.asarray(v) if isinstance(v, list) else {kk: np.asarray(vv) for kk, vv in v.items()}
                             if isinstance(v, dict) else v) for k, v in plan["samples"].items()}
    assert plan_bytes(arrays) == plan_bytes(plan)
    assert plan_id(arrays) == plan_id(plan)
    assert samples_as_lists(arrays["samples"]) == plan["samples"]
    assert _report(verify_document(arrays)) == _report(verify_document(plan))


def test_the_fast_reader_takes_a_plan_as_written(plan):
    data = plan_bytes(plan)
    fast = _fast(data)
    assert fast is not None
    assert isinstance(fast["samples"]["cells"]["1"], np.ndarray) and fast["samples"]["cells"]["1"].shape[1] == 2
    assert _report(verify_document(fast)) == _report(verify_document(json.loads(data)))


def _set(path: list, value):
    def mutate(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


def _pop(path: list):
    def mutate(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1])
    return mutate


# broken files: the fast reader gives way to the general one; the report is the same as json.loads'
MUTATIONS = {
    "string among the cells": _set(["samples", "cells", "2", 9, 0], "x"),
    "row of three": _set(["samples", "cells", "3", 5], [0.0, 1.0, 2.0]),
    "q row of five": _set(["samples", "q", 4], [1.0, 1.0, 0.0, 0.0, 0.0]),
    "derived table too short": lambda d: d["samples"]["elbows"]["5-1"].pop(),
    "derived table not a list": _set(["samples", "elbow_rates", "5-1"], 3.0),
    "missing q": _pop(["samples", "q"]),
    "missing corridor": _pop(["corridor"]),
    "start null": _set(["start"], None),
    "duration a string": _set(["duration"], "long"),
    "rate a boolean": _set(["samples", "rate_hz"], True),
    "t with an integer": _set(["samples", "t", 0], 0),
    "other schema": _set(["schema"], "atugv.plan/0"),
    "cell moved": _set(["samples", "cells", "4", 100], [50.0, 50.0]),
    "time not increasing": _set(["samples", "t", 10], 0.0),
}


@pytest.mark.parametrize("name", sorted(MUTATIONS))
def test_broken_files_get_the_same_report_from_either_reader(plan, tmp_path, name):
    doc = copy.deepcopy(plan)
    MUTATIONS[name](doc)
    path = tmp_path / "p.json"
    path.write_bytes(json.dumps(doc).encode())
    assert _report(verify_file(path)) == _report(verify_document(json.loads(path.read_bytes())))


def test_nan_literal_and_not_json(tmp_path, plan):
    text = json.dumps(plan).replace('"rate_hz": 50.0', '"rate_hz": NaN', 1)
    assert "NaN" in text
    path = tmp_path / "nan.json"
    path.write_text(text)
    rep = verify_file(path)
    assert rep.to_dict() == verify_document(json.loads(text), path=str(path)).to_dict()
    assert not rep.passed
    with pytest.raises(ValueError, match="not JSON"):
        load_plan_bytes(b'{"schema": ')


def test_plan_document_arrays(plan):
    doc = PlanDocument.of(plan)
    s = doc.samples
    assert s.coordinates().shape == (len(s.t), 6)
    assert np.array_equal(s.position(3), np.asarray(plan["samples"]["cells"]["3"]))
    assert math.isclose(s.times()[-1], doc.duration)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 14), st.integers(3, 400), st.integers(1, 40), st.integers(0, 2**31 - 1), st.floats(0.001, 0.5))
def test_pruned_closest_pair_is_exactly_the_brute_force_one(cells, samples, block, seed, step):
    from planner.verification.checks import _closest_pair, _closest_pair_all

    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(scale=step, size=(samples, cells, 2)), axis=0) + rng.uniform(-2, 2, size=(1, cells, 2))
    if seed % 3 == 0:
        p[samples // 2] = p[samples // 2 - 1]  # equal distances at two samples: the first is reported
    ii, jj = np.triu_indices(cells, 1)
    assert _closest_pair(p, ii, jj, block, chunk=64) == _closest_pair_all(p, ii, jj, chunk=1 << 30)


def test_cell_distance_pruned_on_a_real_plan(plan):
    from planner.verification import checks as ck
    from planner.verification.samples import read_samples
    from planner.verification.spec import spec_from_plan

    spec = spec_from_plan(plan)
    samples, _ = read_samples(plan, spec)
    dense = ck.dense(samples)
    tol = ck.Tolerances()
    assert ck.check_cell_distance(spec, dense, tol, chunk=100, block=8) == ck.check_cell_distance(spec, dense, tol, chunk=1 << 40)


def test_a_plan_with_sample_arrays_is_the_plan_with_lists():
    """``Planner.plan(sample_arrays=True)`` gives the same plan, its tables as float64 arrays."""
    from planner.api import Planner
    from planner.documents.plan_file import plan_binary_bytes
    from planner.request.parse import load_request

    door = load_request(Path(__file__).parents[2] / "configs/scenarios/door.toml")
    planner = Planner()
    lists = planner.plan(door).plan
    arrays = planner.plan(door, sample_arrays=True).plan
    assert arrays is not None and lists is not None and arrays["id"] == lists["id"]
    assert isinstance(arrays["samples"]["q"], np.ndarray) and arrays["samples"]["q"].dtype == np.float64
    assert samples_as_lists(arrays["samples"]) == lists["samples"]
    as_lists = {**arrays, "samples": samples_as_lists(arrays["samples"])}
    assert plan_binary_bytes(arrays) == plan_binary_bytes(as_lists)



def test_the_lists_of_a_plan_skip_the_young_collections_and_cyclic_garbage_is_still_collected():
    """``samples_as_lists`` leaves what it made in the oldest generation (no young collection
    traverses its lists), a garbage cycle that was young then is still collected by a full
    collection, and objects someone else froze stay frozen."""
    import gc
    import weakref

    class Node:
        pass

    table = {"t": np.zeros(5000), "cells": {"1": np.zeros((5000, 2))}}
    gc.collect()
    node = Node()
    node.me = node
    dead = weakref.ref(node)
    del node  # young cyclic garbage
    lists = samples_as_lists(table)
    assert len(lists["cells"]["1"]) == 5000
    assert gc.get_count()[0] < 1000, "the 5000 lists stayed in the young generation"
    gc.collect(0)
    assert dead() is not None  # the cycle went to the oldest generation too: no young collection frees it
    gc.collect()
    assert dead() is None
    gc.freeze()
    try:
        frozen = gc.get_freeze_count()
        samples_as_lists(table)
        assert gc.get_freeze_count() == frozen  # someone else's frozen objects are left frozen
    finally:
        gc.unfreeze()
