"""The planning problem apart from any transcription: its structure and its numbers.

``GoalMask`` says which goal coordinates are given; ``OcpStructure`` is what a transcription
built once depends on (phases with their region edge counts, goal mask, objective);
``ProblemData`` holds the numbers of one request in the form every transcription uses (start
channels, goal values, corridor half-planes, clearance, duration). The convex (SOCP) and the
IPOPT transcription both read these and restate nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.request.parse import Objective, PlanRequest


@dataclass(frozen=True)
class GoalMask:
    """Which goal coordinates are given (the others are free)."""

    lambdas: bool
    sigma_r: bool
    sigma_d: bool
    translation: bool
    isotropic: bool = False  # lambda1 = lambda2 given (then sigma_d is irrelevant)

    @staticmethod
    def of(request: PlanRequest) -> "GoalMask":
        g = request.goal
        lambdas = g.lambda1 is not None
        return GoalMask(
            lambdas,
            g.sigma_r is not None,
            g.sigma_d is not None,
            g.d is not None,
            lambdas and g.lambda1 == g.lambda2,
        )

    @property
    def shape_fixed(self) -> bool:
        """The goal's U (strains and their axes) is given: elbow lengths at the goal are known."""
        return self.lambdas and (self.sigma_d or self.isotropic)

    @property
    def complete(self) -> bool:
        return self.shape_fixed and self.sigma_r and self.translation


@dataclass(frozen=True)
class OcpStructure:
    """The problem's structure: one phase per corridor region (``region_edges``: its edge
    count), the goal mask and the objective. Hashable: a built solver is cached by it."""

    region_edges: tuple[int, ...]
    mask: GoalMask
    objective: Objective

    @property
    def phases(self) -> int:
        return len(self.region_edges)


@dataclass(frozen=True, eq=False)
class ProblemData:
    """The numbers of one request. Lengths m, angles rad, times s."""

    start: np.ndarray  # (6,) start channels
    start_q: np.ndarray  # (6,) start coordinates
    goal: tuple[float, float, float, float, float, float]  # lambda1, lambda2, sigma_r, sigma_d, d1, d2 (0 where free)
    mask: GoalMask
    halfplanes: tuple[tuple[np.ndarray, np.ndarray], ...]  # per region: (E, 2) normals, (E,) offsets
    clearance: float
    objective: Objective
    duration: float | None
    start_rate: np.ndarray  # (6,) channel rates at the start (zero: at rest)

    @property
    def start_moving(self) -> bool:
        return bool(np.any(self.start_rate != 0.0))

    @staticmethod
    def of(request: PlanRequest) -> "ProblemData":
        g = request.goal
        goal = (
            g.lambda1 or 0.0,
            g.lambda2 or 0.0,
            g.sigma_r or 0.0,
            g.sigma_d or 0.0,
            *(g.d or (0.0, 0.0)),
        )
        return ProblemData(
            start=request.start.channels(),
            start_q=request.start.vector(),
            goal=goal,
            mask=GoalMask.of(request),
            halfplanes=tuple(r.halfplanes for r in request.corridor),
            clearance=request.limits.clearance,
            objective=request.objective,
            duration=request.duration,
            start_rate=request.start_rates(),
        )

    @property
    def phases(self) -> int:
        return len(self.halfplanes)

    @property
    def structure(self) -> OcpStructure:
        return OcpStructure(tuple(len(offsets) for _normals, offsets in self.halfplanes), self.mask, self.objective)
