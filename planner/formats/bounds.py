"""Bounds on the work a request may cause, in one place (``settings.WorkBounds``).

Checked before anything large is allocated, for the CLI and the service alike: document
nesting, cells, regions and vertices, coordinate magnitudes against the vehicle's size, the
physical ranges of the limits (a request may only tighten the vehicle's), the sample rate, a
requested duration and the number of samples a plan would have.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from planner.errors import BadInput
from planner.settings import BOUNDS, WorkBounds

# direction in which a request's limit may move from the vehicle's: +1 only lower, -1 only higher
TIGHTER = {"v_max": 1, "a_max": 1, "elbow_rate_max": 1, "lambda_max": 1, "elbow_max_deg": 1, "elbow_min_deg": -1}


def check_depth(value: Any, where: str, bounds: WorkBounds = BOUNDS) -> None:
    """Nesting of a parsed document at most ``max_json_depth`` (iterative: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if depth > bounds.max_json_depth:
            raise BadInput(f"{where}: nested deeper than {bounds.max_json_depth} levels")
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for v in item.values())
        elif isinstance(item, (list, tuple)):
            stack.extend((v, depth + 1) for v in item)


def check_count(n: int, limit: int, where: str, what: str) -> None:
    if n > limit:
        raise BadInput(f"{where}: {n} {what}, more than the {limit} allowed")


def check_range(value: float, bound: tuple[float, float], where: str, unit: str = "") -> None:
    lo, hi = bound
    if not lo <= value <= hi:
        raise BadInput(f"{where}: {value:g}{unit} outside the allowed range [{lo:g}, {hi:g}]{unit}")


def check_limits(limits: Any, where: str, bounds: WorkBounds = BOUNDS) -> None:
    """Physical ranges of a vehicle's limits."""
    for key, unit in (("v_max", " m/s"), ("a_max", " m/s^2"), ("elbow_rate_max", " rad/s"), ("lambda_max", ""), ("clearance", " m")):
        check_range(getattr(limits, key), getattr(bounds, key), f"{where}.{key}", unit)


def check_tightened(requested: dict[str, Any], vehicle_limits: Any, where: str) -> None:
    """A request's limits may only tighten the vehicle's (the clearance is free)."""
    for key, sign in TIGHTER.items():
        if key not in requested:
            continue
        mine, theirs = float(requested[key]), float(getattr(vehicle_limits, key))
        if sign * (mine - theirs) > 1e-12:
            word = "above" if sign > 0 else "below"
            raise BadInput(f"{where}.{key}: {mine:g} is {word} the vehicle's {theirs:g}; a request may only tighten the vehicle's limits")


def vehicle_size(vehicle: Any) -> float:
    """Circumradius of the reference cells about their centroid plus r (m)."""
    ref = vehicle.reference
    return float(np.linalg.norm(ref - ref.mean(axis=0), axis=1).max()) + vehicle.cell_radius


def check_extent(points: Iterable[tuple[str, tuple[float, float]]], vehicle: Any, bounds: WorkBounds = BOUNDS) -> None:
    """Every named point within ``max_extent`` vehicle sizes of the origin."""
    size = vehicle_size(vehicle)
    limit = bounds.max_extent * size
    for where, (x, y) in points:
        r = math.hypot(x, y)
        if r > limit:
            raise BadInput(f"{where}: ({x:g}, {y:g}) is {r:.4g} m from the origin, more than {bounds.max_extent:g} vehicle sizes "
                           f"({limit:.4g} m)")


def check_rate(rate_hz: float, where: str = "rate", bounds: WorkBounds = BOUNDS) -> float:
    if not (isinstance(rate_hz, (int, float)) and not isinstance(rate_hz, bool) and math.isfinite(rate_hz)):
        raise BadInput(f"{where}: must be a finite number of Hz, got {rate_hz!r}")
    check_range(float(rate_hz), (bounds.min_rate_hz, bounds.max_rate_hz), where, " Hz")
    return float(rate_hz)


def check_duration(duration: float, where: str, bounds: WorkBounds = BOUNDS) -> None:
    if not (math.isfinite(duration) and 0 < duration <= bounds.max_duration_s):
        raise BadInput(f"{where}: {duration:g} s outside (0, {bounds.max_duration_s:g}] s")


def check_samples(duration: float, rate_hz: float, why: str, bounds: WorkBounds = BOUNDS) -> None:
    """A plan of ``duration`` (s) at ``rate_hz`` within ``max_samples``."""
    n = duration * rate_hz + 1
    if not n <= bounds.max_samples:
        raise BadInput(f"{why}: {duration:.4g} s at {rate_hz:g} Hz is {n:.4g} samples, more than the {bounds.max_samples} allowed "
                       "(lower the rate or split the trip)")


def wrap(angle: float, period: float, near: float = 0.0) -> float:
    """``angle`` moved by whole periods to within half a period of ``near``."""
    return near + (angle - near + period / 2) % period - period / 2
