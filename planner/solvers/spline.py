"""The trajectory model of the convex planner: per phase, C1 piecewise-quadratic channels.

Channels ``x = (Q11, Q12, Q21, Q22, d1, d2)`` (``planner.model.kinematics``). Phase ``p`` lasts
``T_p`` (s) and is split into ``N`` equal segments of normalized time ``s`` in [0, 1]; on
segment ``k`` the channels are quadratic in ``s`` (piecewise-constant acceleration), given by
the knot values ``X[:, k]`` and their ``s``-derivatives ``V[:, k]`` (units of x), with
``X[:, k+1] = X[:, k] + (V[:, k] + V[:, k+1]) / (2 N)``. Physical rates are ``V / T_p`` and
``A / T_p^2`` with the segment's ``s``-acceleration ``A = N (V[:, k+1] - V[:, k])``.

The Bernstein control points of segment ``k`` are ``X[:, k]``, ``X[:, k] + V[:, k] / (2 N)``
and ``X[:, k+1]``: a convex function of the channels that is bounded at the three is bounded on
the whole segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class PhaseSplines:
    """Knot data of every phase: ``X`` and ``V`` are (6, P (N + 1)) (phase p owns columns
    p (N + 1) ... p (N + 1) + N), ``T`` is (P,) phase durations (s)."""

    X: np.ndarray
    V: np.ndarray
    T: np.ndarray
    segments: int

    @property
    def phases(self) -> int:
        return len(self.T)

    @property
    def duration(self) -> float:
        return float(np.sum(self.T))

    def phase_slice(self, p: int) -> slice:
        n = self.segments + 1
        return slice(p * n, (p + 1) * n)

    def accelerations(self) -> np.ndarray:
        """(6, P N) s-accelerations of every segment."""
        N = self.segments
        out = [N * np.diff(self.V[:, self.phase_slice(p)], axis=1) for p in range(self.phases)]
        return np.hstack(out)

    def control_points(self) -> np.ndarray:
        """(6, P, N, 3) Bernstein control points of every segment."""
        N, P = self.segments, self.phases
        out = np.empty((6, P, N, 3))
        for p in range(P):
            x, v = self.X[:, self.phase_slice(p)], self.V[:, self.phase_slice(p)]
            out[:, p, :, 0] = x[:, :-1]
            out[:, p, :, 1] = x[:, :-1] + v[:, :-1] / (2 * N)
            out[:, p, :, 2] = x[:, 1:]
        return out

    def knot_times(self) -> np.ndarray:
        """(P (N + 1),) physical time (s) of every knot column."""
        starts = np.concatenate([[0.0], np.cumsum(self.T)[:-1]])
        s = np.linspace(0.0, 1.0, self.segments + 1)
        return np.concatenate([t0 + s * T for t0, T in zip(starts, self.T, strict=True)])

    def phase_bounds(self) -> np.ndarray:
        """(P + 1,) phase start times and the end time (s)."""
        return np.concatenate([[0.0], np.cumsum(self.T)])

    def continuity_error(self) -> float:
        """Largest jump of the physical channel velocity at a phase boundary (units of x / s)."""
        err = 0.0
        n = self.segments + 1
        for p in range(1, self.phases):
            a = self.V[:, p * n - 1] / self.T[p - 1]
            b = self.V[:, p * n] / self.T[p]
            err = max(err, float(np.abs(a - b).max()))
        return err

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T, 6) channels and their first two time derivatives at times ``t`` (s)."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        bounds = self.phase_bounds()
        p = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, self.phases - 1)
        N = self.segments
        Tp = self.T[p]
        s = (t - bounds[p]) / Tp
        k = np.clip(np.floor(s * N).astype(int), 0, N - 1)
        tau = (s - k / N)[:, None]
        col = p * (N + 1) + k
        x0, v0, v1 = self.X[:, col].T, self.V[:, col].T, self.V[:, col + 1].T
        acc = N * (v1 - v0)
        x = x0 + v0 * tau + acc * tau**2 / 2
        xd = (v0 + acc * tau) / Tp[:, None]
        xdd = acc / (Tp**2)[:, None]
        return x, xd, xdd

    def scaled(self, factor: float) -> "PhaseSplines":
        """The same path with every phase ``factor`` times longer (s-velocities unchanged)."""
        return PhaseSplines(self.X.copy(), self.V.copy(), self.T * factor, self.segments)


def resample_phases(traj, T: np.ndarray, segments: int, phase_starts: np.ndarray | None = None) -> PhaseSplines:
    """Knot values and s-derivatives of any trajectory (``channels(t)``) on the phase grid of
    durations ``T`` (s), starting at ``phase_starts`` (default: consecutive from 0)."""
    T = np.asarray(T, float)
    starts = np.concatenate([[0.0], np.cumsum(T)[:-1]]) if phase_starts is None else np.asarray(phase_starts, float)
    s = np.linspace(0.0, 1.0, segments + 1)
    times = np.concatenate([t0 + s * Tp for t0, Tp in zip(starts, T, strict=True)])
    x, xd, _ = traj.channels(times)
    scale = np.repeat(T, segments + 1)
    return PhaseSplines(x.T.copy(), (xd * scale[:, None]).T.copy(), T.copy(), segments)


@dataclass(frozen=True, eq=False)
class SampledChannels:
    """Channels and their time derivatives at sample times, as a trajectory (linear
    interpolation; no second derivative), with phase bounds (s) when they are known: the
    guess's timed path and a previous plan given as a warm start."""

    t: np.ndarray  # (M,) s
    x: np.ndarray  # (M, 6)
    xd: np.ndarray  # (M, 6) per s
    bounds: np.ndarray | None = None  # (P + 1,) s

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def phase_bounds(self) -> np.ndarray:
        if self.bounds is None:
            raise ValueError("these samples carry no phase bounds")
        return self.bounds

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        x = np.column_stack([np.interp(t, self.t, self.x[:, j]) for j in range(6)])
        xd = np.column_stack([np.interp(t, self.t, self.xd[:, j]) for j in range(6)])
        return x, xd, np.zeros_like(x)

