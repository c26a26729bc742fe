"""A running plan's state at one of its samples, and the request that plans on from there.

Replanning while the vehicle moves: the new plan starts at a sample ``k`` of the running plan
(pose and velocity of the affine map there, so the setpoints stay continuous across the
switch), optionally shifted by a measured offset of the vehicle from the plan, in the corridor
regions from the one the plan is in at ``k`` on (or a new corridor), to the same goal.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput
from planner.model.kinematics import channels_of, polar_coordinates, q_matrix
from planner.request.parse import start_velocity_table
from planner.solvers.spline import SampledChannels


@dataclass(frozen=True)
class PlanState:
    """The affine map of a plan at sample ``k`` (time ``t`` s from the plan's start): channels
    ``x`` (Q11, Q12, Q21, Q22, d1, d2) and their rates ``xd`` (1/s, m/s), the corridor region
    the plan is in there (None for a plan without regions)."""

    k: int
    t: float
    x: np.ndarray
    xd: np.ndarray
    region: int | None


def plan_state(doc: PlanDocument, k: int) -> PlanState:
    """The state of ``doc`` at its sample ``k`` (0 <= k < samples). The rates are the least-squares
    affine fit of every cell's sampled velocity (exact for an affine motion)."""
    t = doc.samples.times()
    if not 0 <= k < len(t):
        raise BadInput(f"plan {doc.id}: sample {k} outside 0..{len(t) - 1}")
    q = doc.samples.coordinates()[k]
    m = q_matrix(*q[:4])
    x = np.array([*m, q[4], q[5]], dtype=float)
    cells = doc.vehicle.cells
    design = np.array([[*c.reference, 1.0] for c in cells])
    vel = np.array([doc.samples.velocity(c.id)[k] for c in cells])
    coef, *_ = np.linalg.lstsq(design, vel, rcond=None)  # rows: Qdot^T (2), then d_dot
    xd = np.array([coef[0, 0], coef[1, 0], coef[0, 1], coef[1, 1], coef[2, 0], coef[2, 1]])
    tk = float(t[k] - t[0])
    region = None
    for ph in doc.phases:
        if ph.region is not None and ph.t0 - 1e-9 <= tk < ph.t1 - 1e-9:
            region = ph.region
            break
    if region is None and doc.phases and doc.phases[-1].region is not None:
        region = doc.phases[-1].region  # the last sample: the goal's region
    return PlanState(k, tk, x, xd, region)


def pose_of_channels(x: np.ndarray, near: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The start-pose table of channels ``x`` (angles on the branch nearest ``near``'s)."""
    lam1, lam2, sr, sd = (float(v) for v in polar_coordinates(*x[:4]))
    if near is not None and "sigma_d" in near and "lambda1" in near:
        # the same U as (lam2, lam1, sd + pi/2): keep the branch of the running plan
        alt = sd + np.pi / 2
        if abs(_wrap(alt - near["sigma_d"], np.pi)) < abs(_wrap(sd - near["sigma_d"], np.pi)):
            lam1, lam2, sd = lam2, lam1, alt
    return {"lambda1": lam1, "lambda2": lam2, "sigma_r": sr, "sigma_d": sd, "d": [float(x[4]), float(x[5])]}


def _wrap(a: float, period: float) -> float:
    return float((a + period / 2) % period - period / 2)


def replan_request(doc: PlanDocument, state: PlanState, *, offset: np.ndarray | None = None,
                   corridor: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The request table that plans from ``state`` (+ ``offset``, channels) of the running plan
    ``doc`` to its goal: the corridor from the state's region on (or ``corridor``, whose first
    region must hold the start), the state's channel rates as ``start_velocity``; a minimum-
    effort plan keeps its end time (the remaining duration)."""
    request = copy.deepcopy(dict(doc.request))
    q = doc.samples.coordinates()[state.k]
    if offset is None:  # exactly the plan's pose there
        request["start"] = {"lambda1": float(q[0]), "lambda2": float(q[1]), "sigma_r": float(q[2]), "sigma_d": float(q[3]),
                            "d": [float(q[4]), float(q[5])]}
    else:
        request["start"] = pose_of_channels(state.x + np.asarray(offset, float), {"lambda1": float(q[0]), "sigma_d": float(q[3])})
    request["start_velocity"] = start_velocity_table(state.xd)
    if corridor is not None:
        request["corridor"] = [dict(r) for r in corridor]
    elif state.region is not None:
        request["corridor"] = request["corridor"][state.region:]
    request.pop("map", None)
    objective = dict(request.get("objective", {}))
    if objective.get("minimize") == "effort" and "duration" in objective:
        left = float(objective["duration"]) - state.t
        if left <= 0:
            raise BadInput(f"plan {doc.id}: no time left at sample {state.k} for a minimum-effort replan")
        objective["duration"] = left
        request["objective"] = objective
    return request


def remainder(doc: PlanDocument, state: PlanState) -> SampledChannels:
    """The running plan from ``state`` on, as a warm start for the replan of ``replan_request``
    (same corridor regions: the state's region on); times from 0 s at the state."""
    t = doc.samples.times()[state.k:] - doc.samples.times()[state.k]
    if len(t) < 3:
        raise BadInput(f"plan {doc.id}: fewer than 3 samples left after sample {state.k}")
    q = doc.samples.coordinates()[state.k:]
    x = channels_of(q)
    xd = np.gradient(x, t, axis=0)
    xd[0] = state.xd
    ends = [ph.t1 - state.t for ph in doc.phases if ph.region is not None and state.region is not None and ph.region >= state.region]
    bounds = np.array([0.0] + ends) if ends else None
    return SampledChannels(t, x, xd, bounds)


__all__ = ["PlanState", "plan_state", "pose_of_channels", "remainder", "replan_request"]
