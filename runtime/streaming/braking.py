"""A controlled stop on the planned path: the plan's clock slowed to rest within the limits.

When the running plan no longer fits the world (a corridor update it leaves), the streamer
stops the vehicle on its planned path before the first point that does not fit: the clock
rate ``s = d tau/dt`` falls from its value to 0 as fast as every cell's acceleration
``p'' s^2 + p' s'`` allows within ``a_max`` (``runtime.streaming.time_scaling.admissible_rate_change``),
so the shape and the path stay the planned ones and only the timing changes. ``stop_point``
simulates that from a plan time; ``latest_brake_tick`` finds the last tick of the plan's own
timing from which the stop still ends before a given plan time. Units: s, 1/s, m, m/s^2.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.streaming.schedule import Schedule
from runtime.streaming.time_scaling import admissible_rate_change, sample_at

MAX_BRAKE_S = 60.0  # a stop that would take longer than this is treated as impossible (s)
MAX_RATE_CHANGE = 10.0  # 1/s: from the plan's own rate to rest in no less than 0.1 s


def _acceleration_ok(v: np.ndarray, a: np.ndarray, s: float, ds: float, a_max: float) -> bool:
    acc = a * (s * s) + v * ds
    return bool(np.all(np.hypot(acc[:, 0], acc[:, 1]) <= a_max * (1 + 1e-9)))


def brake_step(sched: Schedule, tau: float, s: float, a_max: float, dt: float) -> tuple[float, float, float]:
    """One tick of ``dt`` (s) braking as hard as the limits allow from plan time ``tau`` (s) at
    rate ``s``: (new plan time, new rate, the rate's change s' in 1/s). The published setpoint
    of the next tick (the plan's velocity and acceleration there, times the new rate and s')
    stays within ``a_max``: s' is taken from the admissible interval at the next plan time and
    halved until that holds; at most ``MAX_RATE_CHANGE`` (no step to rest in one tick from a
    crawl, where the plan's velocity is too small to bound it)."""
    end = float(sched.t[-1])
    tau_next = min(tau + s * dt, end)
    _, v, a, _ = sample_at(sched.t, sched.p, sched.v, sched.a, tau_next)
    lo, _ = admissible_rate_change(v, a, s, a_max)
    ds = max(lo if math.isfinite(lo) else -MAX_RATE_CHANGE, -s / dt, -MAX_RATE_CHANGE)
    ds = min(ds, 0.0)
    for _ in range(30):
        s_new = max(0.0, s + ds * dt)
        if _acceleration_ok(v, a, s_new, (s_new - s) / dt, a_max):
            break
        ds *= 0.5
    else:
        s_new = s
    tau_new = min(tau + 0.5 * (s + s_new) * dt, end)
    return tau_new, s_new, (s_new - s) / dt


def stop_point(sched: Schedule, tau: float, s: float, dt: float, a_max: float) -> float:
    """The plan time (s) at which a stop begun at plan time ``tau`` with rate ``s`` comes to
    rest (``inf`` if it would not within ``MAX_BRAKE_S``)."""
    steps = 0
    while s > 0.0:
        if steps * dt > MAX_BRAKE_S:
            return math.inf
        tau, s, _ = brake_step(sched, tau, s, a_max, dt)
        steps += 1
    return tau


def latest_brake_tick(sched: Schedule, j_from: int, t_safe: float | None, a_max: float) -> int | None:
    """The last tick ``j >= j_from`` of the plan's own timing (tick j at plan time ``t[j]``, rate
    1) from which a stop comes to rest by plan time ``t_safe``; None when not even ``j_from``'s
    does (or ``t_safe`` is None: nothing before the exit fits)."""
    if t_safe is None:
        return None
    dt = sched.period
    last = len(sched.t) - 1

    def ok(j: int) -> bool:
        return stop_point(sched, float(sched.t[j]), 1.0, dt, a_max) <= t_safe

    if j_from > last or not ok(j_from):
        return None
    lo, hi = j_from, int(np.searchsorted(sched.t, t_safe, side="right")) - 1  # a stop ends after it starts
    hi = max(lo, min(hi, last))
    while lo < hi:  # the stop point grows with the start: bisect for the last start that fits
        mid = (lo + hi + 1) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo


__all__ = ["MAX_BRAKE_S", "MAX_RATE_CHANGE", "brake_step", "latest_brake_tick", "stop_point"]
