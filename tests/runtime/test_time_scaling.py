"""The plan clock that slows down while a cell lags (runtime.streaming.time_scaling)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.errors import BadInput
from runtime.streaming.time_scaling import PlanClock, ScalingSettings, admissible_rate_change, sample_at, target_rate

S = ScalingSettings()


@pytest.mark.parametrize("error, want", [(None, 1.0), (0.0, 1.0), (0.02, 1.0), (0.06, 1.0 - 0.75 * 0.5), (0.10, 0.25), (3.0, 0.25)])
def test_target_rate_falls_linearly_with_the_error(error, want):
    assert target_rate(error, S) == pytest.approx(want)


@pytest.mark.parametrize("kwargs, match", [
    ({"s_min": 1.0}, r"s_min must be < 1"),
    ({"s_min": 0.0}, r"s_min must be a finite number > 0, got 0\.0"),
    ({"error_start_m": 0.1, "error_full_m": 0.05}, r"error_full_m \(0\.05\) must exceed error_start_m \(0\.1\)"),
    ({"rate_max": float("inf")}, r"rate_max must be a finite number > 0"),
])
def test_settings_refusals(kwargs, match):
    with pytest.raises(BadInput, match=match):
        ScalingSettings(**kwargs)


vec = st.tuples(st.floats(-1, 1), st.floats(-1, 1))


@settings(max_examples=300, deadline=None)
@example(v=[(0.0, 0.0), (0.0, 0.0), (0.0, 1.0)], a=[(0.0, 0.0), (0.0, 1.0), (0.0, 1.0), (0.0, 0.0), (0.0, 0.0)], s=1.0)
@given(v=st.lists(vec, min_size=1, max_size=5), a=st.lists(vec, min_size=5, max_size=5), s=st.floats(0.2, 1.0))
def test_admissible_interval_holds_zero_and_its_ends_are_tight(v, a, s):
    a_max = 0.3
    V = np.array(v, float)
    A = np.array(a[: len(v)], float)
    norms = np.linalg.norm(A, axis=1)
    A = np.where(norms[:, None] > a_max, A * (a_max / np.maximum(norms, 1e-300))[:, None], A)  # a plan within a_max
    lo, hi = admissible_rate_change(V, A, s, a_max)
    assert lo <= 0.0 <= hi
    for x in (lo, hi):
        if math.isfinite(x):
            acc = np.linalg.norm(A * s * s + V * x, axis=1)
            assert acc.max() <= a_max * (1 + 1e-9)
            assert acc.max() >= a_max * (1 - 1e-6)  # an end is where some cell reaches a_max


def test_clock_runs_at_the_plans_pace_without_errors():
    clock = PlanClock(S, a_max=0.3)
    v, a = np.array([[0.2, 0.0]]), np.zeros((1, 2))
    for _ in range(100):
        clock.step(0.02, None, v, a)
    assert clock.tau == pytest.approx(2.0) and clock.s == 1.0 and clock.s_lowest == 1.0


def test_clock_slows_within_its_rate_and_the_acceleration_limit_then_recovers():
    clock = PlanClock(S, a_max=0.3)
    v, a = np.array([[0.25, 0.0], [0.0, -0.1]]), np.array([[0.05, 0.0], [0.0, 0.1]])
    rates = [clock.s]
    for _ in range(200):  # a large error for 4 s
        clock.step(0.02, 0.5, v, a)
        rates.append(clock.s)
        acc = np.linalg.norm(a * clock.s ** 2 + v * clock.ds, axis=1)
        assert acc.max() <= 0.3 * (1 + 1e-9)
    assert min(rates) == pytest.approx(S.s_min) and clock.s_lowest == pytest.approx(S.s_min)
    assert max(abs(b - c) for b, c in itertools.pairwise(rates)) <= S.rate_max * 0.02 + 1e-12
    for _ in range(200):  # caught up
        clock.step(0.02, 0.0, v, a)
    assert clock.s == pytest.approx(1.0)


def test_sample_at_matches_the_samples_and_expands_between():
    t = np.array([0.0, 0.1, 0.2])
    p = np.array([[[0.0, 0.0]], [[0.01, 0.0]], [[0.04, 0.0]]])
    v = np.array([[[0.0, 0.0]], [[0.2, 0.0]], [[0.4, 0.0]]])
    a = np.full((3, 1, 2), [2.0, 0.0])
    for k, tk in enumerate(t):
        pk, vk, ak, idx = sample_at(t, p, v, a, float(tk))
        assert idx == k and pk == pytest.approx(p[k]) and vk == pytest.approx(v[k]) and ak == pytest.approx(a[k])
    pm, vm, _, _ = sample_at(t, p, v, a, 0.05)
    assert pm[0, 0] == pytest.approx(0.5 * 2.0 * 0.05 ** 2) and vm[0, 0] == pytest.approx(0.1)
