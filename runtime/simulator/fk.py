"""Forward kinematics of the unpowered cells: placed by the elbow angles of their two links.

Unpowered cell ``i`` with motorized neighbours ``j, k`` lies at distance
``d_ij = 2 (L_ij + r) sin(theta_ij / 2)`` from ``p_j`` and ``d_ik`` from ``p_k``: one of the two
intersections of those circles, on the same side of the line ``p_j -> p_k`` as in the
reference configuration. Cells are placed in layer order, so a motorized neighbour may itself
be an unpowered cell placed earlier.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from planner.model.vehicle import Vehicle


def link_distance(theta: float, reach: float) -> float:
    """d = 2 (L + r) sin(theta / 2) (m) for elbow angle ``theta`` (rad), ``reach`` = L + r (m)."""
    return 2.0 * reach * math.sin(theta / 2.0)


def circle_intersection(
    c1: tuple[float, float], r1: float, c2: tuple[float, float], r2: float, side: float
) -> tuple[tuple[float, float], bool]:
    """The intersection of circles (c1, r1) and (c2, r2) left of c1 -> c2 (``side`` > 0) or
    right of it (``side`` < 0). ``ok`` is False when the circles do not meet; the point is then
    the closest compromise on the line of centres."""
    dx, dy = c2[0] - c1[0], c2[1] - c1[1]
    d = math.hypot(dx, dy)
    if d == 0.0:
        return (c1[0] + r1, c1[1]), False
    a = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d)
    h2 = r1 * r1 - a * a
    ok = h2 >= 0.0
    h = math.sqrt(h2) if ok else 0.0
    ux, uy = dx / d, dy / d
    s = 1.0 if side >= 0 else -1.0
    return (c1[0] + a * ux - s * h * uy, c1[1] + a * uy + s * h * ux), ok


@dataclass(frozen=True)
class _Placement:
    cell: int
    j: int
    k: int
    link_j: str
    link_k: str
    reach_j: float
    reach_k: float
    side: float


class ForwardKinematics:
    """Places the unpowered cells of ``vehicle`` from the positions of the others and the
    angles of the motorized elbows (link names "i-j")."""

    def __init__(self, vehicle: Vehicle) -> None:
        r = vehicle.cell_radius
        links = {l.name: l for l in vehicle.links}
        ref = {c.id: c.reference for c in vehicle.cells}
        steps = []
        for cell in vehicle.cells:  # layer order
            if cell.powered:
                continue
            j, k = cell.motorized
            a_i, a_j, a_k = ref[cell.id], ref[j], ref[k]
            side = (a_k[0] - a_j[0]) * (a_i[1] - a_j[1]) - (a_k[1] - a_j[1]) * (a_i[0] - a_j[0])
            lj, lk = links[f"{cell.id}-{j}"], links[f"{cell.id}-{k}"]
            steps.append(_Placement(cell.id, j, k, lj.name, lk.name, lj.reach(r), lk.reach(r), side))
        self._steps = tuple(steps)

    @property
    def motorized_links(self) -> tuple[str, ...]:
        return tuple(n for s in self._steps for n in (s.link_j, s.link_k))

    def place(
        self, positions: Mapping[int, tuple[float, float]], angles: Mapping[str, float]
    ) -> tuple[dict[int, tuple[float, float]], tuple[int, ...]]:
        """All positions: ``positions`` (every powered cell) plus the placed unpowered cells,
        and the ids of cells whose circles did not meet."""
        out = dict(positions)
        unreachable = []
        for s in self._steps:
            p, ok = circle_intersection(
                out[s.j], link_distance(angles[s.link_j], s.reach_j), out[s.k], link_distance(angles[s.link_k], s.reach_k), s.side
            )
            out[s.cell] = p
            if not ok:
                unreachable.append(s.cell)
        return out, tuple(unreachable)
