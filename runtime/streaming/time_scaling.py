"""Slowing a running plan down when a cell falls behind: the plan's clock, not its path.

Every cell follows the same plan time ``tau(t)``, so slowing the clock keeps the vehicle in its
planned shape and on its planned path (the affine map at ``tau``) while giving a lagging robot
time to catch up. The rate ``s = d tau / dt`` is in ``[s_min, 1]``: the target falls linearly
from 1 to ``s_min`` as the worst reported tracking error grows from ``error_start_m`` to
``error_full_m``; it moves towards the target by at most ``rate_max`` per second, and only
within the rates of change that keep every cell's acceleration ``p'' s^2 + p' s'`` inside
``a_max`` (the plan's own accelerations satisfy it at ``s' = 0``, so the interval is never
empty). Velocities are ``p' s <= v_max``. Units: m, s, 1/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.errors import BadInput


@dataclass(frozen=True)
class ScalingSettings:
    """``error_start_m`` / ``error_full_m``: worst tracking error (m) where slowing starts and
    where it reaches ``s_min``; ``s_min``: slowest rate of the plan's clock; ``rate_max``:
    largest change of the rate per second (1/s); ``error_max_age_s``: older error reports are
    ignored (the agents report ten times a second)."""

    error_start_m: float = 0.02
    error_full_m: float = 0.10
    s_min: float = 0.25
    rate_max: float = 1.0
    error_max_age_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("error_start_m", "error_full_m", "s_min", "rate_max", "error_max_age_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise BadInput(f"time scaling: {name} must be a finite number > 0, got {v!r}")
        if not self.error_full_m > self.error_start_m:
            raise BadInput(f"time scaling: error_full_m ({self.error_full_m}) must exceed error_start_m ({self.error_start_m})")
        if not self.s_min < 1:
            raise BadInput(f"time scaling: s_min must be < 1, got {self.s_min}")


def target_rate(error_m: float | None, settings: ScalingSettings) -> float:
    """The clock rate wanted for a worst tracking error of ``error_m`` (None: no report, 1)."""
    if error_m is None:
        return 1.0
    x = (error_m - settings.error_start_m) / (settings.error_full_m - settings.error_start_m)
    return 1.0 - (1.0 - settings.s_min) * min(1.0, max(0.0, x))


def admissible_rate_change(v: np.ndarray, a: np.ndarray, s: float, a_max: float) -> tuple[float, float]:
    """The interval of ``s'`` (1/s) keeping ``|a_i s^2 + v_i s'| <= a_max`` for every cell ``i``
    (``v``, ``a``: (C, 2) plan velocity and acceleration at the current plan time). It always
    holds 0 when the plan's accelerations are within ``a_max``."""
    lo, hi = -math.inf, math.inf
    for vi, ai in zip(v, a, strict=True):
        A = ai * s * s
        bb = float(vi @ vi)
        ab = float(A @ vi)
        aa = float(A @ A) - a_max * a_max
        if bb < 1e-12:
            continue  # s' does not change this cell's acceleration
        disc = ab * ab - bb * aa
        if disc < 0:  # |A| > a_max and no s' helps: keep the rate (the plan itself is at fault)
            return 0.0, 0.0
        r = math.sqrt(disc)
        lo, hi = max(lo, (-ab - r) / bb), min(hi, (-ab + r) / bb)
    if lo > hi:
        return 0.0, 0.0
    # s' = 0 keeps the plan's own accelerations (within a_max): keep it in despite rounding when
    # a cell is exactly at a_max (the interval then shrinks to a point within 1e-16 of 0)
    return min(lo, 0.0), max(hi, 0.0)


class PlanClock:
    """The plan time ``tau`` (s) and its rate ``s`` advanced tick by tick."""

    def __init__(self, settings: ScalingSettings, a_max: float) -> None:
        self.settings = settings
        self.a_max = a_max
        self.tau = 0.0
        self.s = 1.0
        self.ds = 0.0  # the rate's current change (1/s)
        self.s_lowest = 1.0

    def step(self, dt: float, error_m: float | None, v: np.ndarray, a: np.ndarray) -> None:
        """Advance by ``dt`` (s) given the worst fresh tracking error and the plan's (C, 2)
        velocities and accelerations at the current ``tau``."""
        want = target_rate(error_m, self.settings)
        r = self.settings.rate_max
        ds = max(-r, min(r, (want - self.s) / dt))
        lo, hi = admissible_rate_change(v, a, self.s, self.a_max)
        ds = max(lo, min(hi, ds))
        s_new = max(self.settings.s_min, min(1.0, self.s + ds * dt))
        self.ds = (s_new - self.s) / dt
        self.tau += 0.5 * (self.s + s_new) * dt
        self.s = s_new
        self.s_lowest = min(self.s_lowest, s_new)


def sample_at(t: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Position, velocity and acceleration (each (C, 2)) at plan time ``tau`` from the samples
    (second-order expansion from the sample before ``tau``, acceleration interpolated), and
    that sample's index."""
    k = int(np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 1))
    d = tau - float(t[k])
    if k + 1 < len(t):
        w = d / float(t[k + 1] - t[k])
        acc = (1 - w) * a[k] + w * a[k + 1]
    else:
        acc = a[k]
    return p[k] + v[k] * d + 0.5 * a[k] * d * d, v[k] + a[k] * d, acc, k


__all__ = ["PlanClock", "ScalingSettings", "admissible_rate_change", "sample_at", "target_rate"]
