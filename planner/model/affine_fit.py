"""The six coordinates that best explain measured cell positions (least squares).

Cell ``i`` of an affine vehicle is at ``p_i = Q a_i + d`` (``a_i``: its reference position).
Given measured positions of at least three cells whose reference positions are not collinear,
``fit_pose`` solves ``[a_i^T 1] [Q^T; d^T] = p_i^T`` in the least-squares sense, splits ``Q``
into (lambda1, lambda2, sigma_r, sigma_d) by polar decomposition and reports each cell's
residual ``|Q a_i + d - p_i|`` (m). A residual above ``max_residual_m`` (plus, per cell, the
allowance for the noise of its measured position, ``noise_m``) means the vehicle is not in an
affine shape (an elbow off its target, a cell pushed aside, a wrong cell id) and the fit is
refused naming the worst cell. With ``clip_strains`` a fitted strain outside the vehicle's
bounds (a vehicle at rest in its reference shape, lambda_max = 1, fits lambda1 = 1.0003 from
the motion capture's noise alone: the larger singular value of a perturbed identity) is
clipped into them when the clipped pose still explains every cell within the same limit;
beyond that the fit is refused naming the strain. Units: m, rad.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from planner.errors import BadInput
from planner.formats.bounds import wrap
from planner.model.kinematics import polar_coordinates, q_matrix
from planner.model.pose import Pose
from planner.model.vehicle import Vehicle

DEFAULT_MAX_RESIDUAL_M = 0.05


class NotAffine(BadInput):
    """The measured cells are not an affine image of the reference shape (exit code 2)."""


@dataclass(frozen=True)
class AffineFit:
    """The fitted pose, each measured cell's residual (m) and the cells used."""

    pose: Pose
    residuals: dict[int, float]
    clipped: dict[str, float] = field(default_factory=dict)  # strain name -> the fitted value before clipping

    @property
    def worst(self) -> tuple[int, float]:
        """(cell, residual m) of the cell farthest from the fit."""
        cell = max(self.residuals, key=lambda c: self.residuals[c])
        return cell, self.residuals[cell]

    def to_dict(self) -> dict[str, object]:
        cell, res = self.worst
        out: dict[str, object] = {"pose": self.pose.to_dict(),
                                  "residuals_m": {str(c): r for c, r in sorted(self.residuals.items())},
                                  "worst_cell": cell, "max_residual_m": res}
        if self.clipped:
            out["clipped"] = dict(self.clipped)
        return out


def fit_pose(vehicle: Vehicle, measured: Mapping[int, tuple[float, float]], *,
             max_residual_m: float = DEFAULT_MAX_RESIDUAL_M, near: Pose | None = None,
             noise_m: Mapping[int, float] | None = None, clip_strains: bool = False) -> AffineFit:
    """Least-squares pose of ``vehicle`` from ``measured`` {cell id: (x, y) m}.

    ``near`` (e.g. the goal) picks, of the two coordinate sets that describe the same shape
    ((lambda1, lambda2, sigma_d) and (lambda2, lambda1, sigma_d + pi/2)), the one closer to it,
    and wraps the angles to within half a turn of it. ``NotAffine`` when fewer than three cells
    or collinear reference positions are given, when the fitted map mirrors or collapses the
    shape (det Q <= 0), or when a residual exceeds ``max_residual_m`` plus the cell's
    ``noise_m`` (m, default 0). ``clip_strains``: see the module docstring.
    """
    if not max_residual_m > 0:
        raise BadInput(f"max residual: must be > 0 m, got {max_residual_m}")
    known = set(vehicle.ids)
    unknown = sorted(set(measured) - known)
    if unknown:
        raise NotAffine(f"measured cell {unknown[0]}: not a cell of vehicle '{vehicle.name}' (cells {sorted(known)})")
    ids = sorted(measured)
    if len(ids) < 3:
        raise NotAffine(f"measured cells {ids}: need at least three to fit the vehicle's pose")
    a = np.array([vehicle.cell(i).reference for i in ids], dtype=float)
    p = np.array([measured[i] for i in ids], dtype=float)
    if not np.all(np.isfinite(p)):
        bad = ids[int(np.argwhere(~np.isfinite(p))[0, 0])]
        raise NotAffine(f"measured cell {bad}: position is not finite")
    design = np.hstack([a, np.ones((len(ids), 1))])
    if np.linalg.matrix_rank(design, tol=1e-9 * max(1.0, float(np.abs(a).max()))) < 3:
        raise NotAffine(f"measured cells {ids}: their reference positions are collinear, the pose is not determined")
    coef, *_ = np.linalg.lstsq(design, p, rcond=None)  # rows: Q^T (2) then d
    q = coef[:2].T
    d = coef[2]
    det = float(np.linalg.det(q))
    if det <= 1e-12:
        raise NotAffine(f"measured cells {ids}: the best affine map mirrors or collapses the shape "
                        f"(det Q = {det:.3g}); wrong cell ids or positions?")
    fitted = a @ q.T + d
    residuals = {i: float(r) for i, r in zip(ids, np.linalg.norm(fitted - p, axis=1), strict=True)}
    lam1, lam2, sr, sd = (float(x) for x in polar_coordinates(q[0, 0], q[0, 1], q[1, 0], q[1, 1]))
    if near is not None and near.sigma_d is not None:
        # the same U as (lam2, lam1, sd + pi/2): take the branch whose sigma_d is nearer the target's
        alt = sd + math.pi / 2
        if abs(wrap(alt, math.pi, near.sigma_d) - near.sigma_d) < abs(wrap(sd, math.pi, near.sigma_d) - near.sigma_d):
            lam1, lam2, sd = lam2, lam1, alt
        sd = wrap(sd, math.pi, near.sigma_d)
    if near is not None and near.sigma_r is not None:
        sr = wrap(sr, 2 * math.pi, near.sigma_r)
    fit = AffineFit(Pose(lam1, lam2, sr, sd, (float(d[0]), float(d[1]))), residuals)
    limits = {i: max_residual_m + (noise_m or {}).get(i, 0.0) for i in ids}
    cell = max(ids, key=lambda i: residuals[i] - limits[i])
    if residuals[cell] > limits[cell]:
        raise NotAffine(f"cell {cell}: {residuals[cell]:.3f} m from the best affine fit of the measured cells {ids} "
                        f"(limit {_limit_text(max_residual_m, limits[cell])}): the vehicle is not in an affine shape")
    if clip_strains:
        fit = _clipped(vehicle, fit, a, p, ids, limits, max_residual_m)
    return fit


def _limit_text(max_residual_m: float, limit: float) -> str:
    extra = limit - max_residual_m
    return f"{limit:.3f} m = {max_residual_m:g} m + {1e3 * extra:.1f} mm of measurement noise" if extra > 0 else f"{max_residual_m:g} m"


def _clipped(vehicle: Vehicle, fit: AffineFit, a: np.ndarray, p: np.ndarray, ids: list[int], limits: Mapping[int, float],
             max_residual_m: float) -> AffineFit:
    """``fit`` with its strains clipped into the vehicle's bounds (the translation fitted again
    for the clipped Q), or ``NotAffine`` when the clipped pose leaves a cell beyond its limit."""
    lo, hi = vehicle.lambda_min * (1 + 1e-6), vehicle.limits.lambda_max
    pose = fit.pose
    assert pose.lambda1 is not None and pose.lambda2 is not None and pose.sigma_r is not None and pose.sigma_d is not None
    fitted = {"lambda1": pose.lambda1, "lambda2": pose.lambda2}
    clip = {k: min(max(v, lo), hi) for k, v in fitted.items()}
    if clip == fitted:
        return fit
    q = np.array(q_matrix(clip["lambda1"], clip["lambda2"], pose.sigma_r, pose.sigma_d), dtype=float).reshape(2, 2)
    d = (p - a @ q.T).mean(axis=0)
    residuals = {i: float(r) for i, r in zip(ids, np.linalg.norm(a @ q.T + d - p, axis=1), strict=True)}
    cell = max(ids, key=lambda i: residuals[i] - limits[i])
    name = next(k for k in fitted if clip[k] != fitted[k])
    if residuals[cell] > limits[cell]:
        raise NotAffine(f"{name}: the fitted {fitted[name]:.4f} is outside the strain bounds [lambda_min = {vehicle.lambda_min:.4f}, "
                        f"lambda_max = {hi:g}] by more than the fit's tolerance: clipped into them, cell {cell} would be "
                        f"{residuals[cell]:.3f} m from its measured position (limit {_limit_text(max_residual_m, limits[cell])})")
    out = replace(pose, lambda1=clip["lambda1"], lambda2=clip["lambda2"], d=(float(d[0]), float(d[1])))
    return AffineFit(out, residuals, {k: v for k, v in fitted.items() if clip[k] != v})


__all__ = ["AffineFit", "DEFAULT_MAX_RESIDUAL_M", "NotAffine", "fit_pose"]
