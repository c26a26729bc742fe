"""Models of the simulated hardware, stepped with an explicit time step ``dt`` (s).

Robot: a planar double integrator whose velocity follows the commanded one through a first
order lag ``tau`` (s) with the acceleration saturated at ``a_max`` (m/s^2), plus a random walk
on the position while it moves (``noise`` m/sqrt(s) at and above ``slip_speed`` m/s, scaled by
speed / slip_speed below it): wheels slip as they roll, a stopped robot does not creep (before,
the walk ran at rest too: an idle vehicle drifted out of shape, ~2 cm per robot in 2 minutes,
and its fitted strain passed lambda_max). Servo: a first-order lag ``tau`` towards the target
angle with the rate saturated at ``rate_max`` (rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.errors import BadInput


@dataclass(frozen=True)
class SimSettings:
    """Simulation rates (Hz), robot lag (s) and acceleration limit as a multiple of the
    vehicle's ``a_max``, servo lag (s) and rate limit as a multiple of ``elbow_rate_max``,
    noise: position random walk while moving (m/sqrt(s), full at ``slip_speed`` m/s and faster,
    none at rest), motion-capture position (m) and yaw (rad) sigmas.
    ``speed_factors``: robots slower than commanded (a weak or worn drive), for tests of how
    the system copes with a cell that falls behind.
    ``command_timeout_s``: a robot-side command watchdog (s): a robot whose last command is
    older stops (commanded zero). None (default) = like the ROSMASTER X3 driver, which has no
    timeout and keeps the last command forever."""

    physics_hz: float = 200.0
    mocap_hz: float = 100.0
    robot_tau: float = 0.05
    accel_factor: float = 2.0
    servo_tau: float = 0.05
    servo_rate_factor: float = 2.0
    process_noise: float = 0.002
    slip_speed: float = 0.05
    mocap_noise: float = 0.001
    yaw_noise: float = 0.002
    command_timeout_s: float | None = None
    speed_factors: tuple[tuple[int, float], ...] = ()  # (cell, f): that robot moves at f x its command (a weak drive)

    def __post_init__(self) -> None:
        for cell, f in self.speed_factors:
            if not (isinstance(f, (int, float)) and math.isfinite(f) and 0 < f <= 1):
                raise BadInput(f"sim: speed factor of cell {cell} must be in (0, 1], got {f!r}")
        if self.command_timeout_s is not None and not (math.isfinite(self.command_timeout_s) and self.command_timeout_s > 0):
            raise BadInput(f"sim: command_timeout_s must be a finite number > 0 or None, got {self.command_timeout_s!r}")
        for name in ("physics_hz", "mocap_hz", "robot_tau", "accel_factor", "servo_tau", "servo_rate_factor", "slip_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"sim: {name} must be a finite number > 0, got {v!r}")
        for name in ("process_noise", "mocap_noise", "yaw_noise"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"sim: {name} must be a finite number >= 0, got {v!r}")
        if self.mocap_hz > self.physics_hz:
            raise BadInput(f"sim: mocap_hz ({self.mocap_hz}) must not exceed physics_hz ({self.physics_hz})")


class Robot:
    """One omnidirectional robot (world-frame velocity command, no command timeout)."""

    def __init__(self, p: tuple[float, float], a_max: float, tau: float, noise: float, rng: np.random.Generator,
                 slip_speed: float = 0.05) -> None:
        self.p = np.array(p, dtype=float)
        self.v = np.zeros(2)
        self.yaw = 0.0
        self.a_max, self.tau, self.noise, self.rng, self.slip_speed = a_max, tau, noise, rng, slip_speed

    def step(self, v_cmd: np.ndarray, dt: float) -> None:
        acc = (np.asarray(v_cmd, float) - self.v) / max(self.tau, dt)
        n = float(np.hypot(*acc))
        if n > self.a_max:
            acc *= self.a_max / n
        v_new = self.v + acc * dt
        v_mean = 0.5 * (self.v + v_new)
        slip = min(1.0, float(np.hypot(*v_mean)) / self.slip_speed)
        self.p = self.p + v_mean * dt + slip * self.noise * math.sqrt(dt) * self.rng.standard_normal(2)
        self.v = v_new


class Servo:
    """One elbow servo: angle (rad) following its target."""

    def __init__(self, angle: float, tau: float, rate_max: float) -> None:
        self.angle = float(angle)
        self.target = float(angle)
        self.tau, self.rate_max = tau, rate_max

    def step(self, dt: float) -> None:
        rate = (self.target - self.angle) / max(self.tau, dt)
        rate = max(-self.rate_max, min(self.rate_max, rate))
        self.angle += rate * dt
