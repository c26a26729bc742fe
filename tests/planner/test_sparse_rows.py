"""SparseRows, the triplet matrices the constraint factories build: each operation against
scipy.sparse on random matrices with duplicate entries."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from planner.solvers.sparse_rows import SparseRows


def _random(rng: np.random.Generator, rows: int = 7, cols: int = 5, nnz: int = 20) -> SparseRows:
    # duplicates on purpose: a (row, column) drawn twice adds up
    return SparseRows.of(rng.normal(size=nnz), rng.integers(0, rows, nnz), rng.integers(0, cols, nnz), (rows, cols))


@pytest.mark.parametrize("seed", range(5))
def test_each_operation_is_what_scipy_gives(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = _random(rng), _random(rng)
    A, B = a.tocsr(), b.tocsr()
    z = rng.normal(size=5)
    assert np.allclose(a @ z, A @ z)
    assert np.allclose((a + b).toarray(), (A + B).toarray())
    assert np.allclose((a - 2.5 * b).toarray(), (A - 2.5 * B).toarray())
    assert np.allclose((-a).toarray(), -A.toarray())
    order = rng.permutation(7)[:4]
    assert np.allclose(a.take(order).toarray(), A[order].toarray())
    d = rng.normal(size=7)
    assert np.allclose(a.scaled(d).toarray(), (sp.diags(d) @ A).toarray())
    group = np.arange(7) // 2
    S = sp.csr_matrix((np.ones(7), (group, np.arange(7))), shape=(4, 7))
    assert np.allclose(a.grouped(group, 4).toarray(), (S @ A).toarray())
    M = rng.normal(size=(3, 7)) * (rng.random((3, 7)) < 0.5)
    assert np.allclose(a.left(M).toarray(), M @ A.toarray())
    assert np.allclose(SparseRows.stack([a, b]).toarray(), sp.vstack([A, B]).toarray())


ERRORS = [
    (lambda: SparseRows.of(np.ones(2), np.zeros(3), np.zeros(2), (1, 1)), r"triplets of different lengths: 2 values, 3 rows, 2 columns"),
    (lambda: SparseRows.empty(2, 3) + SparseRows.empty(3, 3), r"shapes differ: \(2, 3\) and \(3, 3\)"),
    (lambda: SparseRows.stack([SparseRows.empty(2, 3), SparseRows.empty(2, 4)]), r"stacked rows need one column count, got \[3, 4\]"),
    (lambda: SparseRows.empty(3, 2).take([0, 0]), r"take: a row chosen twice"),
    (lambda: SparseRows.empty(3, 2).left(np.ones((2, 2))), r"left factor must be \(m, 3\), got \(2, 2\)"),
]


@pytest.mark.parametrize("make,message", ERRORS)
def test_mismatched_operands_are_named(make, message) -> None:
    with pytest.raises(ValueError, match=message):
        make()
