"""The IPOPT transcription's default initial guess, in its normalized-time units."""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from planner.model.kinematics import q_matrix
from planner.request.parse import Objective, PlanRequest
from planner.solvers.guess import waypoints

N_STATE = 12  # channels and their sigma-derivatives at the knots


def default_guess(request: PlanRequest, phases: int, segments: int) -> dict[str, np.ndarray]:
    """Waypoints of ``planner.solvers.guess`` (a fitting shape centred in each overlap); within each
    phase the paper's rest-to-rest interpolation (shape coordinates blended by a
    smoothstep, the centroid of the boundary cells straight), timed by its fastest
    feasible duration (by the requested duration split by length for minimum effort)."""
    from planner.solvers.baseline import fastest_duration, smoothstep

    v = request.vehicle
    P, N = phases, segments
    bounds_q = waypoints(request)
    centroid = v.boundary_reference.mean(axis=0)
    centres = [np.array(q_matrix(*q[:4]).apply(*centroid)) + q[4:6] for q in bounds_q]
    lengths = [max(float(np.linalg.norm(b - a)), 0.05) for a, b in pairwise(centres)]
    X = np.zeros((N_STATE, P * (N + 1)))
    durations = []
    fine = 8 * N + 1
    for p in range(P):
        qa, qb = bounds_q[p], bounds_q[p + 1]
        ca_, cb_ = centres[p], centres[p + 1]
        if request.objective is Objective.EFFORT:
            assert request.duration is not None  # a minimum-effort request has a duration
            Tp = request.duration * lengths[p] / sum(lengths)
        else:
            Tp = max(1.2 * fastest_duration(qa, qb, v, samples=201), 1.0)
        durations.append(Tp)
        sig = np.linspace(0.0, 1.0, fine)
        beta = smoothstep(sig)[0]
        ch = np.zeros((fine, 6))
        for i, bt in enumerate(beta):
            shape = qa[:4] + bt * (qb[:4] - qa[:4])
            m = q_matrix(*shape)
            ch[i] = [*m, *(ca_ + bt * (cb_ - ca_) - np.array(m.apply(*centroid)))]
        d1 = np.gradient(ch, sig, axis=0)
        pick = np.arange(0, fine, 8)
        block = np.vstack([ch[pick].T, d1[pick].T])
        block[6:, 0] = 0.0
        block[6:, -1] = 0.0
        X[:, p * (N + 1) : (p + 1) * (N + 1)] = block
    return {"X": X, "T": np.array(durations)}


__all__ = ["default_guess"]
