"""The binary sibling of ``atugv.plan/1`` (MessagePack, float64 tables): round trip through the
one typed reader and the verifier, atomic writes, and a broken file named in one line."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

import atugv_cli
from planner.documents.plan_document import is_binary_plan, plan_from_binary, read_plan
from planner.documents.plan_file import plan_binary_bytes, plan_id, write_plan
from planner.errors import BadInput
from planner.verification import verify_file


@pytest.fixture(scope="module")
def plan(request):
    scenario_plan = request.getfixturevalue("scenario_plan")
    return scenario_plan("paper_simulation", "linear").plan


def test_the_binary_file_reads_back_as_the_same_document(plan, tmp_path):
    write_plan(tmp_path / "p.json", plan)
    write_plan(tmp_path / "p.msgpack", plan)  # the suffix chooses the binary sibling
    assert is_binary_plan((tmp_path / "p.msgpack").read_bytes())
    assert not is_binary_plan((tmp_path / "p.json").read_bytes())
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p.json", "p.msgpack"]  # no temporary file left
    j, b = read_plan(tmp_path / "p.json"), read_plan(tmp_path / "p.msgpack")
    assert b.id == j.id == plan["id"] == plan_id(b)
    assert b.to_dict() == j.to_dict()
    for c in b.vehicle.ids:
        assert np.array_equal(b.samples.position(c), j.samples.position(c))
    # written again from the typed document (arrays inside): the same document
    again = plan_binary_bytes(b)
    assert plan_from_binary(again).to_dict() == j.to_dict()
    assert len(again) == (tmp_path / "p.msgpack").stat().st_size
    assert (tmp_path / "p.msgpack").stat().st_size < 0.5 * (tmp_path / "p.json").stat().st_size


def test_the_verifier_gives_the_same_report_for_both(plan, tmp_path):
    write_plan(tmp_path / "p.json", plan)
    write_plan(tmp_path / "p.msgpack", plan)
    rj, rb = verify_file(tmp_path / "p.json"), verify_file(tmp_path / "p.msgpack")
    assert rj.passed and rb.passed
    assert [(c.name, c.passed, c.message) for c in rb.checks] == [(c.name, c.passed, c.message) for c in rj.checks]
    assert atugv_cli.main(["verify", str(tmp_path), "--report", str(tmp_path / "r.json")]) == 0
    import json

    report = json.loads((tmp_path / "r.json").read_text())
    assert report["summary"]["plans"] == 2 and report["summary"]["passed"] == 2


def _broken(plan, edit) -> bytes:
    table = msgspec.msgpack.decode(plan_binary_bytes(plan))
    edit(table)
    return msgspec.msgpack.encode(table)


def _cut(table):
    table["samples"]["cells"]["1"] = table["samples"]["cells"]["1"][:-8]


def _short(table):
    table["samples"]["cells"]["1"] = table["samples"]["cells"]["1"][:-16]


def _nan(table):
    t = np.frombuffer(table["samples"]["t"], dtype="<f8").copy()
    t[3] = np.nan
    table["samples"]["t"] = t.tobytes()


@pytest.mark.parametrize("edit, match", [
    (_cut, r"^plan\.samples\.cells\.1: \d+ bytes, not a whole number of rows of 2 float64$"),
    (_short, r"^plan\.samples\.cells\.1: expected \d+ samples \(one per t\), got \d+$"),
    (_nan, r"^plan\.samples\.t: must be finite and strictly increasing$"),
    (lambda t: t["samples"].pop("elbows"), r"^plan\.samples\.elbows: required$"),
    (lambda t: t.update(speed=1), r"^plan\.speed: unknown key"),
    (lambda t: t["samples"].update(t=[0.0, 0.02]), r"^plan\.samples\.t: expected bytes, got array$"),
])
def test_a_broken_binary_plan_is_one_line_naming_the_field(plan, edit, match):
    with pytest.raises(BadInput, match=match):
        plan_from_binary(_broken(plan, edit))


def test_the_verifier_names_a_broken_binary_plan(plan, tmp_path):
    (tmp_path / "cut.msgpack").write_bytes(_broken(plan, _cut))
    rep = verify_file(tmp_path / "cut.msgpack")
    assert not rep.passed and rep.checks[0].name == "shapes" and "samples.cells[1]" in rep.checks[0].message
    (tmp_path / "junk.msgpack").write_bytes(b"\xde\x00\x05garbage")
    rep = verify_file(tmp_path / "junk.msgpack")
    assert rep.status.value == "unreadable" and "binary plan" in rep.reason
    with pytest.raises(BadInput, match=r"junk\.msgpack: plan: "):
        read_plan(tmp_path / "junk.msgpack")
