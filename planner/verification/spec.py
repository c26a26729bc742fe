"""What a plan is checked against: vehicle geometry, limits, corridor, start and goal.

Taken from the plan's embedded copies (top-level ``vehicle``, ``limits``, ``corridor``,
``start``, ``goal``) or, when given, from the request the plan claims to answer. Only the
reference geometry comes from ``planner.model.vehicle`` (validated vehicle tables); no constraint
code of the planner is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

POSE_KEYS = ("lambda1", "lambda2", "sigma_r", "sigma_d", "d")
LIMIT_KEYS = ("v_max", "a_max", "elbow_min_deg", "elbow_max_deg", "elbow_rate_max", "lambda_max", "clearance", "headroom")


class Unreadable(Exception):
    """The document cannot be interpreted as a plan; the message names the field."""


@dataclass(frozen=True, eq=False)
class CheckSpec:
    """Everything the checks compare a plan with. Units: m, s, rad."""

    cell_ids: tuple[str, ...]  # plan ``cells`` keys, in the order of ``reference``
    reference: np.ndarray  # (N, 2) a_i (m)
    cell_radius: float  # r (m)
    lambda_min: float  # 2 r / d_min from the reference geometry
    link_names: tuple[str, ...]  # "i-j"
    link_i: np.ndarray  # (L,) index of the link's cell in ``cell_ids``
    link_j: np.ndarray  # (L,) index of its neighbour
    link_reach: np.ndarray  # (L,) L_ij + r (m)
    v_max: float
    a_max: float
    elbow_min: float  # rad
    elbow_max: float  # rad
    elbow_rate_max: float  # rad/s
    lambda_max: float
    clearance: float  # m every cell's disk keeps from the walls (the plan's own; 0 in plans made before it existed)
    corridor: tuple[np.ndarray, ...]  # polygons, (V, 2) vertices each (m)
    start: Mapping[str, Any]  # complete pose
    goal: Mapping[str, Any]  # pose, missing keys free
    start_velocity: np.ndarray | None = None  # (N, 2) every cell's velocity at a moving start (m/s); None: at rest


def _finite(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise Unreadable(f"{where}: expected a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise Unreadable(f"{where}: not finite ({x})")
    return x


def _table(x: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(x, Mapping):
        raise Unreadable(f"{where}: expected a table, got {type(x).__name__}")
    return x


def parse_pose(table: Any, where: str, *, complete: bool) -> dict[str, Any]:
    """A pose table -> dict of floats (``d`` a 2-tuple); a complete pose gets identity defaults."""
    table = _table(table if table is not None else {}, where)
    unknown = sorted(set(table) - set(POSE_KEYS))
    if unknown:
        raise Unreadable(f"{where}: unknown keys {unknown} (allowed: {', '.join(POSE_KEYS)})")
    out: dict[str, Any] = {}
    for key in ("lambda1", "lambda2", "sigma_r", "sigma_d"):
        if key in table:
            out[key] = _finite(table[key], f"{where}.{key}")
    if "d" in table:
        d = table["d"]
        if not isinstance(d, (list, tuple)) or len(d) != 2:
            raise Unreadable(f"{where}.d: expected [d1, d2]")
        out["d"] = (_finite(d[0], f"{where}.d[0]"), _finite(d[1], f"{where}.d[1]"))
    if ("lambda1" in out) != ("lambda2" in out):
        raise Unreadable(f"{where}: lambda1 and lambda2 go together")
    if "sigma_d" in out and "lambda1" not in out:
        raise Unreadable(f"{where}.sigma_d: needs lambda1 and lambda2")
    if complete:
        out = {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": (0.0, 0.0), **out}
    return out


def _polygons(regions: Any, where: str) -> tuple[np.ndarray, ...]:
    if not isinstance(regions, (list, tuple)) or not regions:
        raise Unreadable(f"{where}: expected a non-empty list of regions")
    out = []
    for k, region in enumerate(regions):
        region = _table(region, f"{where}[{k}]")
        try:
            v = np.asarray(region["vertices"], dtype=float)
        except KeyError:
            raise Unreadable(f"{where}[{k}].vertices: required") from None
        except (TypeError, ValueError):
            raise Unreadable(f"{where}[{k}].vertices: not a list of [x, y] points") from None
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.isfinite(v).all():
            raise Unreadable(f"{where}[{k}].vertices: need at least 3 finite [x, y] points")
        out.append(v)
    return tuple(out)


def _vehicle_table(resolved: Mapping[str, Any], limits: Mapping[str, Any]) -> dict[str, Any]:
    """The plan's resolved vehicle (cells with reference and layer) as a vehicle table."""
    cells = resolved.get("cells")
    if not isinstance(cells, list) or not cells:
        raise Unreadable("vehicle.cells: expected a non-empty list")
    table_cells, boundary = [], []
    for k, c in enumerate(cells):
        c = _table(c, f"vehicle.cells[{k}]")
        if "id" not in c:
            raise Unreadable(f"vehicle.cells[{k}].id: required")
        entry = {key: c[key] for key in ("id", "powered", "neighbors", "motorized", "arm_lengths") if key in c}
        if not c.get("neighbors"):
            entry.pop("neighbors", None)
            entry.pop("arm_lengths", None)
            entry.pop("motorized", None)
            if "reference" not in c:
                raise Unreadable(f"vehicle: cell {c['id']}.reference: required for a boundary cell")
            boundary.append((c["id"], c["reference"]))
        table_cells.append(entry)
    try:
        boundary.sort(key=lambda b: b[0])
    except TypeError:
        raise Unreadable("vehicle.cells: ids must be integers") from None
    return {
        "name": resolved.get("name", "vehicle"),
        "cell_radius": resolved.get("cell_radius"),
        "boundary": [ref for _, ref in boundary],
        "cells": table_cells,
        "limits": dict(limits),
    }


def _from_vehicle(vehicle: Any, **rest: Any) -> CheckSpec:
    index = {c.id: k for k, c in enumerate(vehicle.cells)}
    lim = vehicle.limits
    r = float(vehicle.cell_radius)
    return CheckSpec(
        cell_ids=tuple(str(c.id) for c in vehicle.cells),
        reference=vehicle.reference,
        cell_radius=r,
        lambda_min=float(vehicle.lambda_min),
        link_names=tuple(l.name for l in vehicle.links),
        link_i=np.array([index[l.cell] for l in vehicle.links], dtype=int),
        link_j=np.array([index[l.neighbor] for l in vehicle.links], dtype=int),
        link_reach=np.array([l.reach(r) for l in vehicle.links], dtype=float),
        v_max=float(lim.v_max),
        a_max=float(lim.a_max),
        elbow_min=math.radians(lim.elbow_min_deg),
        elbow_max=math.radians(lim.elbow_max_deg),
        elbow_rate_max=float(lim.elbow_rate_max),
        lambda_max=float(lim.lambda_max),
        clearance=float(lim.clearance),
        **rest,
    )


def spec_from_plan(doc: Mapping[str, Any]) -> CheckSpec:
    """The plan's own embedded copies of vehicle, limits, corridor, start and goal."""
    from planner.errors import BadInput
    from planner.model.vehicle import vehicle_from_table

    for key in ("vehicle", "limits", "corridor", "start", "goal"):
        if key not in doc:
            raise Unreadable(f"{key}: required")
    limits = _table(doc["limits"], "limits")
    limits = {k: v for k, v in limits.items() if k != "lambda_min"}  # derived, recomputed here
    limits.setdefault("clearance", 0.0)  # plans written before the clearance was recorded
    try:
        vehicle = vehicle_from_table(_vehicle_table(_table(doc["vehicle"], "vehicle"), limits), "vehicle")
    except BadInput as exc:
        raise Unreadable(str(exc)) from None
    return _from_vehicle(
        vehicle,
        corridor=_polygons(doc["corridor"], "corridor"),
        start=parse_pose(doc["start"], "start", complete=True),
        goal=parse_pose(doc["goal"], "goal", complete=False),
        start_velocity=_cell_velocities(doc.get("start_velocity"), vehicle.reference, "start_velocity"),
    )


def _cell_velocities(table: Any, reference: np.ndarray, where: str) -> np.ndarray | None:
    """Each cell's velocity ``Q_rate a_i + d_rate`` (m/s) of a ``start_velocity`` table."""
    if table is None:
        return None
    table = _table(table, where)
    unknown = sorted(set(table) - {"Q_rate", "d_rate"})
    if unknown:
        raise Unreadable(f"{where}: unknown keys {unknown} (allowed: Q_rate, d_rate)")
    q, d = table.get("Q_rate"), table.get("d_rate")
    if not (isinstance(q, (list, tuple)) and len(q) == 2 and all(isinstance(r, (list, tuple)) and len(r) == 2 for r in q)):
        raise Unreadable(f"{where}.Q_rate: expected a 2 x 2 array")
    if not (isinstance(d, (list, tuple)) and len(d) == 2):
        raise Unreadable(f"{where}.d_rate: expected 2 numbers")
    qd = np.array([[_finite(x, f"{where}.Q_rate[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(q)])
    dd = np.array([_finite(x, f"{where}.d_rate[{i}]") for i, x in enumerate(d)])
    return np.asarray(reference, float) @ qd.T + dd


def spec_from_request(request: Any) -> CheckSpec:
    """From a ``PlanRequest`` or a request table (its vehicle, limits, corridor, start, goal).

    Raises ``planner.errors.BadInput`` for an invalid request."""
    from planner.request.parse import PlanRequest, request_from_table, start_velocity_table

    if not isinstance(request, PlanRequest):
        request = request_from_table(request)
    return _from_vehicle(
        request.vehicle,
        corridor=tuple(np.array(r.vertices, dtype=float) for r in request.corridor),
        start=parse_pose(request.start.to_dict(), "request.start", complete=True),
        goal=parse_pose(request.goal.to_dict(), "request.goal", complete=False),
        start_velocity=(None if request.start_rate is None else _cell_velocities(
            start_velocity_table(request.start_rate), request.vehicle.reference, "request.start_velocity")),
    )
