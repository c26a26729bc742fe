"""``coordinates_series``'s branch following, vectorized, against the per-sample loop it
replaced (kept here as the reference): the same numbers, bit for bit (plan ids hash q)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.model.kinematics import _follow_branches


def reference(lam1, lam2, sd, prev_sd, prev_swapped):
    lam1, lam2, sd = lam1.copy(), lam2.copy(), sd.copy()
    for k in range(len(sd)):
        if abs(lam1[k] - lam2[k]) <= 1e-9:
            sd[k] = prev_sd
            if prev_swapped:
                lam1[k], lam2[k] = lam2[k], lam1[k]
            continue
        cands = []
        for swapped, base in ((False, sd[k]), (True, sd[k] + np.pi / 2)):
            val = base + np.pi * np.round((prev_sd - base) / np.pi)
            cands.append((abs(val - prev_sd), swapped, val))
        _, swapped, val = min(cands)
        sd[k] = val
        if swapped:
            lam1[k], lam2[k] = lam2[k], lam1[k]
        prev_sd, prev_swapped = val, swapped
    return lam1, lam2, sd


def vectorized(lam1, lam2, sd, prev_sd, prev_swapped):
    out, sw = _follow_branches(lam1, lam2, sd, prev_sd, prev_swapped)
    return np.where(sw, lam2, lam1), np.where(sw, lam1, lam2), out


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 200), degenerate=st.floats(0, 0.6), jump=st.floats(0.01, 3.0),
       prev_sd=st.floats(-7, 7), prev_swapped=st.booleans())
def test_the_same_numbers_as_the_loop(seed, n, degenerate, jump, prev_sd, prev_swapped):
    rng = np.random.default_rng(seed)
    lam1 = 1 + rng.random(n)
    lam2 = np.where(rng.random(n) < degenerate, lam1, 1 + rng.random(n))  # runs where lambda1 = lambda2
    sd = np.cumsum(rng.normal(0, jump, n))
    sd = (sd + np.pi / 2) % np.pi - np.pi / 2  # as polar_coordinates gives it
    want = reference(lam1, lam2, sd, prev_sd, prev_swapped)
    got = vectorized(lam1, lam2, sd, prev_sd, prev_swapped)
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(w, g)


@pytest.mark.parametrize("prev_swapped", [False, True])
def test_all_degenerate_holds_the_start(prev_swapped):
    lam = np.ones(5)
    got = vectorized(lam, lam.copy(), np.zeros(5), 0.3, prev_swapped)
    assert np.array_equal(got[2], np.full(5, 0.3))
