"""The pose fitted to measured cell positions (planner.affine_fit) and start = "current"."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.affine_fit import NotAffine, fit_pose
from planner.errors import BadInput
from planner.request import MeasuredStartNeeded, Pose, request_from_table, wants_current_start, with_start
from planner.schema import load_table_file
from planner.vehicle import load_vehicle
from runtime.sim import pose_positions

SEVEN = load_vehicle("seven_cell")
FOUR = load_vehicle("four_cell")
DOOR = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "door.toml"


def same_shape(vehicle, a: Pose, b: Pose) -> float:
    pa, pb = pose_positions(vehicle, a), pose_positions(vehicle, b)
    return max(math.dist(pa[c], pb[c]) for c in vehicle.ids)


@settings(max_examples=200, deadline=None)
@given(lam1=st.floats(0.6, 1.4), lam2=st.floats(0.6, 1.4), sr=st.floats(-3.1, 3.1), sd=st.floats(-1.5, 1.5),
       x=st.floats(-20, 20), y=st.floats(-20, 20))
def test_fit_recovers_the_shape_of_exact_positions(lam1, lam2, sr, sd, x, y):
    pose = Pose(lam1, lam2, sr, sd, (x, y))
    fit = fit_pose(SEVEN, pose_positions(SEVEN, pose), near=pose)
    assert fit.worst[1] < 1e-9
    assert same_shape(SEVEN, fit.pose, pose) < 1e-9
    # near the true pose, the coordinates themselves come back (not only the shape)
    if abs(lam1 - lam2) > 1e-3:
        assert fit.pose.vector() == pytest.approx(pose.vector(), abs=1e-7)


def test_fit_of_noisy_positions_reports_each_residual():
    pose = Pose(1.1, 0.9, 0.4, 0.2, (3.0, -1.0))
    rng = np.random.default_rng(1)
    noisy = {c: (x + rng.normal(0, 0.002), y + rng.normal(0, 0.002)) for c, (x, y) in pose_positions(SEVEN, pose).items()}
    fit = fit_pose(SEVEN, noisy, near=pose)
    assert set(fit.residuals) == set(SEVEN.ids) and fit.worst[1] < 0.01
    assert same_shape(SEVEN, fit.pose, pose) < 0.006


def test_near_picks_the_branch_and_the_turn():
    pose = Pose(0.8, 1.2, 0.3 + 2 * math.pi, 0.1, (0.0, 0.0))  # lambda1 < lambda2, sigma_r a turn up
    fit = fit_pose(FOUR, pose_positions(FOUR, pose), near=pose)
    assert fit.pose.vector() == pytest.approx(pose.vector(), abs=1e-7)
    plain = fit_pose(FOUR, pose_positions(FOUR, pose))  # without a hint: lambda1 >= lambda2
    assert plain.pose.lambda1 >= plain.pose.lambda2
    assert same_shape(FOUR, plain.pose, pose) < 1e-9


def _moved(vehicle, cell, dx):
    pts = pose_positions(vehicle, Pose())
    pts[cell] = (pts[cell][0] + dx, pts[cell][1])
    return pts


@pytest.mark.parametrize("measured, match", [
    (_moved(SEVEN, 5, 0.2), r"cell 5: 0\.1\d\d m from the best affine fit .* \(limit 0\.05 m\): the vehicle is not in an affine shape"),
    ({1: (0, 0), 2: (1, 0)}, r"measured cells \[1, 2\]: need at least three"),
    ({1: (0, 0), 2: (1, 0), 9: (0, 1)}, r"measured cell 9: not a cell of vehicle 'seven_cell'"),
    ({1: (0.5, -0.29), 2: (-0.5, -0.29), 3: (0.0, 0.58)}, r"mirrors or collapses the shape"),
    ({1: (0.0, float("nan")), 2: (1, 0), 3: (0, 1)}, r"measured cell 1: position is not finite"),
])
def test_fit_refusals_name_the_cell(measured, match):
    with pytest.raises(NotAffine, match=match):
        fit_pose(SEVEN, measured)


def test_collinear_reference_cells_are_refused():
    # cells 3, 4 and 5 of the seven-cell vehicle lie on its symmetry axis x = 0
    ref = {c.id: c.reference for c in SEVEN.cells}
    assert ref[3][0] == ref[4][0] == ref[5][0] == 0.0
    with pytest.raises(NotAffine, match=r"measured cells \[3, 4, 5\]: their reference positions are collinear"):
        fit_pose(SEVEN, {c: ref[c] for c in (3, 4, 5)})


def test_start_current_in_a_request():
    table = load_table_file(DOOR)
    table["start"] = "current"
    assert wants_current_start(table)
    with pytest.raises(MeasuredStartNeeded, match=r'start: "current" is the measured pose .*\(atugv plan needs a start pose\)'):
        request_from_table(table)
    fitted = with_start(table, Pose(1.0, 1.0, 0.0, 0.0, (-6.0, 0.0)))
    assert request_from_table(fitted).start.translation() == (-6.0, 0.0)
    table["start"] = "now"
    with pytest.raises(BadInput, match=r"request\.start: 'now' is not one of: current, a pose table"):
        request_from_table(table)
