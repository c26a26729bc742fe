"""Sparse rows as (row, column, value) triplets: what the constraint factories build.

A convex program here is assembled from about a hundred small blocks per SOCP, rebuilt at
every iteration. scipy's sparse constructors check their input on every call (about 50 us
each, a fifth of a warm replan); the blocks need only stacking, sums, row selection and
scaling, which on triplets are concatenations and index maps. Duplicate (row, column)
entries are sums, as in a COO matrix; the program's assembly into CSC adds them up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True, eq=False)
class SparseRows:
    """A (rows, cols) matrix: entry ``v[k]`` at ``(r[k], c[k])``; duplicates add up."""

    r: np.ndarray  # int64
    c: np.ndarray  # int64
    v: np.ndarray  # float64
    shape: tuple[int, int]

    @staticmethod
    def of(v: np.ndarray, r: np.ndarray, c: np.ndarray, shape: tuple[int, int]) -> "SparseRows":
        v = np.asarray(v, float).ravel()
        r, c = np.asarray(r, np.int64).ravel(), np.asarray(c, np.int64).ravel()
        if not len(v) == len(r) == len(c):
            raise ValueError(f"triplets of different lengths: {len(v)} values, {len(r)} rows, {len(c)} columns")
        return SparseRows(r, c, v, (int(shape[0]), int(shape[1])))

    @staticmethod
    def empty(rows: int, cols: int) -> "SparseRows":
        none = np.zeros(0, np.int64)
        return SparseRows(none, none, np.zeros(0), (rows, cols))

    @staticmethod
    def stack(parts: Sequence["SparseRows"]) -> "SparseRows":
        """The parts one below the other (``scipy.sparse.vstack``)."""
        cols = {p.shape[1] for p in parts}
        if len(cols) != 1:
            raise ValueError(f"stacked rows need one column count, got {sorted(cols)}")
        offsets = np.cumsum([0] + [p.shape[0] for p in parts])
        return SparseRows(np.concatenate([p.r + o for p, o in zip(parts, offsets[:-1], strict=True)]),
                          np.concatenate([p.c for p in parts]), np.concatenate([p.v for p in parts]),
                          (int(offsets[-1]), cols.pop()))

    @property
    def nnz(self) -> int:
        return len(self.v)

    def _same_shape(self, other: "SparseRows") -> None:
        if other.shape != self.shape:
            raise ValueError(f"shapes differ: {self.shape} and {other.shape}")

    def __add__(self, other: "SparseRows") -> "SparseRows":
        self._same_shape(other)
        return SparseRows(np.concatenate([self.r, other.r]), np.concatenate([self.c, other.c]),
                          np.concatenate([self.v, other.v]), self.shape)

    def __sub__(self, other: "SparseRows") -> "SparseRows":
        return self + (-other)

    def __neg__(self) -> "SparseRows":
        return SparseRows(self.r, self.c, -self.v, self.shape)

    def __mul__(self, scalar: float) -> "SparseRows":
        return SparseRows(self.r, self.c, self.v * float(scalar), self.shape)

    __rmul__ = __mul__

    def __matmul__(self, z: np.ndarray) -> np.ndarray:
        """The product with a vector ``z`` (cols,)."""
        return np.bincount(self.r, weights=self.v * np.asarray(z, float)[self.c], minlength=self.shape[0])

    def take(self, rows: np.ndarray | Sequence[int]) -> "SparseRows":
        """Rows ``rows`` in that order (each at most once): row i of the result is row rows[i]."""
        rows = np.asarray(rows, np.int64)
        where = np.full(self.shape[0], -1, np.int64)
        where[rows] = np.arange(len(rows))
        if (np.bincount(rows, minlength=self.shape[0]) > 1).any():
            raise ValueError("take: a row chosen twice")
        new = where[self.r]
        keep = new >= 0
        return SparseRows(new[keep], self.c[keep], self.v[keep], (len(rows), self.shape[1]))

    def scaled(self, factors: np.ndarray) -> "SparseRows":
        """Row i times ``factors[i]`` (``diags(factors) @ self``)."""
        return SparseRows(self.r, self.c, self.v * np.asarray(factors, float)[self.r], self.shape)

    def grouped(self, group: np.ndarray, groups: int) -> "SparseRows":
        """Row i added into row ``group[i]`` of a matrix of ``groups`` rows."""
        return SparseRows(np.asarray(group, np.int64)[self.r], self.c, self.v, (groups, self.shape[1]))

    def left(self, M: np.ndarray) -> "SparseRows":
        """``M @ self`` for a small dense ``M`` (m, rows)."""
        M = np.asarray(M, float)
        if M.ndim != 2 or M.shape[1] != self.shape[0]:
            raise ValueError(f"left factor must be (m, {self.shape[0]}), got {M.shape}")
        i, j = np.nonzero(M)
        pick = [np.flatnonzero(self.r == jj) for jj in j]
        r = np.concatenate([np.full(len(p), ii, np.int64) for ii, p in zip(i, pick, strict=True)] or [np.zeros(0, np.int64)])
        c = np.concatenate([self.c[p] for p in pick] or [np.zeros(0, np.int64)])
        v = np.concatenate([M[ii, jj] * self.v[p] for ii, jj, p in zip(i, j, pick, strict=True)] or [np.zeros(0)])
        return SparseRows(r, c, v, (M.shape[0], self.shape[1]))

    def tocsr(self) -> sp.csr_matrix:
        return sp.csr_matrix((self.v, (self.r, self.c)), shape=self.shape)

    def toarray(self) -> np.ndarray:
        out = np.zeros(self.shape)
        np.add.at(out, (self.r, self.c), self.v)
        return out
