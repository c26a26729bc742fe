"""The world as last heard: corridor updates, and whether the running plan still fits them.

A corridor update (``keys.PLAN_CORRIDOR``, ``CorridorUpdate``) says where the vehicle may be
now (an obstacle appeared: a narrower door). The streamer checks its running plan against it
at once (``plan_fit``: every cell's disk inside the update's union of regions with the plan's
clearance, on samples and interval midpoints, from the tick being executed on, as the
verifier's corridor check does). An update may only take free space away: one that reaches
beyond the corridor the plan was armed with (``beyond_armed``) is still a fact the plan must
fit, but it is refused as a corridor to re-route in unless the operator allows it
(``atugv stream --replan-allow-wider``): a forged corridor cannot drive the robots out of the
room. Units: m, s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import msgspec
import numpy as np
import shapely

from planner.documents.plan_document import PlanDocument
from planner.formats.tables import RegionTable
from planner.model.corridor import corridor_tables
from planner.typed import decode_json
from planner.verification import geometry as geo

CONTAINMENT_TOLERANCE_M = 1e-3  # an update may stick out of the armed corridor by this much (rounding)


class CorridorUpdate(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Payload of ``keys.PLAN_CORRIDOR``: the free space now (ordered, overlapping convex
    regions, the request format's); for a replan, its first region must hold the vehicle where
    the switch happens."""

    corridor: tuple[RegionTable, ...]

    def __post_init__(self) -> None:
        if not self.corridor:
            raise ValueError("corridor: need at least one region")

    @classmethod
    def from_bytes(cls, payload: bytes) -> "CorridorUpdate":
        return decode_json(payload, cls, "CorridorUpdate")

    def to_bytes(self) -> bytes:
        return msgspec.json.encode(self)

    def tables(self) -> list[dict[str, Any]]:
        return corridor_tables(r.vertices for r in self.corridor)

    def polygons(self) -> list[np.ndarray]:
        return [np.asarray(r.vertices, dtype=float) for r in self.corridor]


@dataclass(frozen=True)
class CorridorFit:
    """Whether a plan fits a corridor from sample ``k_from`` on. ``fits``; else where it first
    leaves it: ``t_exit`` (plan time s of the first sample or midpoint with a cell closer to
    the boundary than ``need_m``, or outside), ``t_safe`` (plan time s of the last point before
    it that fits: where a stop must end), ``cell``; ``clearance_m`` the smallest signed
    clearance of a cell centre from ``k_from`` on (negative: outside), ``need_m`` = r + the
    plan's clearance."""

    fits: bool
    clearance_m: float
    need_m: float
    t_exit: float | None = None
    t_safe: float | None = None
    cell: int | None = None

    def describe(self) -> str:
        if self.fits:
            return f"the running plan fits it (smallest clearance {self.clearance_m:.3f} m, need {self.need_m:.3f} m)"
        return (f"the running plan leaves it at t = {self.t_exit:.2f} s (cell {self.cell}: clearance "
                f"{self.clearance_m:.3f} m, need {self.need_m:.3f} m)")


def _free_space(polygons: Sequence[np.ndarray]) -> Any:
    polys = [shapely.Polygon(p) for p in polygons]
    bad = [k for k, p in enumerate(polys) if not p.is_valid]
    if bad:
        raise ValueError(f"corridor[{bad[0]}]: not a valid polygon ({shapely.is_valid_reason(polys[bad[0]])})")
    return shapely.union_all(polys)


def plan_fit(doc: PlanDocument, polygons: Sequence[np.ndarray], k_from: int = 0) -> CorridorFit:
    """Check the plan's samples ``k_from``.. (and the midpoints between them) against the free
    space ``polygons``; per cell, the exact distance of its path to the boundary (GEOS) first,
    point by point only for a cell that comes too close."""
    samples = doc.samples
    t = samples.times()[k_from:]
    if len(t) == 0:
        return CorridorFit(True, float("inf"), 0.0)
    cells = doc.vehicle.ids
    need = float(doc.vehicle.cell_radius) + float(doc.limits.clearance or 0.0)
    pos = np.stack([samples.position(c)[k_from:] for c in cells], axis=1)  # (T, N, 2)
    if len(t) >= 2:
        pos, t = geo.with_midpoints(pos, t)
    free = _free_space(polygons)
    boundary = free.boundary
    shapely.prepare(free)
    paths = np.ascontiguousarray(np.swapaxes(pos, 0, 1))  # (N, M, 2)
    lines = shapely.linestrings(paths) if paths.shape[1] >= 2 else shapely.points(paths[:, 0])
    clear = shapely.distance(boundary, lines)
    first_in = shapely.contains_xy(free, paths[:, 0, 0], paths[:, 0, 1])
    worst, exit_m, exit_cell = float("inf"), None, None
    for c in range(len(cells)):  # over cells, not samples
        if clear[c] >= need and first_in[c]:
            worst = min(worst, float(clear[c]))
            continue
        inside = shapely.contains_xy(free, paths[c, :, 0], paths[c, :, 1])
        dist = shapely.distance(boundary, shapely.points(paths[c]))
        signed = np.where(inside, dist, -dist)
        worst = min(worst, float(signed.min()))
        bad = np.flatnonzero(signed < need)
        if len(bad) and (exit_m is None or bad[0] < exit_m):
            exit_m, exit_cell = int(bad[0]), cells[c]
    if exit_m is None:
        return CorridorFit(True, worst, need)
    t_safe = float(t[exit_m - 1]) if exit_m > 0 else None
    return CorridorFit(False, worst, need, float(t[exit_m]), t_safe, exit_cell)


def beyond_armed(update: Sequence[np.ndarray], armed: Sequence[np.ndarray], tol: float = CONTAINMENT_TOLERANCE_M) -> str | None:
    """None when the update's free space lies inside the armed corridor (within ``tol`` m);
    else what reaches beyond it (area and where), for the log line that refuses it."""
    outside = _free_space(update).difference(_free_space(armed).buffer(tol))
    if outside.is_empty or outside.area <= tol * tol:
        return None
    x, y = outside.representative_point().coords[0]
    return f"{outside.area:.3g} m^2 of it lies outside the corridor the plan was armed with (e.g. at ({x:.2f}, {y:.2f}))"


def armed_polygons(doc: PlanDocument) -> list[np.ndarray]:
    """The corridor the plan was armed with (its own regions, found on a map or given)."""
    return [np.asarray(r.vertices, dtype=float) for r in doc.corridor]


__all__ = ["CONTAINMENT_TOLERANCE_M", "CorridorFit", "CorridorUpdate", "armed_polygons", "beyond_armed", "plan_fit"]
