"""The streamer's clocks: the plan time (s) of each tick, and the rate it runs at.

One tick loop (``runtime.streaming.streamer``) with one of three clocks: the plan's own timing (tick k
is sample k, exact), time scaling while a cell lags (``runtime.streaming.time_scaling.PlanClock``), and
braking to rest on the path (``runtime.streaming.braking``). Each gives ``tau`` (plan time, s), ``s`` (its
rate) and ``ds`` (the rate's change, 1/s) for the setpoint of the current tick, the tick's own
time from the start, whether this tick is the last, and ``advance``.
"""

from __future__ import annotations

import numpy as np

from runtime.streaming.braking import brake_step
from runtime.streaming.schedule import Schedule
from runtime.streaming.time_scaling import PlanClock, ScalingSettings


class PlanTiming:
    """The plan's own timing: tick j is sample j (exact samples, seq = j)."""

    nominal = True

    def __init__(self, sched: Schedule) -> None:
        self.sched, self.j = sched, 0
        self.s, self.ds = 1.0, 0.0

    @property
    def tau(self) -> float:
        return float(self.sched.t[self.j])

    def tick_time(self, j: int) -> float:
        return float(self.sched.t[j])

    def at_end(self) -> bool:
        return self.j >= len(self.sched.t) - 1

    def advance(self, dt: float, error: float | None, v: np.ndarray, a: np.ndarray) -> None:
        self.j += 1


class ScaledTiming:
    """``runtime.streaming.time_scaling.PlanClock``: one tick per period at a plan time that slows while a
    cell lags."""

    nominal = False

    def __init__(self, sched: Schedule, scaling: ScalingSettings, a_max: float) -> None:
        self.sched, self.clock = sched, PlanClock(scaling, a_max)

    tau = property(lambda self: min(self.clock.tau, float(self.sched.t[-1])))
    s = property(lambda self: self.clock.s)
    ds = property(lambda self: self.clock.ds)

    def tick_time(self, j: int) -> float:
        return j * self.sched.period

    def at_end(self) -> bool:
        return self.clock.tau >= float(self.sched.t[-1]) - 1e-9

    def advance(self, dt: float, error: float | None, v: np.ndarray, a: np.ndarray) -> None:
        self.clock.step(dt, error, v, a)


class BrakingTiming:
    """Braking to rest on the path from plan time ``tau`` at rate ``s`` (``runtime.streaming.braking``)."""

    nominal = False

    def __init__(self, sched: Schedule, tau: float, s: float, a_max: float) -> None:
        self.sched, self.tau, self.s, self.ds, self.a_max = sched, tau, s, 0.0, a_max

    def tick_time(self, j: int) -> float:
        return j * self.sched.period

    def at_end(self) -> bool:
        return self.s <= 0.0

    def advance(self, dt: float, error: float | None, v: np.ndarray, a: np.ndarray) -> None:
        self.tau, self.s, self.ds = brake_step(self.sched, self.tau, self.s, self.a_max, dt)


__all__ = ["BrakingTiming", "PlanTiming", "ScaledTiming"]
