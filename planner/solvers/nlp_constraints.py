"""The IPOPT transcription's constraint factories (CasADi expressions), in the channel space of
``planner.model.kinematics``; the solver-free facts they use are ``planner.constraints``.

Channels ``x = (Q11, Q12, Q21, Q22, d1, d2)``; a cell is at ``Q a_i + d``. Each factory checks
its inputs, names what is wrong, and returns a ``Constraint``: a name, where it is evaluated
(``at``), and a function from CasADi expressions to ``(expressions, lower, upper)``.

The facts of the design note keep the count independent of the number of cells:
positions, velocities and accelerations are affine in ``a_i``, so convex conditions (half-plane,
speed, acceleration) need only the three boundary cells; link lengths ``|Q u|`` depend only on the
link direction ``u``, so parallel links merge, and a direction whose elbow limits admit every
length the strain bounds allow is dominated and pruned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any, Callable

import numpy as np

from planner.constraints import link_directions
from planner.errors import BadInput
from planner.model.kinematics import Mat2, conformal_parts
from planner.model.vehicle import Vehicle

INF = float("inf")


class At(str, Enum):
    """Where a constraint is evaluated along the trajectory."""

    POSITION_HULL = "position_hull"  # Bernstein control points of each cubic segment (whole segment holds)
    VELOCITY_HULL = "velocity_hull"  # Bernstein control points of the quadratic velocity
    KNOT_ACCELERATION = "knot_acceleration"  # knots (acceleration is linear per segment)
    CHECKPOINT = "checkpoint"  # knots and segment midpoints (nonlinear conditions)


@dataclass(frozen=True)
class Constraint:
    """``lower <= fn(x, xd, params) <= upper`` at the points named by ``at``."""

    name: str
    at: At
    size: int
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    fn: Callable[[Any, Any, Any], list[Any]]
    n_params: int = 0  # parameters this constraint reads (e.g. a region's half-planes)

    def __call__(self, x: Any, xd: Any = None, params: Any = None) -> list[Any]:
        return self.fn(x, xd, params)


def _mat(x: Any) -> Mat2:
    return Mat2(x[0], x[1], x[2], x[3])


def _cell_points(x: Any, refs: np.ndarray) -> list[tuple[Any, Any]]:
    m = _mat(x)
    out = []
    for ax, ay in refs:
        px, py = m.apply(float(ax), float(ay))
        out.append((px + x[4], py + x[5]))
    return out


def _check_positive(value: float, name: str) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise BadInput(f"{name}: must be a positive finite number, got {value!r}")
    return float(value)


def _check_refs(refs: np.ndarray, name: str) -> np.ndarray:
    refs = np.asarray(refs, dtype=float)
    if refs.ndim != 2 or refs.shape[1] != 2 or len(refs) < 1 or not np.isfinite(refs).all():
        raise BadInput(f"{name}: expected (K, 2) finite reference positions, got shape {refs.shape}")
    return refs


def strain_bounds(lambda_min: float, lambda_max: float = 1.0, smoothing: float = 1e-3) -> Constraint:
    """Both principal strains in [lambda_min, lambda_max], and det Q > 0.

    With sigma1 >= sigma2 the singular values of Q and z2 its anti-conformal part
    (|z2| = sigma1 - sigma2): (sigma1 + l)(sigma2 - l) = det Q - l^2 - l |z2| >= 0 and
    (L - sigma1)(L + sigma2) = L^2 - det Q - L |z2| >= 0. |z2| is smoothed as
    sqrt(|z2|^2 + smoothing^2), which only tightens both conditions.
    """
    lo = _check_positive(lambda_min, "lambda_min")
    hi = _check_positive(lambda_max, "lambda_max")
    if not lo < hi:
        raise BadInput(f"strain bounds: need lambda_min < lambda_max, got {lo} and {hi}")
    eps = _check_positive(smoothing, "smoothing")

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        import casadi as ca

        m = _mat(x)
        _, (c, d) = conformal_parts(m)
        n2 = ca.sqrt(c * c + d * d + eps * eps)
        det = m.det()
        return [det - lo * lo - lo * n2, hi * hi - det - hi * n2]

    return Constraint("strain", At.CHECKPOINT, 2, (0.0, 0.0), (INF, INF), fn)


def cell_speed(v_max: float, boundary_reference: np.ndarray) -> Constraint:
    """|p_i'| <= v_max (m/s) for every cell, imposed on the boundary cells (convexity)."""
    v = _check_positive(v_max, "v_max")
    refs = _check_refs(boundary_reference, "boundary_reference")

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        return [px * px + py * py for px, py in _cell_points(x, refs)]

    return Constraint("speed", At.VELOCITY_HULL, len(refs), (0.0,) * len(refs), (v * v,) * len(refs), fn)


def cell_acceleration(a_max: float, boundary_reference: np.ndarray) -> Constraint:
    """|p_i''| <= a_max (m/s^2) for every cell, imposed on the boundary cells (convexity)."""
    a = _check_positive(a_max, "a_max")
    refs = _check_refs(boundary_reference, "boundary_reference")

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        return [px * px + py * py for px, py in _cell_points(x, refs)]

    return Constraint("acceleration", At.KNOT_ACCELERATION, len(refs), (0.0,) * len(refs), (a * a,) * len(refs), fn)


def corridor_region(index: int, n_edges: int, cell_radius: float, boundary_reference: np.ndarray) -> Constraint:
    """Every cell's disk inside convex region ``index``: n_e . p_k <= b_e - r for the boundary cells.

    The region's half-planes are parameters (``n_edges`` rows of (nx, ny, b)) so a cached solver
    serves every corridor with the same edge counts.
    """
    if n_edges < 3:
        raise BadInput(f"corridor[{index}]: need at least 3 edges, got {n_edges}")
    r = _check_positive(cell_radius, "cell_radius")
    refs = _check_refs(boundary_reference, "boundary_reference")

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        out = []
        for px, py in _cell_points(x, refs):
            for e in range(n_edges):
                nx, ny, b = params[3 * e], params[3 * e + 1], params[3 * e + 2]
                out.append(nx * px + ny * py - b + r)
        return out

    size = len(refs) * n_edges
    return Constraint(f"corridor[{index}]", At.POSITION_HULL, size, (-INF,) * size, (0.0,) * size, fn, 3 * n_edges)


def elbow_angle_limits(
    vehicle: Vehicle, elbow_min: float, elbow_max: float, lambda_min: float, lambda_max: float
) -> Constraint | None:
    """Elbow angles of every link within [elbow_min, elbow_max] (rad), as bounds on |Q u|.

    Directions whose bounds contain [lambda_min, lambda_max] are implied by the strain bounds
    (lambda_min <= |Q u| <= lambda_max for unit u) and pruned; None when all are.
    """
    if not 0 < elbow_min < elbow_max <= math.pi:
        raise BadInput(f"elbow limits: need 0 < elbow_min < elbow_max <= pi, got {elbow_min} and {elbow_max}")
    dirs = [
        d
        for d in link_directions(vehicle, elbow_min, elbow_max, lambda_max)
        if d.stretch_min > lambda_min or d.stretch_max < lambda_max
    ]
    if not dirs:
        return None

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        m = _mat(x)
        out = []
        for d in dirs:
            px, py = m.apply(*d.u)
            out.append(px * px + py * py)
        return out

    lower = tuple(d.stretch_min**2 for d in dirs)
    upper = tuple(d.stretch_max**2 if d.stretch_max < lambda_max else INF for d in dirs)
    name = "elbow_angle[" + ",".join(d.links[0] for d in dirs) + "]"
    return Constraint(name, At.CHECKPOINT, len(dirs), lower, upper, fn)


def elbow_rate_limits(
    vehicle: Vehicle, elbow_rate_max: float, elbow_max: float, lambda_max: float, exact_directions: int = 9
) -> Constraint:
    """|theta_ij'| <= elbow_rate_max (rad/s) for every link.

    Exact for the ``exact_directions`` most restrictive link directions:
    (u^T Q^T Q' u)^2 <= w^2 |Q u|^2 (rho^2 - |Q u|^2 / 4); the remaining directions by the
    sufficient bound ||Q'||_F <= w min(rho cos(theta_hi / 2)).
    """
    w = _check_positive(elbow_rate_max, "elbow_rate_max")
    if exact_directions < 1:
        raise BadInput(f"exact_directions: must be >= 1, got {exact_directions}")
    dirs = sorted(link_directions(vehicle, 1e-6, elbow_max, lambda_max), key=lambda d: d.rate_margin)
    exact, rest = dirs[:exact_directions], dirs[exact_directions:]
    rest_margin = min((d.rate_margin for d in rest), default=None)

    def fn(x: Any, xd: Any, params: Any) -> list[Any]:
        m, md = _mat(x), _mat(xd)
        out = []
        for d in exact:
            px, py = m.apply(*d.u)
            vx, vy = md.apply(*d.u)
            s = px * px + py * py
            dot = px * vx + py * vy
            out.append(w * w * s * (d.rho**2 - s / 4) - dot * dot)
        if rest_margin is not None:
            out.append((w * rest_margin) ** 2 - (md.m11**2 + md.m12**2 + md.m21**2 + md.m22**2))
        return out

    size = len(exact) + (rest_margin is not None)
    return Constraint("elbow_rate", At.CHECKPOINT, size, (0.0,) * size, (INF,) * size, fn)


def goal_conditions(lambda_sum: bool, sigma_r: bool, sigma_d: bool, translation: bool, isotropic: bool = False) -> Constraint:
    """Equalities on the final channels for the goal coordinates that are given.

    Parameters (7): lambda1, lambda2, sigma_r, sigma_d, d1, d2, unused. A free coordinate is
    left out. lambda1/lambda2 fix |z1| = l1 + l2 and |z2| = |l1 - l2|; sigma_r fixes the
    direction of z1; sigma_d (with the lambdas) fixes z2 relative to z1.
    """
    if (sigma_d or isotropic) and not lambda_sum:
        raise BadInput("goal.sigma_d: needs lambda1 and lambda2")

    def fn(x: Any, xd: Any, p: Any) -> list[Any]:
        import casadi as ca

        (a, b), (c, d) = conformal_parts(_mat(x))
        l1, l2, sr, sd = p[0], p[1], p[2], p[3]
        out = []
        if lambda_sum:
            if sigma_r:
                out += [a - (l1 + l2) * ca.cos(sr), b - (l1 + l2) * ca.sin(sr)]
            else:
                out.append(a * a + b * b - (l1 + l2) ** 2)
            if sigma_d:
                k = (l1 - l2) / (l1 + l2)
                cs, sn = ca.cos(2 * sd), ca.sin(2 * sd)
                out += [c - k * (cs * a - sn * b), d - k * (sn * a + cs * b)]
            elif isotropic:
                # lambda1 = lambda2: z2 = 0, as two linear equations (|z2|^2 = 0 has no gradient)
                out += [c, d]
            else:
                out.append(c * c + d * d - (l1 - l2) ** 2)
        elif sigma_r:
            out.append(b * ca.cos(sr) - a * ca.sin(sr))
        if translation:
            out += [x[4] - p[4], x[5] - p[5]]
        return out

    size = (2 if lambda_sum and sigma_r else 1 if lambda_sum else 0) + (2 if sigma_d or isotropic else 1 if lambda_sum else 0)
    size += 1 if (sigma_r and not lambda_sum) else 0
    size += 2 if translation else 0
    return Constraint("goal", At.CHECKPOINT, size, (0.0,) * size, (0.0,) * size, fn, 7)


def goal_orientation_sign(sigma_r: bool, lambda_sum: bool) -> Constraint | None:
    """With only sigma_r given, z1 must point along sigma_r, not against it."""
    if not sigma_r or lambda_sum:
        return None

    def fn(x: Any, xd: Any, p: Any) -> list[Any]:
        import casadi as ca

        (a, b), _ = conformal_parts(_mat(x))
        return [a * ca.cos(p[2]) + b * ca.sin(p[2])]

    return Constraint("goal_orientation", At.CHECKPOINT, 1, (0.0,), (INF,), fn, 7)


__all__ = [
    "At",
    "Constraint",
    "strain_bounds",
    "cell_speed",
    "cell_acceleration",
    "corridor_region",
    "elbow_angle_limits",
    "elbow_rate_limits",
    "link_directions",
    "goal_conditions",
    "goal_orientation_sign",
]
