"""Mutation tests: from a valid plan of each scenario break one thing, consistently, and the
verifier flags exactly that check, at the right cell or link and time.

Cases ``linear-*`` use the paper baseline (always run). Cases ``ocp-*`` plan every shipped
scenario with the default optimal-control planner.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import shapely
from test_verify_support import (
    LINEAR_SCENARIOS,
    SCENARIOS,
    plan_scenario,
    positions,
    set_everywhere,
    slowed,
    sped_up_segment,
    speeds,
    squeeze_target,
    squeezed,
    vehicle_of,
)

from planner.verification import verify_document

CASES = [pytest.param(("linear", s), id=f"linear-{s}") for s in LINEAR_SCENARIOS] + [
    pytest.param(("ocp", s), id=f"ocp-{s}") for s in SCENARIOS
]


class PlanCache:
    """Plans built once per test session: the time-optimal plan and a copy slowed down by 3
    (kinematic slack for mutations that change the motion)."""

    def __init__(self, solve) -> None:
        self._solve = solve  # the session's shared scenario_plan fixture
        self._plans: dict[tuple[str, str, str], dict] = {}

    def get(self, method: str, scenario: str, kind: str = "base") -> dict:
        key = (method, scenario, kind)
        if key not in self._plans:
            if kind == "base":
                result = self._solve(scenario, method)
                assert result.plan is not None, f"{scenario}/{method}: {result.status} {result.message}"
                self._plans[key] = result.plan
            else:
                self._plans[key] = slowed(self.get(method, scenario), 3.0)
        return copy.deepcopy(self._plans[key])


@pytest.fixture(scope="session")
def plans(scenario_plan) -> PlanCache:
    return PlanCache(scenario_plan)


@pytest.fixture(params=CASES)
def case(request, plans):
    method, scenario = request.param
    return plans, method, scenario


def _times(doc) -> np.ndarray:
    return np.asarray(doc["samples"]["t"], dtype=float)


def _only(report, name: str):
    assert report.failed_checks == (name,), [c.to_dict() for c in report.checks if c.failed]
    check = report.check(name)
    # issue 25: the message (the verify table's line) names the place and time the JSON report has
    if check.where:
        assert check.where in check.message, check.to_dict()
    if check.time is not None:
        assert f"t = {check.time:.3f} s" in check.message, check.to_dict()
    return check


@pytest.mark.timeout(600)
@pytest.mark.parametrize("kind", ["base", "slow"])
def test_base_plans_are_valid(case, kind):
    plans, method, scenario = case
    report = verify_document(plans.get(method, scenario, kind))
    assert report.passed, [c.to_dict() for c in report.checks if not c.passed]
    assert {c.name for c in report.checks if c.passed} >= {"speed", "corridor", "strain", "goal"}


@pytest.mark.timeout(600)
def test_cell_pushed_into_a_wall(case):
    """Move the corridor wall nearest to any cell inward, into that cell's disk."""
    plans, method, scenario = case
    doc = plans.get(method, scenario)
    ids = list(doc["samples"]["cells"])
    r = doc["vehicle"]["cell_radius"]
    pos = positions(doc, ids)  # (T, N, 2)
    regions = [shapely.Polygon(reg["vertices"]) for reg in doc["corridor"]]
    free = shapely.union_all(regions)
    flat = pos.reshape(-1, 2)
    clear = shapely.distance(free.boundary, shapely.points(flat))  # oracle on the samples
    k = int(np.argmin(clear))
    k_t, k_c = divmod(k, len(ids))
    near = shapely.get_coordinates(shapely.shortest_line(shapely.Point(flat[k]), free.boundary))[1]
    # the region edges holding the nearest boundary point (several when edges of consecutive
    # regions are collinear there); move each inward along its normal
    edges = []
    for ri, reg in enumerate(doc["corridor"]):
        v = np.asarray(reg["vertices"], dtype=float)
        for e in range(len(v)):
            a, b = v[e], v[(e + 1) % len(v)]
            edges.append((shapely.distance(shapely.LineString([a, b]), shapely.Point(near)), ri, e))
    closest = min(dd for dd, _, _ in edges)
    inward = flat[k] - near
    inward /= np.linalg.norm(inward)
    push = clear[k] - r + 0.05  # leaves a clearance of r - 0.05
    corridor = copy.deepcopy(doc["corridor"])
    for dd, ri, e in edges:
        if dd > closest + 1e-9:
            continue
        v = np.asarray(corridor[ri]["vertices"], dtype=float)
        v[e] += push * inward
        v[(e + 1) % len(v)] += push * inward
        corridor[ri]["vertices"] = v.tolist()
    set_everywhere(doc, "corridor", corridor)

    check = _only(verify_document(doc), "corridor")
    assert check.worst == pytest.approx(r - 0.05, abs=2e-3)
    # the reported cell and time are where the (moved) wall is closest (ties allowed)
    cid = check.where.split()[1]
    t = _times(doc)
    mutated = shapely.union_all([shapely.Polygon(reg["vertices"]) for reg in corridor])
    j = int(np.argmin(np.abs(t - check.time)))
    at_report = shapely.distance(mutated.boundary, shapely.Point(pos[j, ids.index(cid)]))
    assert at_report == pytest.approx(check.worst, abs=3e-3)
    per_cell = np.sort(clear.reshape(len(t), len(ids)).min(axis=0))
    if per_cell[1] - per_cell[0] > 1e-3:  # one cell is clearly the closest one
        assert cid == ids[k_c]
    else:  # a tie between cells: the reported one is one of the tied
        tied = [ids[c] for c in np.flatnonzero(clear.reshape(len(t), len(ids)).min(axis=0) <= per_cell[0] + 1e-3)]
        assert cid in tied


@pytest.mark.timeout(600)
def test_segment_sped_up_past_v_max(case):
    plans, method, scenario = case
    doc = plans.get(method, scenario)
    t = _times(doc)
    sp = speeds(doc)
    # a time-optimal plan is at a_max right up to where it reaches v_max: centre the speed-up
    # where the plan coasts near its top speed, so that only the speed limit is crossed. The
    # speed-up is 5 % past v_max at the plan's top speed (the planner keeps a headroom below
    # v_max); it scales the plan's acceleration by (1 + eps)^2 and adds about eps v 2 pi / w.
    acc = np.linalg.norm(np.stack([np.asarray(x, float) for x in doc["samples"]["cell_acceleration"].values()], axis=1), axis=-1).max(axis=1)
    a_max = doc["limits"]["a_max"]
    v_max = doc["limits"]["v_max"]
    eps = 1.05 * v_max / float(sp.max()) - 1.0
    k, width = int(np.argmax(sp.max(axis=1))), 0.0
    top = np.flatnonzero(sp.max(axis=1) >= 0.99 * sp.max())  # at (about) the top speed, widest window first
    for cand in sorted(top, key=lambda c: -min(t[c], t[-1] - t[c])):
        w = min(3.0, 0.6 * min(t[cand], t[-1] - t[cand]))
        window = np.abs(t - t[cand]) <= w / 2
        added = eps * float(sp.max()) * 2 * np.pi / max(w, 1e-9)
        if w > 0.5 and acc[window].max() * (1 + eps) ** 2 + added <= 0.95 * a_max:
            k, width = int(cand), w
            break
    else:
        width = min(3.0, 0.6 * min(t[k], t[-1] - t[k]))
    mutated = sped_up_segment(doc, t[k], width, eps)
    check = _only(verify_document(mutated), "speed")
    assert check.worst > v_max and check.limit == v_max
    assert abs(check.time - t[k]) <= width / 2
    fast_cell = list(doc["samples"]["cells"])[int(np.argmax(sp[k]))]
    assert check.where == f"cell {fast_cell}" or check.worst == pytest.approx(sp.max() * (1 + eps), rel=0.02)


@pytest.mark.timeout(600)
def test_strain_squeezed_below_lambda_min(case):
    plans, method, scenario = case
    doc = plans.get(method, scenario, "slow")
    vehicle = vehicle_of(doc)
    t = _times(doc)
    q = np.asarray(doc["samples"]["q"], dtype=float)
    # squeeze away from the ends and from the walls (a changed shape must not touch them),
    # where the plan is most squeezed already
    pos = positions(doc)
    free = shapely.union_all([shapely.Polygon(reg["vertices"]) for reg in doc["corridor"]])
    clear = shapely.distance(free.boundary, shapely.points(pos.reshape(-1, 2))).reshape(pos.shape[:2]).min(axis=1)
    roomy = clear > vehicle.cell_radius + 0.25
    ok = roomy & (t > 0.15 * t[-1]) & (t < 0.85 * t[-1])
    if not ok.any():
        # a plan that is tight all along (corridor_turn): give it a roomy corridor, consistently
        # everywhere, so that the squeeze can only fail the strain check
        lo, hi = pos.reshape(-1, 2).min(axis=0) - 3.0, pos.reshape(-1, 2).max(axis=0) + 3.0
        set_everywhere(doc, "corridor", [{"vertices": [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]}])
        free = shapely.box(lo[0], lo[1], hi[0], hi[1])
        clear = shapely.distance(free.boundary, shapely.points(pos.reshape(-1, 2))).reshape(pos.shape[:2]).min(axis=1)
        roomy = clear > vehicle.cell_radius + 0.25
        ok = roomy & (t > 0.15 * t[-1]) & (t < 0.85 * t[-1])
    assert ok.any(), "no roomy stretch in this plan"
    tight = t[~roomy]
    room = np.abs(t[:, None] - tight[None, :]).min(axis=1) if len(tight) else np.full(len(t), np.inf)
    wide = ok & (room >= 0.08 * t[-1])  # a window of at least 0.13 T fits between walls
    cand = wide if wide.any() else ok & (room == room[ok].max())
    k = int(np.flatnonzero(cand)[np.argmin(np.minimum(q[cand, 0], q[cand, 1]))])
    width = min(0.25 * t[-1], 1.6 * room[k], 2 * t[k], 2 * (t[-1] - t[k]))
    lam_low = vehicle.lambda_min - 0.004
    target = squeeze_target(vehicle, q[k], lam_low)
    mutated = squeezed(doc, t[k], width, target)
    check = _only(verify_document(mutated), "strain")
    assert check.worst == pytest.approx(lam_low, abs=1e-6)
    assert check.limit == pytest.approx(vehicle.lambda_min)
    assert check.where == "smaller strain"
    assert abs(check.time - t[k]) <= 0.03


@pytest.mark.timeout(600)
def test_elbow_bent_past_its_limit(case):
    """Lengthen the arms of the link that shortens most, so its elbow closes below the minimum
    while its reference configuration stays valid."""
    plans, method, scenario = case
    doc = plans.get(method, scenario)
    ids = list(doc["samples"]["cells"])
    pos = positions(doc, ids)
    r = doc["vehicle"]["cell_radius"]
    lim = doc["limits"]
    s_min = math.sin(math.radians(lim["elbow_min_deg"]) / 2)
    cells = {c["id"]: c for c in doc["vehicle"]["cells"]}
    best = None
    for c in doc["vehicle"]["cells"]:
        for n in c["neighbors"]:
            d = np.linalg.norm(pos[:, ids.index(str(c["id"]))] - pos[:, ids.index(str(n))], axis=-1)
            ref = np.linalg.norm(np.subtract(c["reference"], cells[n]["reference"]))
            if best is None or d.min() / ref < best[0]:
                best = (d.min() / ref, c["id"], n, d, ref)
    ratio, cid, nid, d, ref = best
    assert ratio < 0.99, "no link shortens during this plan"
    reach = (d.min() / (2 * s_min) + ref / (2 * s_min)) / 2  # between the plan's and the reference's
    for table in (doc["vehicle"], doc["request"]["vehicle"]):
        cell = next(c for c in table["cells"] if c["id"] == cid)
        j = cell["neighbors"].index(nid)
        cell["arm_lengths"][j] = reach - r
    check = _only(verify_document(doc), "elbow_angle")
    assert check.where == f"link {cid}-{nid}"
    assert check.worst < lim["elbow_min_deg"] and check.limit == lim["elbow_min_deg"]
    expected = math.degrees(2 * math.asin(d.min() / (2 * reach)))
    assert check.worst <= expected + 1e-6  # midpoints may close it a hair more
    j = int(np.argmin(np.abs(_times(doc) - check.time)))
    assert math.degrees(2 * math.asin(d[j] / (2 * reach))) == pytest.approx(check.worst, abs=0.05)


@pytest.mark.timeout(600)
def test_goal_shifted(case):
    plans, method, scenario = case
    doc = plans.get(method, scenario)
    goal = copy.deepcopy(doc["goal"])
    goal["d"] = [goal["d"][0] + 0.01, goal["d"][1]]
    set_everywhere(doc, "goal", goal)
    check = _only(verify_document(doc), "goal")
    assert check.worst == pytest.approx(0.01, abs=1e-4)
    assert check.time == pytest.approx(doc["duration"])


@pytest.mark.timeout(600)
def test_one_cell_disagrees_with_q(case):
    plans, method, scenario = case
    doc = plans.get(method, scenario, "slow")
    ids = list(doc["samples"]["cells"])
    cid = ids[-1]
    k = len(doc["samples"]["t"]) // 2
    x, y = doc["samples"]["cells"][cid][k]
    doc["samples"]["cells"][cid][k] = [x + 2e-5, y]
    check = _only(verify_document(doc), "positions_match_q")
    assert check.where == f"cell {cid}"
    assert check.time == pytest.approx(doc["samples"]["t"][k])
    assert check.worst == pytest.approx(2e-5, rel=1e-3)


@pytest.mark.timeout(600)
def test_sample_dropped(case):
    plans, method, scenario = case
    doc = plans.get(method, scenario)
    s = doc["samples"]
    k = len(s["t"]) // 3
    t_next = s["t"][k + 1]
    for key in ("t", "q"):
        del s[key][k]
    for key in ("cells", "cell_velocity", "cell_acceleration", "elbows", "elbow_rates"):
        for series in s[key].values():
            del series[k]
    check = _only(verify_document(doc), "time_axis")
    assert check.where == f"sample {k}"
    assert check.time == pytest.approx(t_next)
    assert check.worst == pytest.approx(1 / s["rate_hz"], rel=1e-6)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("scenario", LINEAR_SCENARIOS)
def test_baseline_with_too_short_duration_fails_on_speed(scenario, plans):
    fastest = plans.get("linear", scenario)["solver"]["t_f_fastest"]
    doc = plan_scenario(scenario, "linear", duration=0.8 * fastest)
    report = verify_document(doc)
    assert not report.passed
    assert "speed" in report.failed_checks
    assert report.check("speed").worst > doc["limits"]["v_max"]
    geometric = ("cell_distance", "strain", "corridor", "elbow_angle", "start", "goal", "positions_match_q", "time_axis")
    assert not set(report.failed_checks) & set(geometric)


def test_the_verify_table_names_the_cell_and_time_of_positions_match_q(plans, tmp_path, capsys):
    """Issue 25: the table's positions_match_q line named no cell or time (the JSON report did)."""
    import json

    import atugv_cli

    doc = plans.get("linear", LINEAR_SCENARIOS[0], "slow")
    cid = list(doc["samples"]["cells"])[-1]
    k = len(doc["samples"]["t"]) // 2
    x, y = doc["samples"]["cells"][cid][k]
    doc["samples"]["cells"][cid][k] = [x + 2e-5, y]
    path = tmp_path / "bent.json"
    path.write_text(json.dumps(doc))
    assert atugv_cli.main(["verify", str(path)]) == 1
    (line,) = [ln.strip() for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("positions_match_q:")]
    t = doc["samples"]["t"][k]
    assert line == f"positions_match_q: largest |p_i - (Q(q) a_i + d)| = 2e-05 m at t = {t:.3f} s, cell {cid} (exceeds 1e-06 m)"
