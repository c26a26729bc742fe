"""Packing and unpacking of flat vectors (decision variables, parameters) in one place.

A ``VectorLayout`` is an ordered list of named blocks of given shapes; ``slice(name)`` gives a
block's place, ``unpack`` returns named arrays (or CasADi expressions) and ``pack`` the inverse.
Blocks are stored column-major (CasADi's convention), so a (rows, cols) block reshaped by
CasADi and by numpy (order="F") agree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class Block:
    name: str
    rows: int
    cols: int = 1

    @property
    def size(self) -> int:
        return self.rows * self.cols


@dataclass(frozen=True)
class VectorLayout:
    blocks: tuple[Block, ...]

    @staticmethod
    def of(*blocks: tuple[str, int] | tuple[str, int, int]) -> "VectorLayout":
        return VectorLayout(tuple(Block(*b) for b in blocks))

    @property
    def size(self) -> int:
        return sum(b.size for b in self.blocks)

    def block(self, name: str) -> Block:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(name)

    def slice(self, name: str) -> slice:
        start = 0
        for b in self.blocks:
            if b.name == name:
                return slice(start, start + b.size)
            start += b.size
        raise KeyError(name)

    def unpack(self, vec: Any) -> dict[str, Any]:
        """Named blocks of ``vec`` (numpy array -> (rows, cols) arrays; CasADi -> reshaped)."""
        out = {}
        for b in self.blocks:
            part = vec[self.slice(b.name)]
            if isinstance(vec, np.ndarray):
                out[b.name] = np.asarray(part, float).reshape((b.rows, b.cols), order="F")
            else:
                import casadi as ca

                out[b.name] = ca.reshape(part, b.rows, b.cols)
        return out

    def pack(self, values: Mapping[str, Any]) -> np.ndarray:
        """The flat numpy vector of named blocks; every block must be given with its shape."""
        parts = []
        for b in self.blocks:
            arr = np.asarray(values[b.name], dtype=float)
            if arr.size != b.size:
                raise ValueError(f"block {b.name}: expected {b.rows}x{b.cols} values, got shape {arr.shape}")
            parts.append(arr.reshape((b.rows, b.cols)).reshape(-1, order="F") if arr.ndim == 2 else arr.reshape(-1))
        return np.concatenate(parts) if parts else np.zeros(0)
