"""Unit tests of the verifier: unreadable documents, structure checks, request override,
goal matching, report serialization, and properties of its own geometry."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_verify_support import plan_scenario, scenario_path, set_everywhere

from planner.errors import BadInput
from planner.model.kinematics import polar_coordinates, q_matrix
from planner.request.parse import load_request
from planner.verification import CHECK_NAMES, VerificationStatus, verify_document, verify_file
from planner.verification import geometry as geo


@pytest.fixture(scope="module")
def plan() -> dict:
    return plan_scenario("paper_simulation", "linear")


def _failed(report):
    return [c.to_dict() for c in report.checks if c.failed]


def test_valid_plan_passes_every_check(plan):
    report = verify_document(plan)
    assert report.status is VerificationStatus.PASSED
    assert [c.name for c in report.checks] == list(CHECK_NAMES)
    assert all(c.passed for c in report.checks)
    assert report.plan_id == plan["id"]


def test_report_is_compact_json(plan):
    out = verify_document(plan).to_dict()
    text = json.dumps(out, allow_nan=False)
    assert len(text) < 6000
    assert out["status"] == "passed" and out["failed"] == []
    speed = next(c for c in out["checks"] if c["name"] == "speed")
    assert set(speed) >= {"worst", "limit", "time", "where", "unit"}


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(schema="atugv.plan/0"), "schema: expected 'atugv.plan/1'"),
        (lambda d: d.pop("samples"), "samples: required"),
        (lambda d: d["samples"].pop("q"), r"samples\.q: required"),
        (lambda d: d.pop("corridor"), "corridor: required"),
        (lambda d: d.update(corridor=[]), "corridor: expected a non-empty list"),
        (lambda d: d["corridor"][0].update(vertices=[[0, 0], [1, 0]]), r"corridor\[0\]\.vertices: need at least 3"),
        (lambda d: d["goal"].update(speed=1.0), r"goal: unknown keys \['speed'\]"),
        (lambda d: d["goal"].pop("lambda2"), "goal: lambda1 and lambda2 go together"),
        (lambda d: d["start"].update(d=[0.0]), r"start\.d: expected \[d1, d2\]"),
        (lambda d: d.update(duration="long"), "duration: expected a number"),
        (lambda d: d["vehicle"].update(cell_radius=-1.0), "cell_radius"),
        (lambda d: d["limits"].update(v_max="fast"), r"limits\.v_max"),
        (lambda d: d["vehicle"]["cells"][4]["neighbors"].__setitem__(0, 99), "unknown cell 99"),
    ],
)
def test_unreadable_documents(plan, mutate, match):
    doc = copy.deepcopy(plan)
    mutate(doc)
    report = verify_document(doc)
    assert report.status is VerificationStatus.UNREADABLE
    assert report.checks == ()
    import re

    assert re.search(match, report.reason), report.reason
    assert json.dumps(report.to_dict())


@pytest.mark.parametrize(
    "mutate, check, match",
    [
        (lambda s: s["q"].pop(), "shapes", r"samples\.q: \d+ rows for \d+ times"),
        (lambda s: s["cells"]["3"][5].append(0.0), "shapes", r"samples\.cells\[3\]: not a rectangular|shape"),
        (lambda s: s["cells"].pop("7"), "shapes", "but the vehicle has"),
        (lambda s: s["elbows"].pop("5-1"), "shapes", r"samples\.elbows: keys"),
        (lambda s: s["cells"]["2"][9].__setitem__(0, "x"), "shapes", "not a rectangular array of numbers"),
        (lambda s: s["q"][7].__setitem__(4, float("nan")), "finite", r"samples\.q: non-finite value at sample 7"),
        (lambda s: s.update(rate_hz=0), "shapes", "rate_hz: must be > 0"),
    ],
)
def test_structure_failures_skip_the_rest(plan, mutate, check, match):
    doc = copy.deepcopy(plan)
    mutate(doc["samples"])
    report = verify_document(doc)
    assert report.status is VerificationStatus.FAILED
    assert report.failed_checks == (check,)
    import re

    assert re.search(match, report.check(check).message), report.check(check).message
    later = CHECK_NAMES[CHECK_NAMES.index(check) + 1:]
    assert all(report.check(n).skipped for n in later)


def test_time_going_backwards_skips_rate_checks(plan):
    doc = copy.deepcopy(plan)
    t = doc["samples"]["t"]
    t[10], t[11] = t[11], t[10]
    report = verify_document(doc)
    assert report.failed_checks == ("time_axis",)
    assert report.check("speed").skipped


def test_request_overrides_embedded_copies(plan):
    """A request with a smaller room: the plan's embedded corridor passes, the request's fails."""
    request = load_request(scenario_path("paper_simulation")).to_dict()
    request["corridor"] = [{"vertices": [[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]]}]
    assert verify_document(plan).passed
    report = verify_document(plan, request)
    assert report.failed_checks == ("corridor",)
    assert report.check("corridor").worst < 0.2


def test_request_with_other_goal_fails_goal(plan):
    request = load_request(scenario_path("paper_simulation")).to_dict()
    request["goal"]["sigma_r"] = 0.8
    assert verify_document(plan, request).failed_checks == ("goal",)


def test_bad_request_is_an_error(plan):
    with pytest.raises(BadInput, match="corridor"):
        verify_document(plan, {"vehicle": "seven_cell", "corridor": []})


def test_goal_with_swapped_strains_is_the_same_goal(plan):
    doc = copy.deepcopy(plan)
    goal = dict(doc["goal"])
    goal.update(lambda1=goal["lambda2"], lambda2=goal["lambda1"], sigma_d=goal["sigma_d"] + math.pi / 2)
    set_everywhere(doc, "goal", goal)
    assert verify_document(doc).passed
    goal["sigma_d"] += 0.05
    set_everywhere(doc, "goal", goal)
    assert verify_document(doc).failed_checks == ("goal",)


@pytest.mark.parametrize("free", [("d",), ("sigma_r",), ("sigma_d",), ("lambda1", "lambda2", "sigma_d"), ("lambda1", "lambda2", "sigma_d", "sigma_r", "d")])
def test_free_goal_keys_are_free(plan, free):
    doc = copy.deepcopy(plan)
    goal = {k: v for k, v in doc["goal"].items() if k not in free}
    # move every kept key off, then fix the free one to a wrong value: only kept keys matter
    set_everywhere(doc, "goal", goal)
    assert verify_document(doc).passed
    if "d" in goal:
        goal["d"] = [goal["d"][0], goal["d"][1] + 0.01]
        set_everywhere(doc, "goal", goal)
        assert verify_document(doc).failed_checks == ("goal",)


def test_start_mismatch(plan):
    doc = copy.deepcopy(plan)
    set_everywhere(doc, "start", {**doc["start"], "sigma_r": 0.01})
    check = verify_document(doc).check("start")
    assert not check.passed and check.time == 0.0
    assert check.worst == pytest.approx(0.01 * math.hypot(1.5, 0.866025), rel=1e-3)


def test_moving_start_fails_rest_at_ends(plan):
    """A plan that starts with 2 cm/s (decaying smoothly, |a| <= 0.04 m/s^2) is not at rest."""
    doc = copy.deepcopy(plan)
    t = np.asarray(doc["samples"]["t"])
    shift = 0.01 * (1 - np.exp(-t / 0.5))  # velocity 0.02 exp(-t / 0.5) m/s
    for cid, series in doc["samples"]["cells"].items():
        arr = np.asarray(series)
        arr[:, 0] += shift
        doc["samples"]["cells"][cid] = arr.tolist()
    for row, dx in zip(doc["samples"]["q"], shift, strict=True):
        row[4] += dx
    goal = doc["goal"]
    set_everywhere(doc, "goal", {**goal, "d": [goal["d"][0] + shift[-1], goal["d"][1]]})
    report = verify_document(doc)
    assert report.failed_checks == ("rest_at_ends",)
    check = report.check("rest_at_ends")
    assert check.time == 0.0 and check.worst == pytest.approx(0.02, rel=0.03)


def test_verify_file_unreadable(tmp_path, plan):
    cases = {
        "missing.json": None,
        "truncated.json": json.dumps(plan)[:1000].encode(),
        "random.json": bytes(range(256)) * 4,
        "list.json": b"[1, 2, 3]",
        "empty.json": b"",
    }
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        report = verify_file(tmp_path / name)
        assert report.status is VerificationStatus.UNREADABLE, name
        assert report.reason and report.path == str(tmp_path / name)
    assert "cannot read" in verify_file(tmp_path / "missing.json").reason
    assert "not JSON" in verify_file(tmp_path / "truncated.json").reason
    assert "not a plan" in verify_file(tmp_path / "list.json").reason


# Properties of the verifier's own geometry -----------------------------------------------
coords = st.tuples(
    st.floats(0.3, 2.0), st.floats(0.3, 2.0), st.floats(-3.0, 3.0), st.floats(-1.5, 1.5)
)


@settings(max_examples=60, deadline=None)
@given(coords)
def test_q_matches_the_planner_kinematics_and_its_strains(c):
    m = geo.q_from_coordinates(*c)
    ref = q_matrix(*c)
    assert np.allclose(m.reshape(4), list(ref), atol=1e-12)
    s1, s2, det = geo.singular_values(m)
    assert s1 == pytest.approx(max(c[0], c[1]), abs=1e-9)
    assert s2 == pytest.approx(min(c[0], c[1]), abs=1e-9)
    r, u = geo.polar(m)
    assert np.allclose(r @ u, m) and np.allclose(u, u.T)
    lam1, lam2, sr, sd = polar_coordinates(*m.reshape(4))
    assert np.allclose(geo.rotation(sr), r, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.01, 1.0), min_size=5, max_size=12), st.lists(st.floats(-2, 2), min_size=4, max_size=4))
def test_midpoints_are_exact_for_cubics(steps, coef):
    t = np.concatenate([[0.0], np.cumsum(steps)])
    f = lambda x: coef[0] + coef[1] * x + coef[2] * x**2 + coef[3] * x**3
    vals, times = geo.with_midpoints(f(t)[:, None], t)
    inner = slice(3, len(times) - 3)  # the end intervals are quadratic
    assert np.allclose(vals[inner, 0], f(times[inner]), atol=1e-8 * (1 + np.abs(f(times[inner]))).max())
    assert np.allclose(vals[0::2, 0], f(t))


@settings(max_examples=40, deadline=None)
@given(coords, st.tuples(st.floats(-5, 5), st.floats(-5, 5)))
def test_affine_fit_recovers_q_and_d(c, d):
    ref = np.array([[-1.5, -0.87], [1.5, -0.87], [0.0, 1.73], [0.0, 0.0], [0.1, -0.5]])
    m = geo.q_from_coordinates(*c)
    pts = ref @ m.T + np.asarray(d)
    qf, df = geo.fit_affine(pts, ref)
    assert np.allclose(qf, m, atol=1e-9) and np.allclose(df, d, atol=1e-9)
