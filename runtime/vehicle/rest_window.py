"""Is a cell at rest, and where: statistics of a window of its motion capture.

Model: over the window (``MeasureSettings.rest_window_s``, by capture time; the span of the
newest ``MIN_SAMPLES`` poses when fewer came in it, up to the cache's 5 s: a motion capture
slowed by a loaded machine, 6 poses in 2 s seen at a load average of 31) the cell moves at a
constant velocity ``v`` and each sample carries zero-mean noise of standard deviation
``sigma`` per axis. Per axis a least-squares line ``p(t) = mean + v (t - t_mean)`` gives the
window mean and the velocity; ``sigma`` is estimated from the residuals about the line (n - 2
degrees of freedom; both axes pooled), never below ``noise_floor_m`` (the motion capture's own
noise). Correlated samples (a measurement held for two samples: the simulator places the
payload cells from the gateway's 50 Hz elbow angles, its motion capture runs at 100 Hz) count
as fewer independent ones: ``n_eff = n (1 - rho) / (1 + rho)`` with ``rho`` the lag-1
autocorrelation of the residuals (clipped to [0, 0.9]). Standard errors (per axis):

    se_mean = sigma / sqrt(n_eff)                      (m)
    se_v    = sigma / sqrt(sum (t - t_mean)^2) * sqrt(n / n_eff)   (m/s)

The 2-D error of an estimate exceeds ``z`` standard errors with probability ``exp(-z^2 / 2)``
(3.7e-6 for z = 5). Tests (``rest_problem``): a cell is moving when ``|v| > rest_speed + z
se_v``, so a cell at rest (or creeping slower than ``rest_speed``) passes except with that
probability, and one moving faster than ``rest_speed + 2 z se_v`` (``detect_speed``) is
refused except with that probability; a cell whose samples scatter more than ``max_noise_m``
is refused as shaking. Units: m, s, m/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MIN_SAMPLES = 10  # fewer poses in the window: not enough to tell


@dataclass(frozen=True)
class CellWindow:
    """The estimates of one cell over its window: ``n`` samples over ``span_s`` (capture
    time), window ``mean`` position (m), ``velocity`` (m/s), noise ``sigma`` (m, per axis, at
    least the floor), ``n_eff`` independent samples, standard errors ``se_mean`` (m) and
    ``se_v`` (m/s) per axis."""

    cell: int
    n: int
    span_s: float
    mean: tuple[float, float]
    velocity: tuple[float, float]
    sigma: float
    n_eff: float
    se_mean: float
    se_v: float

    @property
    def speed(self) -> float:
        return math.hypot(*self.velocity)


def cell_window(cell: int, samples: Sequence[tuple[float, float, float]], window_s: float,
                noise_floor_m: float, max_window_s: float | None = None) -> CellWindow | None:
    """The estimates from ``samples`` (capture time s, x m, y m) captured within ``window_s``
    of the newest one, or from the newest ``MIN_SAMPLES`` when fewer are there and they lie
    within ``max_window_s`` (a motion capture slowed down by a loaded machine: the window
    grows); None without enough samples."""
    if not samples:
        return None
    a = np.asarray(samples, dtype=float)
    a = a[np.argsort(a[:, 0], kind="stable")]
    inside = a[a[:, 0] >= a[-1, 0] - window_s]
    if len(inside) < MIN_SAMPLES and max_window_s is not None and len(a) >= MIN_SAMPLES:
        inside = a[-MIN_SAMPLES:]
        if inside[-1, 0] - inside[0, 0] > max_window_s:
            return None
    a = inside
    n = len(a)
    if n < MIN_SAMPLES:
        return None
    t = a[:, 0] - a[:, 0].mean()
    stt = float(t @ t)
    if stt <= 0.0:  # every sample stamped at the same instant: no time base for a velocity
        return None
    xy = a[:, 1:3]
    mean = xy.mean(axis=0)
    v = (t @ (xy - mean)) / stt
    res = xy - mean - np.outer(t, v)
    sigma = max(noise_floor_m, math.sqrt(float((res * res).sum()) / (2 * (n - 2))))
    rho = _lag1_autocorrelation(res)
    n_eff = n * (1.0 - rho) / (1.0 + rho)
    return CellWindow(cell, n, float(a[-1, 0] - a[0, 0]), (float(mean[0]), float(mean[1])), (float(v[0]), float(v[1])),
                      sigma, n_eff, sigma / math.sqrt(n_eff), sigma / math.sqrt(stt) * math.sqrt(n / n_eff))


def _lag1_autocorrelation(res: np.ndarray) -> float:
    """Lag-1 autocorrelation of the residuals, both axes pooled, clipped to [0, 0.9]."""
    den = float((res * res).sum())
    if den <= 0.0:
        return 0.0
    num = float((res[1:] * res[:-1]).sum())
    return min(0.9, max(0.0, num / den))


def speed_limit(w: CellWindow, rest_speed: float, z: float) -> float:
    """The speed (m/s) above which the cell counts as moving: ``rest_speed + z se_v``."""
    return rest_speed + z * w.se_v


def detect_speed(w: CellWindow, rest_speed: float, z: float) -> float:
    """The speed (m/s) above which a moving cell is refused except with probability exp(-z^2/2)."""
    return rest_speed + 2 * z * w.se_v


def rest_problem(w: CellWindow, rest_speed: float, z: float, max_noise_m: float) -> str | None:
    """Why the cell is not at rest (one phrase naming the numbers), or None."""
    if w.sigma > max_noise_m:
        return (f"its motion capture scatters {1e3 * w.sigma:.1f} mm (sigma) over the last {w.span_s:.2f} s "
                f"(at rest: <= {1e3 * max_noise_m:.0f} mm): moving or shaking")
    limit = speed_limit(w, rest_speed, z)
    if w.speed > limit:
        return (f"moving at {w.speed:.3f} m/s over the last {w.span_s:.2f} s (at rest: <= {rest_speed:g} m/s + {z:g} "
                f"standard errors = {limit:.3f} m/s; noise {1e3 * w.sigma:.1f} mm)")
    return None


__all__ = ["CellWindow", "MIN_SAMPLES", "cell_window", "detect_speed", "rest_problem", "speed_limit"]
