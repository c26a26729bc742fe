"""Affine kinematics: polar-decomposition round trips, one math for numpy and CasADi, and the
safety theorem (both strains >= lambda_min keep cells apart)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.model.kinematics import (
    Mat2,
    casadi_backend,
    cell_positions,
    coordinates_series,
    elbow_angles,
    polar_coordinates,
    q_matrix,
    singular_values,
)
from planner.model.vehicle import load_vehicle, subdivided_vehicle

strain = st.floats(0.2, 1.5)
angle = st.floats(-3.0, 3.0)


@settings(max_examples=200, deadline=None)
@given(strain, strain, angle, st.floats(-1.5, 1.5))
def test_polar_round_trip_reproduces_q(l1, l2, sr, sd):
    m = q_matrix(l1, l2, sr, sd)
    back = polar_coordinates(*m)
    assert np.allclose(q_matrix(*back), m, atol=1e-12)
    assert back[0] >= back[1]
    assert math.isclose(back[0], max(l1, l2), rel_tol=1e-9)
    assert math.isclose(back[1], min(l1, l2), rel_tol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.2, 1.5), angle, st.floats(-1.5, 1.5))
def test_polar_round_trip_with_equal_strains(lam, sr, sd):
    back = polar_coordinates(*q_matrix(lam, lam, sr, sd))
    assert back[0] == pytest.approx(lam) and back[1] == pytest.approx(lam)
    assert back[3] == 0.0  # sigma_d is undetermined: reported as 0
    assert math.remainder(back[2] - sr, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_canonical_coordinates_round_trip_exactly():
    q = np.array([0.9, 0.8, 0.707, 0.3])
    assert np.allclose(polar_coordinates(*q_matrix(*q)), q)


def test_series_keeps_requested_branch_and_is_continuous():
    t = np.linspace(0, 1, 101)
    # lambda1 < lambda2 with sigma_r crossing pi: the branch of the start is kept, no jumps
    l1, l2 = 0.8 + 0 * t, 0.9 + 0 * t
    sr, sd = 3.0 + 0.4 * t, 0.2 + 0.1 * t
    m = q_matrix(l1, l2, sr, sd)
    q = coordinates_series(m, 0 * t, 0 * t, start=np.array([0.8, 0.9, 3.0, 0.2, 0, 0]))
    assert np.allclose(q[:, 0], l1) and np.allclose(q[:, 1], l2)
    assert np.allclose(q[:, 2], sr) and np.allclose(q[:, 3], sd)


def test_numpy_and_casadi_forms_agree():
    import casadi as ca

    x = ca.SX.sym("x", 4)
    m = q_matrix(x[0], x[1], x[2], x[3], casadi_backend())
    s1, s2 = singular_values(m, casadi_backend())
    f = ca.Function("f", [x], [ca.vertcat(*m, s1, s2)])
    q = [0.9, 0.75, 0.4, -0.3]
    num = q_matrix(*q)
    out = np.array(f(q)).ravel()
    assert np.allclose(out[:4], num)
    assert np.allclose(out[4:], singular_values(Mat2(*num)))


@pytest.mark.parametrize("vehicle", [load_vehicle("seven_cell"), load_vehicle("four_cell"), subdivided_vehicle(3)], ids=lambda v: v.name)
@settings(max_examples=150, deadline=None)
@given(u=st.floats(0.0, 1.0), w=st.floats(0.0, 1.0), sr=angle, sd=angle)
def test_strains_above_lambda_min_never_overlap(vehicle, u, w, sr, sd):
    lo = vehicle.lambda_min
    l1 = lo + u * (1.5 - lo)
    l2 = lo + w * (1.5 - lo)
    pts = cell_positions(q_matrix(l1, l2, sr, sd), np.array(0.0), np.array(0.0), vehicle.reference)
    diff = pts[:, None, :] - pts[None, :, :]
    dist = np.sqrt((diff**2).sum(-1)) + np.eye(len(pts)) * 1e9
    assert dist.min() >= 2 * vehicle.cell_radius * (1 - 1e-12)


def test_just_below_lambda_min_can_overlap():
    v = load_vehicle("seven_cell")
    lo = v.lambda_min * 0.98
    worst = min(
        np.min(np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 9)
        for sr in np.linspace(0, math.pi, 13)
        for pts in [cell_positions(q_matrix(lo, lo, sr, 0.0), np.array(0.0), np.array(0.0), v.reference)]
    )
    assert worst < 2 * v.cell_radius  # the bound is tight for this vehicle


def test_elbow_angle_of_straight_arms_is_pi():
    assert elbow_angles(2.0, 1.0) == pytest.approx(math.pi)
    assert elbow_angles(math.sqrt(2.0), 1.0) == pytest.approx(math.pi / 2)
