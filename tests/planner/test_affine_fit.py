"""The pose fitted to measured cell positions (planner.model.affine_fit) and start = "current"."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.errors import BadInput
from planner.formats.schema import load_table_file
from planner.model.affine_fit import NotAffine, fit_pose
from planner.model.pose import Pose, pose_positions
from planner.model.vehicle import load_vehicle
from planner.request.parse import MeasuredStartNeeded, request_from_table, wants_current_start, with_start

SEVEN = load_vehicle("seven_cell")
FOUR = load_vehicle("four_cell")
DOOR = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "door.toml"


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


# --- strains beyond the bounds, and start = "current" from a window of noisy poses (issue 21) ---


class FakeCache:
    """The read side of a ``runtime.vehicle.measured_state.MocapCache`` over given poses: {cell: [(t, x, y)]}
    at 100 Hz, received as captured."""

    def __init__(self, poses):
        from runtime.wire import MocapPose

        t0 = min(t for samples in poses.values() for t, _, _ in samples)
        self._h = {c: [(t - t0, MocapPose(t, (x, y), 0.0)) for t, x, y in samples] for c, samples in poses.items()}
        self._now = max(rx for h in self._h.values() for rx, _ in h) + 0.005

    def wait_fresh(self, *args, **kwargs):
        return True

    def latest(self):
        return {c: h[-1] for c, h in self._h.items()}

    def now(self):
        return self._now

    def history(self, cell):
        return list(self._h.get(cell, ()))


def at_rest(vehicle, pose, rng, *, powered_sigma=0.001, payload_sigma=0.007, seconds=2.0):
    """Motion capture of ``vehicle`` at rest at ``pose``: the noise measured on the rig (payload
    cells' values held for two samples)."""
    n = int(100 * seconds) + 5  # a little more than the window, as a cache holds
    t = 1.7e9 + np.arange(n) / 100
    out = {}
    for c, (x, y) in pose_positions(vehicle, pose).items():
        powered = c in vehicle.powered_ids
        sigma, hold = (powered_sigma, 1) if powered else (payload_sigma, 2)
        e = np.repeat(rng.normal(0, sigma, (n // hold + 1, 2)), hold, axis=0)[:n]
        out[c] = [(float(t[k]), x + float(e[k, 0]), y + float(e[k, 1])) for k in range(n)]
    return out


def test_the_reference_shape_at_rest_is_measured_every_time():
    """Issue 21: start = "current" of the vehicle at rest in its reference shape (lambda_max = 1)
    was refused 13 of 13 times (start.lambda1: 1.0018...1.0185 outside the strain bounds): the larger
    singular value of a noisy identity is above 1. Now the strain is clipped within the fit's
    tolerance: 200 of 200 measured, each cell within 1 cm of where it is."""
    from runtime.vehicle.measured_state import MeasureSettings, measure_start

    rng = np.random.default_rng(21)
    table = load_table_file(DOOR)
    start = request_from_table(table).start
    refused_unclipped = 0
    for _ in range(200):
        cache = FakeCache(at_rest(SEVEN, start, rng))
        fit = measure_start(cache, SEVEN, MeasureSettings())
        assert fit.pose.lambda1 <= 1.0 and fit.pose.lambda2 <= 1.0
        assert same_shape(SEVEN, fit.pose, start) < 0.01
        request_from_table(with_start(table, fit.pose))  # a start the planner takes
        raw = measure_start(cache, SEVEN, MeasureSettings(), clip_strains=False)
        try:
            request_from_table(with_start(table, raw.pose))
        except BadInput as exc:
            assert "outside the strain bounds" in str(exc)
            refused_unclipped += 1
    assert refused_unclipped >= 150  # unclipped, even the window means mostly fit lambda1 > 1 (168 of 200 here)


def test_strains_beyond_the_fits_tolerance_are_refused_naming_the_strain():
    rng = np.random.default_rng(22)
    noisy = {c: (x + rng.normal(0, 0.001), y + rng.normal(0, 0.001))
             for c, (x, y) in pose_positions(SEVEN, Pose(1.01, 1.0, 0.0, 0.0, (0.0, 0.0))).items()}
    fit = fit_pose(SEVEN, noisy, clip_strains=True)  # 1 % stretched: cells within 2 cm of the clipped pose
    assert fit.pose.lambda1 == 1.0 and set(fit.clipped) == {"lambda1"} and fit.clipped["lambda1"] > 1.005
    assert fit.worst[1] < 0.05
    stretched = pose_positions(SEVEN, Pose(1.04, 1.0, 0.0, 0.0, (0.0, 0.0)))  # 4 %: 7 cm at the outer cells
    with pytest.raises(NotAffine, match=r"lambda1: the fitted 1\.0400 is outside the strain bounds \[lambda_min = 0\.6928, "
                                        r"lambda_max = 1\] by more than the fit's tolerance: clipped into them, cell \d would be "
                                        r"0\.0\d\d m from its measured position \(limit 0\.05 m\)"):
        fit_pose(SEVEN, stretched, clip_strains=True)
    squeezed = pose_positions(SEVEN, Pose(1.0, 0.6, 0.0, 0.0, (0.0, 0.0)))  # below lambda_min = 0.6928
    with pytest.raises(NotAffine, match=r"lambda2: the fitted 0\.6000 is outside the strain bounds"):
        fit_pose(SEVEN, squeezed, clip_strains=True)
    assert fit_pose(SEVEN, stretched).pose.lambda1 == pytest.approx(1.04)  # without clip_strains: the plain fit


def test_the_residual_limit_grows_by_each_cells_noise_allowance():
    measured = _moved(SEVEN, 5, 0.067)  # cell 5 pushed 6.7 cm: 5.3 cm from the best fit
    res = fit_pose(SEVEN, measured, max_residual_m=1.0).residuals[5]
    assert 0.05 < res < 0.06
    with pytest.raises(NotAffine, match=r"cell 5: 0\.05\d m from the best affine fit .*\(limit 0\.05 m\)"):
        fit_pose(SEVEN, measured)
    fit_pose(SEVEN, measured, noise_m={5: 0.01})
    with pytest.raises(NotAffine, match=r"\(limit 0\.051 m = 0\.05 m \+ 1\.0 mm of measurement noise\)"):
        fit_pose(SEVEN, measured, noise_m={5: 0.001})
