"""Replays the corpus of inputs that once broke an input surface (tests/regressions/).

- ``plans/*.json``: edits applied to a verified plan (paper_experiment, linear, 10 Hz) that
  crashed the streamer's checks with a TypeError/ValueError before they were hardened; each
  must now be a ``BadInput`` naming the field (``expect``).
- ``atheris/<target>/*.bin``: inputs saved by scripts/fuzz_atheris.py, replayed through the same
  target function (which asserts the surface's contract itself).
"""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import pytest

from planner.errors import BadInput

ROOT = Path(__file__).resolve().parents[2]
CORPUS = ROOT / "tests" / "regressions"
PLAN_CASES = sorted((CORPUS / "plans").glob("*.json"))
ATHERIS_CASES = sorted((CORPUS / "atheris").glob("*/*.bin"))


@pytest.fixture(scope="module")
def verified_plan() -> dict:
    from planner.api import Planner
    from planner.request.parse import load_request
    from planner.verification import verify_document

    req = load_request(ROOT / "configs" / "scenarios" / "paper_experiment.toml")
    doc = Planner().plan(req, method="linear", rate_hz=10.0).plan
    doc["verification"] = verify_document(doc, req).to_dict()
    return doc


def apply_edits(doc: dict, edits: list) -> dict:
    out = copy.deepcopy(doc)
    for path, value in edits:
        node = out
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return out


def test_corpus_is_there():
    assert len(PLAN_CASES) >= 6


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", PLAN_CASES, ids=lambda p: p.stem)
def test_plan_regression(verified_plan, case, tmp_path):
    from planner.documents.plan_document import read_plan
    from planner.verification import verify_file
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.streamer import Streamer

    spec = json.loads(case.read_text())
    doc = apply_edits(verified_plan, spec["edits"])
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(doc))
    assert verify_file(path).to_dict()["passed"] is False
    with pytest.raises(BadInput):  # the streamer's own verification refuses it first
        Streamer(None, read_plan(path), StreamSettings(verify=True))
    with pytest.raises(BadInput) as err:  # and past it, the schedule builder still never crashes
        Streamer(None, read_plan(path), StreamSettings(verify=False))
    assert spec["expect"] in str(err.value)


def _atheris_targets():
    spec = importlib.util.spec_from_file_location("fuzz_atheris", ROOT / "scripts" / "fuzz_atheris.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.TARGETS


@pytest.mark.timeout(60)
@pytest.mark.skipif(not ATHERIS_CASES, reason="no atheris findings in the corpus")
@pytest.mark.parametrize("case", ATHERIS_CASES, ids=lambda p: f"{p.parent.name}-{p.stem[:10]}")
def test_atheris_regression(case):
    _atheris_targets()[case.parent.name](case.read_bytes())


@pytest.mark.timeout(60)
def test_atheris_targets_accept_their_seeds():
    """The script's targets run here without atheris (so a saved finding can be replayed)."""
    spec = importlib.util.spec_from_file_location("fuzz_atheris", ROOT / "scripts" / "fuzz_atheris.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, seeds in mod.SEEDS.items():
        for seed in seeds:
            mod.TARGETS[name](seed)


QUERY_CASES = sorted((CORPUS / "queries").glob("*.json"))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", QUERY_CASES, ids=lambda p: p.stem)
def test_query_regression(case):
    """Through the service's path: PlanQuery, the planner, the one error-reply mapping."""
    from planner.api import Planner
    from planner.errors import AtugvError
    from planner.formats.schema import load_table_file
    from runtime.service.intake import validate_query
    from runtime.wire import ErrorReply

    spec = json.loads(case.read_text())
    table = {**load_table_file(ROOT / "configs" / "scenarios" / f"{spec['base']}.toml"), **spec["set"]}
    with pytest.raises(AtugvError) as err:
        valid = validate_query(json.dumps(table).encode())  # what the service checks before queueing
        Planner().plan(valid.request.parsed(), method="linear")  # what its worker does
    reply = ErrorReply.from_exception(err.value)
    assert reply.kind == spec["expect_kind"]
    assert "\n" not in reply.message and spec["expect"] in reply.message
