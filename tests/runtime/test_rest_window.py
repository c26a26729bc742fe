"""The at-rest test (runtime.vehicle.rest_window) against the noise the rig's motion capture shows.

Noise models, measured on the seven-cell walkthrough rig at rest (issue 20): the powered cells'
motion capture scatters 1 mm (the simulator's ``mocap_noise``) per axis, white; the payload
cells' 7-10 mm, each value held for two samples (the simulator places them from the gateway's
50 Hz elbow angles, whose 2 mrad potentiometer noise the flat triangle of a payload cell and
its two motorized neighbours amplifies about 3.4 m/rad; motion capture at 100 Hz). Seeded
Monte Carlo: thousands of windows per case, so a test that passes here says the probability
of a wrong verdict is small, not only that one draw was lucky.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.vehicle.rest_window import MIN_SAMPLES, cell_window, detect_speed, rest_problem

WINDOW_S = 2.0  # MeasureSettings.rest_window_s
REST_SPEED = 0.005
Z = 5.0
FLOOR = 0.001
MAX_NOISE = 0.03

# (sigma m, samples each value is held for)
NOISE = {"powered 1 mm": (0.001, 1), "payload 7 mm held": (0.007, 2), "payload 10 mm held": (0.010, 2),
         "quiet 0.2 mm": (0.0002, 1)}


def window(rng, sigma: float, hold: int, v=(0.0, 0.0), hz: float = 100.0, jitter_s: float = 0.0):
    n = int(WINDOW_S * hz)
    t = 1.7e9 + np.arange(n) / hz + rng.normal(0.0, jitter_s, n)
    noise = np.repeat(rng.normal(0.0, sigma, (n // hold + 1, 2)), hold, axis=0)[:n]
    xy = np.array([0.3, -5.0]) + np.outer(t - t[0], v) + noise
    return [(float(t[i]), float(xy[i, 0]), float(xy[i, 1])) for i in range(n)]


@pytest.mark.parametrize("case", sorted(NOISE))
def test_a_cell_at_rest_is_recognised_every_time(case):
    sigma, hold = NOISE[case]
    rng = np.random.default_rng(20)
    refused = []
    for _ in range(2000):
        w = cell_window(5, window(rng, sigma, hold, jitter_s=0.002), WINDOW_S, FLOOR)
        problem = rest_problem(w, REST_SPEED, Z, MAX_NOISE)
        if problem:
            refused.append(problem)
    assert not refused, refused[:3]


@pytest.mark.parametrize("case", sorted(NOISE))
def test_a_cell_creeping_below_the_rest_speed_is_at_rest(case):
    sigma, hold = NOISE[case]
    rng = np.random.default_rng(21)
    for k in range(500):
        a = 2 * math.pi * k / 500
        w = cell_window(5, window(rng, sigma, hold, v=(REST_SPEED * math.cos(a), REST_SPEED * math.sin(a))), WINDOW_S, FLOOR)
        assert rest_problem(w, REST_SPEED, Z, MAX_NOISE) is None


@pytest.mark.parametrize("case", sorted(NOISE))
def test_a_moving_cell_is_refused_above_its_detection_speed(case):
    sigma, hold = NOISE[case]
    rng = np.random.default_rng(22)
    at_rest = cell_window(5, window(rng, sigma, hold), WINDOW_S, FLOOR)
    speed = detect_speed(at_rest, REST_SPEED, Z)
    for k in range(500):
        a = 2 * math.pi * k / 500
        w = cell_window(5, window(rng, sigma, hold, v=(speed * math.cos(a), speed * math.sin(a))), WINDOW_S, FLOOR)
        problem = rest_problem(w, REST_SPEED, Z, MAX_NOISE)
        assert problem is not None and problem.startswith("moving at "), (k, w)


def test_detection_speeds_at_the_rigs_noise():
    """What the documentation promises (docs/runtime.md, goto): a powered cell moving faster
    than 7 mm/s, a payload cell faster than 3.5 cm/s, is always refused."""
    rng = np.random.default_rng(23)
    worst = {case: max(detect_speed(cell_window(1, window(rng, *NOISE[case]), WINDOW_S, FLOOR), REST_SPEED, Z)
                       for _ in range(100)) for case in NOISE}
    assert worst["powered 1 mm"] < 0.007 and worst["quiet 0.2 mm"] < 0.007
    assert worst["payload 7 mm held"] < 0.03 and worst["payload 10 mm held"] < 0.035


@pytest.mark.parametrize("case", sorted(NOISE))
def test_the_standard_errors_match_the_scatter(case):
    """The estimates scatter as their standard errors say (never much more: the tests would
    refuse a cell at rest; at most 1.5 x less: a correlation counted conservatively)."""
    sigma, hold = NOISE[case]
    rng = np.random.default_rng(24)
    ws = [cell_window(5, window(rng, sigma, hold), WINDOW_S, FLOOR) for _ in range(1000)]
    v = np.array([w.velocity for w in ws])
    mean = np.array([w.mean for w in ws])
    se_v = float(np.mean([w.se_v for w in ws]))
    se_mean = float(np.mean([w.se_mean for w in ws]))
    assert 1.0 <= se_v / float(v.std(axis=0).max()) <= 1.5 or sigma < FLOOR
    assert 1.0 <= se_mean / float(mean.std(axis=0).max()) <= 1.5 or sigma < FLOOR
    if sigma >= FLOOR:
        assert np.mean([w.sigma for w in ws]) == pytest.approx(sigma, rel=0.05)


def test_shaking_and_too_few_samples():
    rng = np.random.default_rng(25)
    w = cell_window(6, window(rng, 0.05, 1), WINDOW_S, FLOOR)
    problem = rest_problem(w, REST_SPEED, Z, MAX_NOISE)
    assert problem is not None and problem.startswith("its motion capture scatters 5") and "moving or shaking" in problem
    few = window(rng, 0.001, 1, hz=(MIN_SAMPLES - 1) / WINDOW_S)
    assert cell_window(6, few, WINDOW_S, FLOOR) is None
    assert cell_window(6, [], WINDOW_S, FLOOR) is None
    same_instant = [(1.0, 0.0, 0.0)] * 20
    assert cell_window(6, same_instant, WINDOW_S, FLOOR) is None
    # only the last WINDOW_S of capture time counts: an old excursion is forgotten
    old = [(t - 5.0, x + 1.0, y) for t, x, y in window(rng, 0.001, 1)]
    w = cell_window(6, old + window(rng, 0.001, 1), WINDOW_S, FLOOR)
    assert w is not None and rest_problem(w, REST_SPEED, Z, MAX_NOISE) is None and abs(w.mean[0] - 0.3) < 0.001


def test_the_window_grows_when_the_poses_come_slowly():
    """A loaded machine delivered 6 poses in 2 s (load average 31): the newest ten, over up to
    5 s, are used; at rest still passes, a moving cell is still refused."""
    rng = np.random.default_rng(26)
    slow = [(t, x, y) for t, x, y in window(rng, 0.001, 1, hz=3.0)]  # 6 poses in the 2 s window
    assert cell_window(2, slow, WINDOW_S, FLOOR) is None
    assert cell_window(2, slow, WINDOW_S, FLOOR, max_window_s=5.0) is None  # ten do not exist yet
    longer = [(t - 3.0, x, y) for t, x, y in window(rng, 0.001, 1, hz=3.0)] + slow
    w = cell_window(2, longer, WINDOW_S, FLOOR, max_window_s=5.0)
    assert w is not None and w.n == MIN_SAMPLES and w.span_s > WINDOW_S
    assert rest_problem(w, REST_SPEED, Z, MAX_NOISE) is None
    assert cell_window(2, longer, WINDOW_S, FLOOR, max_window_s=2.5) is None  # ten poses span more than that
    moving = [(t, x + 0.02 * (t - 1.7e9), y) for t, x, y in longer]
    problem = rest_problem(cell_window(2, moving, WINDOW_S, FLOOR, max_window_s=5.0), REST_SPEED, Z, MAX_NOISE)
    assert problem is not None and problem.startswith("moving at 0.020 m/s")
