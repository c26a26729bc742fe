"""Trajectories in channel space and their sampling into plan samples.

A trajectory gives the six channels ``x = (Q11, Q12, Q21, Q22, d1, d2)`` and their first two
time derivatives at any time (s). Positions are affine in the channels: ``p_i = Q a_i + d``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from planner.model.kinematics import Mat2, cell_positions, coordinates_series, elbow_angles, elbow_rates
from planner.model.vehicle import Vehicle


class Trajectory(Protocol):
    @property
    def duration(self) -> float:
        """Length (s)."""
        ...

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T, 6) values, first and second derivatives of the channels at times ``t`` (s)."""
        ...


@dataclass(frozen=True)
class Rescaled:
    """``base`` slowed down to last ``duration`` >= base.duration (limits stay satisfied)."""

    base: Trajectory
    duration: float

    def channels(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.base.duration / self.duration
        x, xd, xdd = self.base.channels(np.asarray(t) * k)
        return x, xd * k, xdd * k * k


def grid_duration(duration: float, rate_hz: float) -> float:
    """The shortest duration >= ``duration`` that is a whole number of sample periods."""
    n = int(np.ceil(duration * rate_hz - 1e-9))
    return max(n, 1) / rate_hz


def sample_times(duration: float, rate_hz: float) -> np.ndarray:
    n = int(round(duration * rate_hz))
    t = np.arange(n + 1) / rate_hz
    t[-1] = duration
    return t


@dataclass(frozen=True)
class Samples:
    """Everything a plan file carries per sample; arrays indexed (time, ...)."""

    t: np.ndarray  # (T,)
    q: np.ndarray  # (T, 6) generalized coordinates
    channels: np.ndarray  # (T, 6)
    positions: np.ndarray  # (T, N, 2)
    velocities: np.ndarray  # (T, N, 2)
    accelerations: np.ndarray  # (T, N, 2)
    elbows: np.ndarray  # (T, L) rad
    elbow_rates: np.ndarray  # (T, L) rad/s


def evaluate(traj: Trajectory, vehicle: Vehicle, t: np.ndarray, start_q: np.ndarray | None = None) -> Samples:
    """Evaluate a trajectory at times ``t`` on every cell and link of ``vehicle``."""
    x, xd, xdd = traj.channels(t)
    ref = vehicle.reference
    pos = cell_positions(Mat2(*x[:, :4].T), x[:, 4], x[:, 5], ref)
    vel = cell_positions(Mat2(*xd[:, :4].T), xd[:, 4], xd[:, 5], ref)
    acc = cell_positions(Mat2(*xdd[:, :4].T), xdd[:, 4], xdd[:, 5], ref)
    index = {c.id: k for k, c in enumerate(vehicle.cells)}
    ii = np.array([index[l.cell] for l in vehicle.links], dtype=int)
    jj = np.array([index[l.neighbor] for l in vehicle.links], dtype=int)
    reach = np.array([l.reach(vehicle.cell_radius) for l in vehicle.links])
    dist, drate = link_distances(x, xd, ref[ii] - ref[jj])
    q = coordinates_series(Mat2(*x[:, :4].T), x[:, 4], x[:, 5], start=start_q)
    return Samples(
        t=np.asarray(t, float),
        q=q,
        channels=x,
        positions=pos,
        velocities=vel,
        accelerations=acc,
        elbows=elbow_angles(dist, reach),
        elbow_rates=elbow_rates(dist, drate, reach),
    )


def link_distances(x: np.ndarray, xd: np.ndarray, bars: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, L) link lengths |p_i - p_j| (m) and their rates (m/s) from the channels ``x``, ``xd``
    (T, 6) and the links' reference vectors ``bars`` = a_i - a_j (L, 2): p_i - p_j = Q (a_i - a_j)
    (d cancels), so no (T, L, 2) gather of cell positions is made."""
    bx, by = bars[:, 0], bars[:, 1]
    px = x[:, 0:1] * bx + x[:, 1:2] * by
    py = x[:, 2:3] * bx + x[:, 3:4] * by
    vx = xd[:, 0:1] * bx + xd[:, 1:2] * by
    vy = xd[:, 2:3] * bx + xd[:, 3:4] * by
    dist = np.sqrt(px * px + py * py)
    drate = (px * vx + py * vy) / np.maximum(dist, 1e-12)
    return dist, drate


def on_plan_grid(traj: Trajectory, vehicle: Vehicle, rate_hz: float, start_q: np.ndarray | None = None) -> tuple[Rescaled, Samples]:
    """``traj`` stretched to the plan's sample grid (its duration a whole number of periods at
    ``rate_hz``) and sampled there: what a plan document holds. ``BadInput`` when that is more
    samples than the work bounds allow."""
    from planner.formats.bounds import check_samples

    duration = grid_duration(traj.duration, rate_hz)
    check_samples(duration, rate_hz, "plan")
    grid = Rescaled(traj, duration)
    return grid, evaluate(grid, vehicle, sample_times(duration, rate_hz), start_q)
