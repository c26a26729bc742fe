"""Convex corridor regions: validation, half-planes and widths (m)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from planner.errors import BadInput
from planner.formats.bounds import check_count
from planner.formats.tables import RegionTable
from planner.settings import BOUNDS
from planner.typed import convert


@dataclass(frozen=True)
class Region:
    """A convex polygon, vertices counter-clockwise; ``normals @ x <= offsets`` inside."""

    index: int
    vertices: tuple[tuple[float, float], ...]

    @property
    def array(self) -> np.ndarray:
        return np.array(self.vertices, dtype=float)

    @property
    def halfplanes(self) -> tuple[np.ndarray, np.ndarray]:
        """(E, 2) outward unit normals and (E,) offsets: inside iff normals @ x <= offsets."""
        v = self.array
        edges = np.roll(v, -1, axis=0) - v
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return normals, (normals * v).sum(1)

    @property
    def min_width(self) -> float:
        """Smallest width over all directions (m): attained across one of the edges."""
        return polygon_min_width(self.array)

    def to_dict(self) -> dict[str, Any]:
        return corridor_tables([self.vertices])[0]


def corridor_tables(polygons: Iterable[Iterable[Sequence[float]]]) -> list[dict[str, list[list[float]]]]:
    """Regions as request tables (``[[corridor]] vertices = [[x, y], ...]``, m), from each one's
    vertices: the one form a corridor takes in requests, replans and corridor updates."""
    return [{"vertices": [[float(x), float(y)] for x, y in poly]} for poly in polygons]


MAX_COORD_M = 1e9  # m: any vertex beyond is refused before its geometry is computed


def polygon_min_width(vertices: np.ndarray) -> float:
    """Smallest width (m) of the convex polygon with these vertices (either order)."""
    v = np.asarray(vertices, dtype=float)
    edges = np.roll(v, -1, axis=0) - v
    lengths = np.linalg.norm(edges, axis=1)
    keep = lengths > 0
    normals = np.stack([edges[keep, 1], -edges[keep, 0]], axis=1) / lengths[keep, None]
    return float(np.ptp(v @ normals.T, axis=0).min())


def region_from_table(table: RegionTable | Any, index: int) -> Region:
    where = f"corridor[{index}]"
    rt = table if isinstance(table, RegionTable) else convert(table, RegionTable, where)
    check_count(len(rt.vertices), BOUNDS.max_vertices, f"{where}.vertices", "vertices")
    return make_region(rt.vertices, index)


def make_region(points: Sequence[tuple[float, float]], index: int) -> Region:
    """Validate a convex polygon (either vertex order) and normalize it: counter-clockwise,
    collinear vertices dropped, starting at its lowest-then-leftmost vertex. The same polygon
    given from another vertex or in the other order is the same region (the same half-planes
    in the same order, so the same solve and the same plan id)."""
    where = f"corridor[{index}]"
    v = np.array(points, dtype=float)
    if len(v) < 3:
        raise BadInput(f"{where}.vertices: need at least 3 vertices, got {len(v)}")
    far = np.flatnonzero(~(np.abs(v) <= MAX_COORD_M).all(axis=1))
    if len(far):  # beyond this the geometry below overflows (squared scales)
        x, y = v[far[0]]
        raise BadInput(f"{where}.vertices[{far[0]}]: ({x:g}, {y:g}) is beyond {MAX_COORD_M:g} m or not finite")
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    scale = float(np.ptp(v, axis=0).max())
    if scale == 0 or abs(area2) < 1e-9 * scale * scale:
        raise BadInput(f"{where}.vertices: degenerate polygon (zero area)")
    if area2 < 0:
        v = v[::-1]
    e1 = np.roll(v, -1, axis=0) - v
    e2 = np.roll(e1, -1, axis=0)
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    tol = 1e-12 * scale * scale
    if np.any(np.linalg.norm(e1, axis=1) <= 1e-12 * scale):
        raise BadInput(f"{where}.vertices: repeated vertex")
    if np.any(cross < -tol):
        k = int(np.argmin(cross))
        raise BadInput(f"{where}: not convex (turns clockwise at vertex {(k + 1) % len(v)})")
    # a convex polygon turns once: the summed exterior angles are 2 pi
    ang = np.arctan2(cross, (e1 * e2).sum(1)).sum()
    if abs(ang - 2 * np.pi) > 1e-6:
        raise BadInput(f"{where}: not convex (self-intersecting)")
    keep = cross > tol  # drop collinear vertices
    v = np.roll(v, -1, axis=0)[keep]
    first = min(range(len(v)), key=lambda k: (v[k, 1], v[k, 0]))
    v = np.roll(v, -first, axis=0)
    return Region(index=index, vertices=tuple((float(x), float(y)) for x, y in v))
