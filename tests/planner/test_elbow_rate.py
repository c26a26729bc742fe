"""The elbow rate in the convex planner: a converged plan touches the true bound (issue 23)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.api import Planner
from planner.errors import BadInput
from planner.model.vehicle import load_vehicle
from planner.request.parse import request_from_table
from planner.solvers import conic_constraints as K
from planner.solvers.conic import Cone
from planner.solvers.solve import lower_bound
from planner.solvers.sparse_rows import SparseRows


def _room(vehicle: str, goal: dict, rate: float, headroom: float) -> dict:
    return {"vehicle": load_vehicle(vehicle).to_table(), "limits": {"elbow_rate_max": rate, "headroom": headroom}, "goal": goal,
            "corridor": [{"vertices": [[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]}]}


def _largest_rate(plan: dict) -> float:
    return max(float(np.abs(np.asarray(v, float)).max()) for v in plan["samples"]["elbow_rates"].values())


ELBOW_BOUND = [
    ("four_cell", {"lambda1": 1.0, "lambda2": 0.7, "sigma_r": 1.0, "sigma_d": 0.0, "d": [0.3, 0.3]}, 0.0),
    ("four_cell", {"lambda1": 0.7, "lambda2": 0.7, "sigma_r": 2.5, "d": [0.5, 0.5]}, 0.05),
    ("seven_cell", {"lambda1": 0.8, "lambda2": 0.8, "sigma_r": 1.5, "d": [0.5, 0.5]}, 0.0),
]


@pytest.mark.parametrize("vehicle,goal,headroom", ELBOW_BOUND)
def test_converged_plan_touches_the_elbow_rate_bound_and_verifies(vehicle, goal, headroom):
    """Open-room reshape with rotation, elbows at 0.2 rad/s: the plan's largest elbow rate is
    within 2 % of the limit it was planned to (the fixed spectral restriction stayed under 60 %
    of it), the independent verifier passes it, and it is no shorter than the lower bound. (The
    seven-cell case needs every link direction linearized once the spectral bound on those not
    linearized is approached: with that bound active it stopped at 97.8 %.)"""
    rate = 0.2
    table = _room(vehicle, goal, rate, headroom)
    result = Planner().plan(table)
    assert result.ok, result.message
    plan = result.plan
    assert plan["verification"]["passed"]
    assert "elbow_rate" in plan["active_constraints"]
    planned = rate * (1 - headroom)
    largest = _largest_rate(plan)
    assert planned * 0.98 <= largest <= rate * (1 + 1e-6), (largest, planned)
    assert plan["duration"] >= lower_bound(request_from_table(table))


def test_the_fixed_restriction_was_far_from_the_bound():
    """The same request under the vehicle's own 1 rad/s plans nearly as fast: the rotation
    alone does not slow the plan (it did with the spectral norm of dQ/ds)."""
    vehicle, goal, _ = ELBOW_BOUND[1]
    slow = Planner().plan(_room(vehicle, goal, 0.5, 0.05)).plan
    fast = Planner().plan(_room(vehicle, goal, 1.0, 0.05)).plan
    assert slow["duration"] <= fast["duration"] * 1.01


def _linearized(a_r: np.ndarray, b_r: np.ndarray, rho: float, cap: float, limit: float, T_hi: float):
    """The restriction on a one-point map: variables (a channels Q11..d2, b channels, T, y, q)."""
    nv = 15
    pos = K.PointMap(np.arange(6)[None, :, None], np.ones((1, 6, 1)), nv)
    vel = K.PointMap((6 + np.arange(6))[None, :, None], np.ones((1, 6, 1)), nv)
    d = K.RateDirection((1.0, 0.0), rho, cap)
    return K.elbow_rate_linearized("elbow_rate", pos, vel, [d], a_r[None, None, :], b_r[None, None, :], np.array([13, 14]),
                                   np.array([12]), np.array([T_hi]), limit)


def _holds(blocks, z: np.ndarray) -> bool:
    for b in blocks:
        s = b.F @ z + b.g
        if b.kind is Cone.NONNEG and (s < -1e-9).any():
            return False
        if b.kind is Cone.SOC:
            c = s.reshape(-1, b.dim)
            if (c[:, 0] - np.linalg.norm(c[:, 1:], axis=1) < -1e-9).any():
                return False
    return True


def _point(a: np.ndarray, b: np.ndarray, T: float, y: float, q: float) -> np.ndarray:
    """Q = [[a0, *], [a1, *]] so that Q (1, 0) = a; likewise dQ/ds with b."""
    z = np.zeros(15)
    z[[0, 2]] = a
    z[[6, 8]] = b
    z[12:15] = T, y, q
    return z


def _aux(blocks, a, b, a_r, b_r) -> tuple[float, float]:
    """The smallest auxiliaries: y = |a - a_r|, q from the rotated cone's coefficients."""
    y = float(np.linalg.norm(a - a_r))
    Fq = blocks[2].F.toarray()
    c1, c2 = Fq[1, 0] / 2, Fq[3, 6] / 2
    return y, float(c1**2 * np.sum((a - a_r) ** 2) + c2**2 * np.sum((b - b_r) ** 2))


def test_linearized_rate_is_an_inner_restriction_and_exact_at_its_reference():
    """Property: wherever the restriction holds, the true elbow rate |d theta/dt| is at most the
    limit; at the reference itself it holds exactly when the true rate does."""
    rng = np.random.default_rng(23)
    rho, cap, limit = 0.577, 0.577 * 2 * math.sin(math.radians(170) / 2), 0.5
    checked = 0
    for _ in range(3000):
        s_r = rng.uniform(0.3, cap)
        a_r = s_r * np.array([math.cos(t := rng.uniform(-math.pi, math.pi)), math.sin(t)])
        b_r = rng.normal(size=2) * 0.5
        a = a_r + rng.normal(size=2) * rng.choice([0.0, 0.02, 0.2])
        b = b_r + rng.normal(size=2) * rng.choice([0.0, 0.05, 0.5])
        s = float(np.linalg.norm(a))
        if not 0.05 < s <= cap:
            continue
        T = rng.uniform(1.0, 10.0)
        blocks = _linearized(a_r, b_r, rho, cap, limit, T_hi=T * rng.uniform(1.0, 2.0))
        y, q = _aux(blocks, a, b, a_r, b_r)
        true_rate = abs(a @ b) / s / T / math.sqrt(rho**2 - s**2 / 4)
        if _holds(blocks, _point(a, b, T, y, q)):
            checked += 1
            assert true_rate <= limit * (1 + 1e-9), (a, b, a_r, b_r, T)
    assert checked > 300
    # exact at the reference: a rate just under the limit is admitted, just over it is not
    a_r = np.array([0.6, 0.3])
    e = a_r / np.linalg.norm(a_r)
    s_r = float(np.linalg.norm(a_r))
    T = 4.0
    for factor, admitted in ((0.999, True), (1.001, False)):
        b_r = e * factor * limit * T * math.sqrt(rho**2 - s_r**2 / 4) + np.array([-e[1], e[0]]) * 0.7  # plus a rotation
        blocks = _linearized(a_r, b_r, rho, cap, limit, T_hi=T)
        assert _holds(blocks, _point(a_r, b_r, T, 0.0, 0.0)) is admitted


def test_rotation_removed_map_cancels_a_pure_rotation():
    """dQ/ds - omega J Q vanishes for Q = R(omega s): its spectral norm no longer counts rotation."""
    psi, omega = 0.7, 1.3
    Q = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    dQ = omega * np.array([[-math.sin(psi), -math.cos(psi)], [math.cos(psi), -math.sin(psi)]])
    pos = K.PointMap(np.arange(6)[None, :, None], np.ones((1, 6, 1)), 12)
    vel = K.PointMap((6 + np.arange(6))[None, :, None], np.ones((1, 6, 1)), 12)
    M = K.rotation_removed(vel, pos, np.array([omega]))
    z = np.concatenate([Q.ravel(), [0, 0], dQ.ravel(), [0, 0]])
    assert np.allclose(M.matrix() @ z, 0.0, atol=1e-12)
    with pytest.raises(BadInput, match="rotation rates"):
        K.rotation_removed(vel, pos, np.array([1.0, 2.0]))
    assert isinstance(M.matrix(), SparseRows)


@pytest.mark.parametrize("bad,match", [
    ({"ref_a": np.zeros((2, 1, 2))}, "references must be"),
    ({"aux": np.array([13])}, "2 auxiliary variables"),
    ({"limit": 0.0}, "must be a positive"),
])
def test_linearized_rate_rejects_bad_input(bad, match):
    pos = K.PointMap(np.arange(6)[None, :, None], np.ones((1, 6, 1)), 15)
    vel = K.PointMap((6 + np.arange(6))[None, :, None], np.ones((1, 6, 1)), 15)
    args = {"ref_a": np.ones((1, 1, 2)), "aux": np.array([13, 14]), "limit": 0.5}
    args.update(bad)
    with pytest.raises(BadInput, match=match):
        K.elbow_rate_linearized("elbow_rate", pos, vel, [K.RateDirection((1.0, 0.0), 0.5, 0.9)], args["ref_a"], np.ones((1, 1, 2)),
                                args["aux"], np.array([12]), np.array([1.0]), args["limit"])


def test_lower_bound_counts_the_elbow_angle_change():
    """A reshape in place, elbows at 0.05 rad/s: the bound is the largest elbow angle change
    over the rate limit (the cells barely move), and the plan is no shorter."""
    table = _room("four_cell", {"lambda1": 0.75, "lambda2": 0.75, "sigma_r": 0.0, "d": [0.0, 0.0]}, 0.05, 0.05)
    req = request_from_table(table)
    v = req.vehicle
    ref = {c.id: np.array(c.reference) for c in v.cells}
    change = 0.0
    for link in v.links:
        n = float(np.linalg.norm(ref[link.cell] - ref[link.neighbor]))
        reach = link.reach(v.cell_radius)
        change = max(change, abs(2 * math.asin(0.75 * n / (2 * reach)) - 2 * math.asin(n / (2 * reach))))
    lb = lower_bound(req)
    assert lb == pytest.approx(change / 0.05)
    plan = Planner().plan(table).plan
    assert plan["verification"]["passed"] and plan["duration"] >= lb
