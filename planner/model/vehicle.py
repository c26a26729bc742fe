"""The ATUGV vehicle: cells, links, reference geometry, limits; loading and validation.

Units: metres, radians (limits in the files carry degrees where the key says ``_deg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.configs import config_dir, shipped_names
from planner.errors import BadInput
from planner.formats.bounds import check_count, check_limits
from planner.formats.schema import load_table_file
from planner.formats.tables import LimitsTable, VehicleTable
from planner.settings import BOUNDS
from planner.typed import convert

CONFIG_DIR = config_dir()  # the shipped configurations (planner.configs)
VEHICLE_DIR = CONFIG_DIR / "vehicles"

LIMIT_KEYS: tuple[str, ...] = LimitsTable.__struct_fields__


@dataclass(frozen=True)
class Limits:
    """Motion limits: every cell's speed (m/s) and acceleration (m/s^2), elbow angle range (deg),
    elbow rate (rad/s), the largest principal strain, the clearance (m) every cell's disk
    keeps from the walls (room for tracking error; 0 allowed), and the headroom: the share of
    the rate limits the planner leaves unused, so that the robots' and servos' feedback can
    still correct a lag when the plan runs at its limits (0 allowed)."""

    v_max: float = 0.5
    a_max: float = 0.5
    elbow_min_deg: float = 20.0
    elbow_max_deg: float = 170.0
    elbow_rate_max: float = 1.5
    lambda_max: float = 1.0
    clearance: float = 0.05
    headroom: float = 0.05  # share of v_max, a_max and elbow_rate_max left to the feedback

    @property
    def elbow_min(self) -> float:
        return math.radians(self.elbow_min_deg)

    @property
    def elbow_max(self) -> float:
        return math.radians(self.elbow_max_deg)

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in LIMIT_KEYS}

    def planning(self) -> "Limits":
        """The limits a planner plans to: the rate limits less the headroom, no headroom left."""
        k = 1.0 - self.headroom
        return replace(self, v_max=self.v_max * k, a_max=self.a_max * k, elbow_rate_max=self.elbow_rate_max * k, headroom=0.0)

    def updated(self, table: LimitsTable | Mapping[str, Any], where: str) -> "Limits":
        """These limits with the keys of ``table`` overriding; validated."""
        given = (table if isinstance(table, LimitsTable) else convert(table, LimitsTable, where)).given()
        out = replace(self, **given)
        if not out.elbow_min_deg < out.elbow_max_deg <= 180.0:
            raise BadInput(
                f"{where}: need 0 < elbow_min_deg < elbow_max_deg <= 180, got "
                f"{out.elbow_min_deg} and {out.elbow_max_deg}"
            )
        return out


@dataclass(frozen=True)
class Cell:
    """One cell. Boundary cells have no neighbours; interior cells have three earlier ones."""

    id: int
    neighbors: tuple[int, ...]
    powered: bool
    motorized: tuple[int, ...]
    arm_lengths: tuple[float, ...]  # L_ij per neighbour (m), in the order of ``neighbors``
    layer: int
    reference: tuple[float, float]  # a_i (m)


@dataclass(frozen=True)
class Link:
    """The two-arm link from interior cell ``cell`` to its neighbour ``neighbor``."""

    cell: int
    neighbor: int
    arm_length: float  # L_ij (m); each arm is L_ij + r long
    motorized: bool
    reference_length: float  # |a_i - a_j| (m)

    @property
    def name(self) -> str:
        return f"{self.cell}-{self.neighbor}"

    def reach(self, cell_radius: float) -> float:
        """L_ij + r (m): the length of each of the two arms."""
        return self.arm_length + cell_radius


@dataclass(frozen=True)
class Vehicle:
    name: str
    cell_radius: float
    cells: tuple[Cell, ...]
    links: tuple[Link, ...]
    limits: Limits = field(default_factory=Limits)

    # Derived geometry -------------------------------------------------------------------
    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells)

    @property
    def boundary_ids(self) -> tuple[int, int, int]:
        ids = tuple(c.id for c in self.cells if c.layer == 0)
        return ids  # type: ignore[return-value]

    @property
    def powered_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells if c.powered)

    @property
    def unpowered_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells if not c.powered)

    def cell(self, cell_id: int) -> Cell:
        for c in self.cells:
            if c.id == cell_id:
                return c
        raise KeyError(cell_id)

    @cached_property
    def reference(self) -> np.ndarray:
        """(N, 2) reference positions a_i (m), in the order of ``cells`` (read-only)."""
        out = np.array([c.reference for c in self.cells], dtype=float)
        out.flags.writeable = False
        return out

    @cached_property
    def boundary_reference(self) -> np.ndarray:
        """(3, 2) reference positions of the boundary cells (m) (read-only)."""
        out = np.array([self.cell(i).reference for i in self.boundary_ids], dtype=float)
        out.flags.writeable = False
        return out

    @cached_property
    def d_min(self) -> float:
        """Smallest distance between two cells in the reference configuration (m)."""
        return min_pairwise_distance(self.reference)

    @cached_property
    def lambda_min(self) -> float:
        """Smallest admissible principal strain 2 r / d_min (Theorem 1)."""
        return 2.0 * self.cell_radius / self.d_min

    @cached_property
    def min_altitude(self) -> float:
        """Smallest altitude of the reference triangle of the boundary cells (m)."""
        a, b, c = self.boundary_reference
        area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        longest = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
        return area2 / longest

    def reference_elbow_angle(self, link: Link) -> float:
        """Elbow angle of ``link`` in the reference configuration (rad)."""
        return elbow_angle(link.reference_length, link.reach(self.cell_radius))

    def with_limits(self, limits: Limits) -> "Vehicle":
        return replace(self, limits=limits)

    def to_table(self) -> dict[str, Any]:
        """A vehicle table (the file format) that loads back to this vehicle."""
        return {
            "name": self.name,
            "cell_radius": self.cell_radius,
            "boundary": [list(self.cell(i).reference) for i in self.boundary_ids],
            "cells": [
                {
                    "id": c.id,
                    "powered": c.powered,
                    **({"neighbors": list(c.neighbors), "arm_lengths": list(c.arm_lengths)} if c.neighbors else {}),
                    **({"motorized": list(c.motorized)} if c.motorized else {}),
                }
                for c in self.cells
            ],
            "limits": self.limits.to_dict(),
        }

    def to_dict(self) -> dict[str, Any]:
        """The resolved vehicle as written into plan files."""
        return {
            "name": self.name,
            "cell_radius": self.cell_radius,
            "d_min": self.d_min,
            "lambda_min": self.lambda_min,
            "cells": [
                {
                    "id": c.id,
                    "powered": c.powered,
                    "neighbors": list(c.neighbors),
                    "motorized": list(c.motorized),
                    "arm_lengths": list(c.arm_lengths),
                    "layer": c.layer,
                    "reference": list(c.reference),
                }
                for c in self.cells
            ],
        }


def elbow_angle(distance: float, reach: float) -> float:
    """theta = 2 asin(d / (2 (L + r))) (rad); ``reach`` is L + r (m)."""
    return 2.0 * math.asin(min(1.0, distance / (2.0 * reach)))


def min_pairwise_distance(points: np.ndarray) -> float:
    diff = points[:, None, :] - points[None, :, :]
    dist = np.sqrt((diff**2).sum(-1))
    dist[np.diag_indices(len(points))] = np.inf
    return float(dist.min())


# Loading --------------------------------------------------------------------------------
def known_vehicles() -> list[str]:
    """Names of the shipped vehicles (``configs/vehicles/*.toml``)."""
    return shipped_names("vehicles")


def load_vehicle(spec: str | Path | VehicleTable | Mapping[str, Any], *, base_dir: Path | None = None,
                 allow_paths: bool = True) -> Vehicle:
    """A vehicle from a name in ``configs/vehicles/``, a file path, or an inline table.

    With ``allow_paths=False`` (requests from the network) only a shipped name or an inline
    table: anything else is refused without touching the file system, so the answer says
    nothing about which files exist."""
    if isinstance(spec, (Mapping, VehicleTable)):
        return vehicle_from_table(spec, "vehicle")
    if not isinstance(spec, (str, Path)):
        raise BadInput(f"vehicle: expected a name, a path or a table, got {type(spec).__name__}")
    text = str(spec)
    if not allow_paths:
        known = known_vehicles()
        if text not in known:
            raise BadInput(f"vehicle: not a shipped vehicle name (known: {', '.join(known)}); over the service a vehicle is "
                           "a name or an inline table, never a path")
        return vehicle_from_table(load_table_file(VEHICLE_DIR / f"{text}.toml"), text)
    candidates = []
    if "/" not in text and not text.endswith((".toml", ".json")):
        candidates.append(VEHICLE_DIR / f"{text}.toml")
    path = Path(text)
    if base_dir is not None and not path.is_absolute():
        candidates.append(base_dir / path)
    candidates.append(path)
    for candidate in candidates:
        if candidate.is_file():
            return vehicle_from_table(load_table_file(candidate), str(candidate))
    known = known_vehicles()
    raise BadInput(f"vehicle: '{text}' is neither a file nor a known vehicle ({', '.join(known)})")


def vehicle_from_table(table: VehicleTable | Mapping[str, Any], where: str = "vehicle") -> Vehicle:
    """Parse and validate a vehicle table (see docs/formats.md)."""
    vt = table if isinstance(table, VehicleTable) else convert(table, VehicleTable, where)
    limits = Limits().updated(vt.limits, f"{where}.limits")
    check_limits(limits, f"{where}.limits")
    check_count(len(vt.cells), BOUNDS.max_cells, f"{where}.cells", "cells")
    parsed = _cell_entries(vt, where)
    order = list(parsed)
    boundary_sorted = _boundary_cells(vt, parsed, where)
    assert vt.boundary is not None  # _boundary_cells checked it
    ref: dict[int, tuple[float, float]] = {cid: vt.boundary[k] for k, cid in enumerate(boundary_sorted)}
    _check_interior_cells(parsed, set(boundary_sorted), where)
    layer = _layers(parsed, boundary_sorted, where)
    for cid in sorted(order, key=lambda c: layer[c]):
        if cid not in ref:
            pts = [ref[n] for n in parsed[cid].neighbors]
            ref[cid] = (sum(p[0] for p in pts) / 3.0, sum(p[1] for p in pts) / 3.0)
    a, b, c = (np.array(ref[cid]) for cid in boundary_sorted)
    area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    scale = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
    if scale == 0 or area2 < 1e-9 * scale * scale:
        raise BadInput(f"{where}.boundary: degenerate triangle (boundary cells {boundary_sorted} are collinear)")
    cells = tuple(
        Cell(id=cid, neighbors=parsed[cid].neighbors, powered=parsed[cid].powered, motorized=parsed[cid].motorized,
             arm_lengths=parsed[cid].arms, layer=layer[cid], reference=ref[cid])
        for cid in sorted(order, key=lambda c: (layer[c], c))
    )
    links = tuple(
        Link(cell=cell.id, neighbor=n, arm_length=cell.arm_lengths[k], motorized=n in cell.motorized,
             reference_length=float(np.hypot(cell.reference[0] - ref[n][0], cell.reference[1] - ref[n][1])))
        for cell in cells
        for k, n in enumerate(cell.neighbors)
    )
    vehicle = Vehicle(name=vt.name, cell_radius=vt.cell_radius, cells=cells, links=links, limits=limits)
    check_vehicle_geometry(vehicle, where)
    return vehicle


@dataclass(frozen=True)
class _CellEntry:
    neighbors: tuple[int, ...]
    motorized: tuple[int, ...]
    powered: bool
    arms: tuple[float, ...]  # m, one per neighbour


def _cell_entries(vt: VehicleTable, where: str) -> dict[int, _CellEntry]:
    """Each cell's table with its arm lengths resolved, in the table's order; ids unique."""
    parsed: dict[int, _CellEntry] = {}
    for raw in vt.cells:
        cw = f"{where}: cell {raw.id}"
        if raw.id in parsed:
            raise BadInput(f"{cw}: duplicate id")
        neighbors = raw.neighbors
        if raw.arm_lengths is not None:
            arms = tuple(raw.arm_lengths)
            if len(arms) != len(neighbors):
                raise BadInput(f"{cw}.arm_lengths: need one per neighbour ({len(neighbors)}), got {len(arms)}")
        elif neighbors:
            if vt.arm_length is None:
                raise BadInput(f"{cw}.arm_lengths: required when the vehicle has no arm_length")
            arms = (vt.arm_length,) * len(neighbors)
        else:
            arms = ()
        parsed[raw.id] = _CellEntry(tuple(neighbors), tuple(raw.motorized), raw.powered, arms)
    return parsed


def _boundary_cells(vt: VehicleTable, parsed: Mapping[int, _CellEntry], where: str) -> list[int]:
    """The three boundary cells (no neighbours), sorted, powered, without links of their own;
    the table's ``boundary`` gives one point for each."""
    boundary = [cid for cid, e in parsed.items() if not e.neighbors]
    if len(boundary) != 3:
        raise BadInput(f"{where}.cells: need exactly three boundary cells (no neighbours), got {len(boundary)}: {boundary}")
    if vt.boundary is None:
        raise BadInput(f"{where}.boundary: required (reference positions of the boundary cells)")
    if len(vt.boundary) != 3:
        raise BadInput(f"{where}.boundary: need three [x, y] points, got {len(vt.boundary)}")
    for cid in sorted(boundary):
        if not parsed[cid].powered:
            raise BadInput(f"{where}: cell {cid}: boundary cells must be powered")
        if parsed[cid].motorized:
            raise BadInput(f"{where}: cell {cid}.motorized: a boundary cell has no links of its own")
    return sorted(boundary)


def _check_interior_cells(parsed: Mapping[int, _CellEntry], boundary: set[int], where: str) -> None:
    """Interior cells: three distinct known neighbours, motorized links among them."""
    for cid, info in parsed.items():
        if cid in boundary:
            continue
        nb = info.neighbors
        cw = f"{where}: cell {cid}.neighbors"
        if len(nb) != 3 or len(set(nb)) != 3:
            raise BadInput(f"{cw}: an interior cell needs exactly three distinct neighbours, got {list(nb)}")
        for n in nb:
            if n == cid:
                raise BadInput(f"{cw}: a cell cannot be its own neighbour")
            if n not in parsed:
                raise BadInput(f"{cw}: unknown cell {n}")
        mot = info.motorized
        if not set(mot) <= set(nb):
            raise BadInput(f"{where}: cell {cid}.motorized: {list(mot)} must be among its neighbours {list(nb)}")
        if len(set(mot)) != len(mot):
            raise BadInput(f"{where}: cell {cid}.motorized: duplicate entries {list(mot)}")
        if not info.powered and len(mot) != 2:
            raise BadInput(f"{where}: cell {cid}.motorized: an unpowered cell needs exactly two motorized neighbours, got {len(mot)}")


def _layers(parsed: Mapping[int, _CellEntry], boundary: list[int], where: str) -> dict[int, int]:
    """Each cell's layer (0 for the boundary, 1 + its deepest neighbour's otherwise) by an
    explicit depth-first walk (no recursion: a long chain of cells is fine); a cycle is named."""
    layer: dict[int, int] = {cid: 0 for cid in boundary}
    for root in parsed:
        if root in layer:
            continue
        path: list[int] = []
        on_path: set[int] = set()
        stack: list[tuple[int, int]] = [(root, 0)]  # (cell, index of the next neighbour to visit)
        while stack:
            cid, k = stack[-1]
            if k == 0:
                path.append(cid)
                on_path.add(cid)
            nb = parsed[cid].neighbors
            if k < len(nb):
                stack[-1] = (cid, k + 1)
                n = nb[k]
                if n in layer:
                    continue
                if n in on_path:
                    cycle = path[path.index(n):] + [n]
                    raise BadInput(f"{where}: cell {n}.neighbors: cycle {' -> '.join(map(str, cycle))}")
                stack.append((n, 0))
                continue
            layer[cid] = 1 + max(layer[n] for n in nb)
            stack.pop()
            path.pop()
            on_path.discard(cid)
    return layer


def check_vehicle_geometry(vehicle: Vehicle, where: str = "vehicle") -> None:
    """Reference configuration free of overlaps, reference links within the elbow limits."""
    pts = vehicle.reference
    r = vehicle.cell_radius
    diff = pts[:, None, :] - pts[None, :, :]
    dist = np.sqrt((diff**2).sum(-1))
    dist[np.diag_indices(len(pts))] = np.inf
    i, j = np.unravel_index(np.argmin(dist), dist.shape)
    if dist[i, j] <= 2 * r:
        raise BadInput(
            f"{where}: cells {vehicle.cells[i].id} and {vehicle.cells[j].id} overlap in the reference "
            f"configuration (distance {dist[i, j]:.4f} m <= 2r = {2 * r:.4f} m; lambda_min = {(2 * r / dist[i, j]) if dist[i, j] > 0 else float('inf'):.3f} >= 1)"
        )
    lim = vehicle.limits
    for link in vehicle.links:
        reach = link.reach(r)
        lo = 2 * reach * math.sin(lim.elbow_min / 2)
        hi = 2 * reach * math.sin(lim.elbow_max / 2)
        if not lo <= link.reference_length <= hi:
            raise BadInput(
                f"{where}: link {link.name}: reference length {link.reference_length:.4f} m outside the elbow "
                f"limits [{lo:.4f}, {hi:.4f}] m (arm length {link.arm_length} m, elbow "
                f"[{lim.elbow_min_deg}, {lim.elbow_max_deg}] deg)"
            )


# Generator ------------------------------------------------------------------------------
def subdivided_vehicle(
    levels: int,
    *,
    cell_radius: float = 0.2,
    lambda_min_target: float = 0.7,
    reference_elbow_deg: float = 100.0,
    limits: Limits | None = None,
) -> Vehicle:
    """A vehicle made by splitting every triangle at its centroid ``levels`` times.

    levels 1..5 give 4, 7, 16, 43 and 124 cells. The side length is chosen so that
    lambda_min equals ``lambda_min_target``; the last layer is unpowered (its first two
    neighbours motorized), all others powered; every arm length gives the reference elbow
    angle ``reference_elbow_deg``.
    """
    if levels < 1:
        raise BadInput(f"levels: must be >= 1, got {levels}")
    if not 0 < lambda_min_target < 1:
        raise BadInput(f"lambda_min_target: must be in (0, 1), got {lambda_min_target}")
    h = math.sqrt(3) / 2
    pos = {1: np.array([-0.5, -h / 3]), 2: np.array([0.5, -h / 3]), 3: np.array([0.0, 2 * h / 3])}
    neighbors: dict[int, tuple[int, int, int]] = {}
    layer_of = {1: 0, 2: 0, 3: 0}
    triangles = [(1, 2, 3)]
    next_id = 4
    for lv in range(1, levels + 1):
        new_tris = []
        for tri in triangles:
            cid = next_id
            next_id += 1
            pos[cid] = np.mean([pos[k] for k in tri], axis=0)
            neighbors[cid] = tri
            layer_of[cid] = lv
            a, b, c = tri
            new_tris += [(a, b, cid), (b, c, cid), (a, c, cid)]
        triangles = new_tris
    pts = np.array([pos[k] for k in sorted(pos)])
    scale = 2 * cell_radius / (lambda_min_target * min_pairwise_distance(pts))
    sin_ref = math.sin(math.radians(reference_elbow_deg) / 2)
    cells: list[dict[str, Any]] = []
    for cid in sorted(pos):
        if cid <= 3:
            cells.append({"id": cid, "powered": True})
            continue
        nb = neighbors[cid]
        last = layer_of[cid] == levels
        arms = [float(np.linalg.norm(pos[cid] - pos[n]) * scale / (2 * sin_ref) - cell_radius) for n in nb]
        cells.append(
            {
                "id": cid,
                "neighbors": list(nb),
                "powered": not last,
                "motorized": list(nb[:2]) if last else [],
                "arm_lengths": arms,
            }
        )
    name = f"subdivided_{len(pos)}"
    table = {
        "name": name,
        "cell_radius": cell_radius,
        "boundary": [(pos[k] * scale).tolist() for k in (1, 2, 3)],
        "cells": cells,
        "limits": (limits or Limits()).to_dict(),
    }
    return vehicle_from_table(table, name)
