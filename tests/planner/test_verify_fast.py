"""The verifier's pruned checks against the straightforward ones (tests/planner/verify_reference.py,
the checks as they were before the pruning): the same report, field for field (worst values
within 1e-12 relative), on real plans, randomly perturbed plans and tampered ones (a cell moved
into a wall, two cells pushed together, an elbow past its limit, noise, a frozen plan). The
pruned paths are forced on these small plans by their size thresholds."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import shapely
import verify_reference as ref
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from test_verify_support import channels_of, with_channels

from planner.verification import checks as ck
from planner.verification import links, rates, walls
from planner.verification.affine import affine_of
from planner.verification.samples import read_samples
from planner.verification.spec import spec_from_plan

TOL = ck.Tolerances()
TAMPER = ("none", "wall", "pair", "elbow", "noise", "freeze", "squeeze")


@pytest.fixture(scope="session")
def base_plans(scenario_plan) -> dict[str, dict]:
    out = {}
    for name, method in (("door", "ocp"), ("paper_experiment", "linear")):
        result = scenario_plan(name, method)
        assert result.plan is not None, result.message
        out[name] = result.plan
    return out


def reference_checks(spec, s) -> list:
    d = ref.dense(s)
    return [
        ref.check_positions_match_q(spec, s, TOL), ref.check_cell_distance(spec, d, TOL), ref.check_strain(spec, s, TOL, d.stencil),
        ref.check_corridor(spec, d, TOL), ref.check_speed(spec, s, TOL), ref.check_acceleration(spec, s, TOL),
        ref.check_elbow_angle(spec, d, TOL), ref.check_elbow_rate(spec, s, TOL),
    ]


def fast_checks(spec, s, block: int, width: int, rows: int) -> list:
    """The new checks with every pruning on, however small the plan."""
    d = ck.dense(s)
    affine = affine_of(spec.reference, s, d.stencil)
    ratios = links.link_ratios(d.x, d.y, spec.link_i, spec.link_j, spec.link_reach, width=width)
    fastest = rates.fastest_cells(s.cell_major(), s.t, rows=rows)
    rate = links.fastest_elbow(ratios.at_samples, s.t, width=width, clipped=True)
    elbow_rate = ck._upper_at("elbow_rate", *rate, spec.elbow_rate_max, TOL, (s.t[:-1] + s.t[1:]) / 2,
                              [f"link {n}" for n in spec.link_names], "rad/s", "largest elbow rate")
    return [
        ck.check_positions_match_q(spec, s, TOL, affine), ck.check_cell_distance(spec, d, TOL, chunk=16, affine=affine),
        ck.check_strain(spec, s, TOL, d.stencil, affine), ck.check_corridor(spec, d, TOL, block=block, min_points=0),
        ck.check_speed(spec, s, TOL, fastest), ck.check_acceleration(spec, s, TOL, fastest),
        ck.check_elbow_angle(spec, d, TOL, ratios), elbow_rate,
    ]


def assert_same(old, new) -> None:
    for a, b in zip(old, new, strict=True):
        assert a.name == b.name
        assert (a.worst is None) == (b.worst is None)
        if a.worst is not None:
            assert math.isclose(a.worst, b.worst, rel_tol=1e-12, abs_tol=1e-15), (a, b)
        assert (a.passed, a.limit, a.time, a.where, a.unit) == (b.passed, b.limit, b.time, b.where, b.unit), (a, b)
        assert a.message == b.message, (a.message, b.message)


def tampered(doc: dict, kind: str, rng: np.random.Generator) -> dict:
    """A copy of ``doc`` broken one way (positions edited directly, so q no longer matches)."""
    doc = copy.deepcopy(doc)
    cells = doc["samples"]["cells"]
    ids = list(cells)
    pos = {c: np.asarray(cells[c], dtype=float) for c in ids}
    n = len(pos[ids[0]])
    k0 = int(rng.integers(0, n - 1))
    window = slice(k0, min(n, k0 + int(rng.integers(1, 40))))
    a, b = rng.choice(ids, size=2, replace=False)
    if kind == "wall":  # towards and past the nearest wall
        free = shapely.union_all([shapely.Polygon(r["vertices"]) for r in doc["corridor"]])
        p = pos[a][window.start]
        near = np.asarray(shapely.get_coordinates(shapely.shortest_line(shapely.Point(p), free.boundary))[-1])
        pos[a][window] += (near - p) * rng.uniform(0.5, 1.5)
    elif kind == "pair":
        pos[a][window] += (pos[b][window] - pos[a][window]) * rng.uniform(0.3, 0.95)
    elif kind == "elbow":
        pos[a][window] *= 1.0 + rng.uniform(-0.3, 0.3)
    elif kind == "noise":
        scale = 10.0 ** rng.uniform(-6, -2)
        for c in ids:
            pos[c] += rng.normal(scale=scale, size=pos[c].shape)
    elif kind == "freeze":
        for c in ids:
            pos[c][:] = pos[c][0]
    for c in ids:
        cells[c] = pos[c].tolist()
    return doc


def perturbed(doc: dict, rng: np.random.Generator, squeeze: bool) -> dict:
    """The plan's coordinates plus a smooth random wave (consistent cells, q, derived tables)."""
    t = np.asarray(doc["samples"]["t"], dtype=float)
    x = channels_of(doc).copy()
    amp = rng.uniform(0.0, 0.05, size=6)
    freq = rng.uniform(0.05, 1.0, size=6)
    phase = rng.uniform(0, 2 * np.pi, size=6)
    x += amp * np.sin(2 * np.pi * freq * t[:, None] + phase) * np.sin(np.pi * t / t[-1])[:, None]
    if squeeze:
        x[:, 3] *= 1 - 0.4 * np.sin(np.pi * t / t[-1])  # Q22 shrinks: strains, pairs and elbows squeezed
    return with_channels(doc, t, x)


# no shrinking: an example costs up to 0.2 s, shrinking a failure would take minutes; the failing
# example is printed as found
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
          phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(st.sampled_from(["door", "paper_experiment"]), st.sampled_from(TAMPER), st.integers(0, 2**31 - 1),
       st.integers(1, 40), st.integers(2, 300), st.integers(1, 9))
def test_pruned_checks_report_what_the_straightforward_ones_do(base_plans, name, kind, seed, block, width, rows):
    rng = np.random.default_rng(seed)
    doc = base_plans[name]
    if seed % 2 or kind == "squeeze":
        doc = perturbed(doc, rng, squeeze=kind == "squeeze")
    if kind not in ("none", "squeeze"):
        doc = tampered(doc, kind, rng)
    spec = spec_from_plan(doc)
    s, shapes = read_samples(doc, spec)
    assert s is not None, shapes.message
    assert_same(reference_checks(spec, s), fast_checks(spec, s, block, width, rows))


def test_the_full_report_is_the_reference_one(base_plans):
    """verify_document (default thresholds) on every base plan, and on a squeezed one."""
    from planner.verification import verify_document

    rng = np.random.default_rng(7)
    for doc in (*base_plans.values(), perturbed(base_plans["door"], rng, squeeze=True)):
        spec = spec_from_plan(doc)
        s, _ = read_samples(doc, spec)
        report = verify_document(doc)
        got = [report.check(n) for n in ("positions_match_q", "cell_distance", "strain", "corridor", "speed", "acceleration",
                                         "elbow_angle", "elbow_rate")]
        assert_same(reference_checks(spec, s), got)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans())
def test_the_half_plane_depth_is_a_lower_bound_of_the_clearance(seed, clockwise):
    """g(p) <= the clearance of p in the union of random convex regions wherever g(p) > 0, equal
    for points of a single region; a non-convex region is refused."""
    rng = np.random.default_rng(seed)
    regions = []
    for _ in range(int(rng.integers(1, 4))):
        hull = shapely.MultiPoint(rng.uniform(-3, 3, size=(8, 2))).convex_hull
        v = np.asarray(hull.exterior.coords)[:-1]
        regions.append(v[::-1] if clockwise else v)
    planes = walls.half_planes(tuple(regions))
    assert planes is not None
    free = shapely.union_all([shapely.Polygon(v) for v in regions])
    p = rng.uniform(-3.5, 3.5, size=(400, 2))
    g = walls.depth_bound(planes, p[:, 0], p[:, 1])
    inside = shapely.contains_xy(free, p[:, 0], p[:, 1])
    clear = np.where(inside, shapely.distance(free.boundary, shapely.points(p)), -1.0)
    assert (g[g > 0] <= clear[g > 0] + 1e-12).all()
    if len(regions) == 1:
        assert np.allclose(g[inside], clear[inside], atol=1e-12)
    ell = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    assert walls.half_planes((regions[0], ell)) is None
