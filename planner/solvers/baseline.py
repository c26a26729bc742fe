"""The paper's method: linear interpolation of the six coordinates with a smooth beta(t).

``q(t) = (1 - beta(t/T)) q0 + beta(t/T) qf`` with the quintic smoothstep beta (zero velocity
and acceleration at both ends). Goal coordinates left free take the start's value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.model.kinematics import q_matrix
from planner.model.pose import Pose
from planner.model.vehicle import Vehicle
from planner.request.parse import PlanRequest


def smoothstep(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """beta(s) = 10 s^3 - 15 s^4 + 6 s^5 and its first two derivatives, s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return (
        s**3 * (10 - 15 * s + 6 * s * s),
        30 * s * s * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


def completed_goal(start: Pose, goal: Pose) -> np.ndarray:
    """(6,) goal coordinates with every free one taken from the start."""
    s = start.vector()
    g = s.copy()
    if goal.lambda1 is not None:
        g[0], g[1] = goal.lambda1, goal.lambda2
    if goal.sigma_r is not None:
        g[2] = goal.sigma_r
    if goal.sigma_d is not None:
        g[3] = goal.sigma_d
    if goal.d is not None:
        g[4:6] = goal.d
    return g


@dataclass(frozen=True)
class LinearTrajectory:
    """Linear interpolation of the coordinates from ``q0`` to ``qf`` over ``duration`` (s)."""

    q0: np.ndarray
    qf: np.ndarray
    duration: float

    def coordinates(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b, bd, bdd = smoothstep(np.asarray(t, float) / self.duration)
        dq = self.qf - self.q0
        return (
            self.q0 + b[:, None] * dq,
            (bd / self.duration)[:, None] * dq,
            (bdd / self.duration**2)[:, None] * dq,
        )

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, qd, qdd = self.coordinates(t)
        # Q(q(t)) and its derivatives by the chain rule, with central differences in q
        # along the (constant) direction dq: d/dt Q = Q_q . qd, d2/dt2 Q = Q_qq[qd, qd] + Q_q . qdd.
        dq = self.qf - self.q0
        eps = 1e-4
        f = lambda qq: np.stack(list(q_matrix(qq[:, 0], qq[:, 1], qq[:, 2], qq[:, 3])), axis=1)
        m0, mp, mm = f(q), f(q + eps * dq), f(q - eps * dq)
        d1 = (mp - mm) / (2 * eps)  # derivative along dq per unit of beta
        d2 = (mp - 2 * m0 + mm) / eps**2
        b, bd, bdd = smoothstep(np.asarray(t, float) / self.duration)
        bd, bdd = bd / self.duration, bdd / self.duration**2
        x = np.concatenate([m0, q[:, 4:6]], axis=1)
        xd = np.concatenate([d1 * bd[:, None], qd[:, 4:6]], axis=1)
        xdd = np.concatenate([d2 * (bd**2)[:, None] + d1 * bdd[:, None], qdd[:, 4:6]], axis=1)
        return x, xd, xdd


def fastest_duration(q0: np.ndarray, qf: np.ndarray, vehicle: Vehicle, samples: int = 4001) -> float:
    """The smallest T (s) for which the linear path meets the speed, acceleration and
    elbow-rate limits (they scale as 1/T, 1/T^2 and 1/T); the geometry does not depend on T."""
    from planner.model.trajectory import evaluate

    unit = LinearTrajectory(q0, qf, 1.0)
    s = np.linspace(0.0, 1.0, samples)
    smp = evaluate(unit, vehicle, s)
    lim = vehicle.limits
    speed = np.linalg.norm(smp.velocities, axis=-1).max()
    acc = np.linalg.norm(smp.accelerations, axis=-1).max()
    rate = np.abs(smp.elbow_rates).max() if smp.elbow_rates.size else 0.0
    t = max(speed / lim.v_max, np.sqrt(acc / lim.a_max), rate / lim.elbow_rate_max)
    return float(t) * 1.0005  # dense sampling can miss the peak by a hair


def linear_trajectory(request: PlanRequest, duration: float | None = None) -> LinearTrajectory:
    """The baseline for ``request``: given ``duration``, or the fastest feasible one."""
    q0 = request.start.vector()
    qf = completed_goal(request.start, request.goal)
    if duration is None:
        duration = fastest_duration(q0, qf, request.vehicle)
    return LinearTrajectory(q0, qf, max(duration, 1e-3))
