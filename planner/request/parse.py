"""Planning requests: parsing and validation of the request format (docs/formats.md)."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from planner.errors import BadInput
from planner.formats.bounds import check_count, check_depth, check_duration, check_extent, check_limits, check_tightened, wrap
from planner.formats.schema import load_table_file
from planner.formats.tables import Objective, PoseTable, RequestTable, StartVelocityTable
from planner.model.corridor import Region, region_from_table
from planner.model.kinematics import COORD_NAMES
from planner.model.pose import POSE_KEYS, Pose
from planner.model.vehicle import LIMIT_KEYS, Limits, Vehicle, load_vehicle
from planner.settings import BOUNDS
from planner.typed import convert

if TYPE_CHECKING:
    from planner.maps.spec import MapSource

@dataclass(frozen=True)
class PlanRequest:
    """A validated request: the vehicle with its effective limits, start, goal, corridor, objective."""

    vehicle: Vehicle
    start: Pose
    goal: Pose
    corridor: tuple[Region, ...]
    objective: Objective = Objective.TIME
    duration: float | None = None  # s, required for Objective.EFFORT
    source: Mapping[str, Any] | None = None  # the request as given (vehicle resolved by name/path)
    map_info: Mapping[str, Any] | None = None  # the map the corridor was found on (path, digest, route, regions)
    start_rate: tuple[float, float, float, float, float, float] | None = None  # channel rates at a moving start (1/s, m/s)
    map_source: "MapSource | None" = None  # the map the corridor was found on: for the next best route

    @property
    def start_moving(self) -> bool:
        return self.start_rate is not None and any(x != 0.0 for x in self.start_rate)

    def start_rates(self) -> np.ndarray:
        """(6,) rates of the channels (Q11, Q12, Q21, Q22 in 1/s; d1, d2 in m/s) at the start."""
        return np.zeros(6) if self.start_rate is None else np.array(self.start_rate, dtype=float)

    @property
    def limits(self) -> Limits:
        return self.vehicle.limits

    def to_dict(self) -> dict[str, Any]:
        """The normalized request, self-contained (inline vehicle table)."""
        table = self.vehicle.to_table()
        out: dict[str, Any] = {
            "vehicle": table,
            "start": self.start.to_dict(),
            "goal": self.goal.to_dict(),
            "limits": self.limits.to_dict(),
            "corridor": [r.to_dict() for r in self.corridor],
            "objective": {"minimize": self.objective.value},
        }
        if self.duration is not None:
            out["objective"]["duration"] = self.duration
        if self.start_rate is not None:
            out["start_velocity"] = start_velocity_table(self.start_rate)
        return out


def start_velocity_table(rate: Any) -> dict[str, Any]:
    """The request's ``start_velocity`` table of (6,) channel rates."""
    r = [float(x) for x in rate]
    return {"Q_rate": [[r[0], r[1]], [r[2], r[3]]], "d_rate": [r[4], r[5]]}


def _start_rate(table: StartVelocityTable | None, vehicle: Vehicle) -> tuple[float, float, float, float, float, float] | None:
    """The channel rates of ``start_velocity``; BadInput naming the cell whose start speed
    exceeds v_max (a plan cannot begin above the limit it keeps)."""
    if table is None:
        return None
    (q11, q12), (q21, q22) = table.Q_rate
    rate = (q11, q12, q21, q22, *table.d_rate)
    qd = np.array([[q11, q12], [q21, q22]])
    speeds = np.linalg.norm(vehicle.reference @ qd.T + np.array(table.d_rate), axis=1)
    k = int(np.argmax(speeds))
    v_max = vehicle.limits.v_max
    if speeds[k] > v_max * (1 + 1e-9):
        raise BadInput(f"start_velocity: cell {vehicle.cells[k].id} would start at {speeds[k]:.4g} m/s, above v_max = {v_max:g} m/s")
    return rate


START_CURRENT = "current"


class MeasuredStartNeeded(BadInput):
    """``start = "current"`` reached a planner that cannot measure the vehicle (exit code 2)."""


def wants_current_start(table: Mapping[str, Any]) -> bool:
    """Whether a request table asks to plan from the vehicle's measured pose."""
    return isinstance(table, Mapping) and table.get("start") == START_CURRENT


def with_start(table: Mapping[str, Any], start: Pose) -> dict[str, Any]:
    """A copy of request ``table`` whose start is the (complete) pose ``start``."""
    return {**copy.deepcopy(dict(table)), "start": start.to_dict()}


def _pose(table: PoseTable | str | None, where: str, *, is_goal: bool) -> Pose:
    if isinstance(table, str):  # start = "current" (the model allows no other string)
        raise MeasuredStartNeeded(
            f'{where}: "{START_CURRENT}" is the measured pose of the vehicle; only the planner service and '
            f"`atugv goto` read the motion capture to resolve it (atugv plan needs a start pose)")
    if table is None:
        return Pose() if not is_goal else Pose(None, None, None, None, None)
    vals = {k: getattr(table, k) for k in POSE_KEYS if getattr(table, k) is not None}
    if is_goal:
        if ("lambda1" in vals) != ("lambda2" in vals):
            raise BadInput(f"{where}: give lambda1 and lambda2 together (or neither)")
        if "sigma_d" in vals and "lambda1" not in vals:
            raise BadInput(f"{where}.sigma_d: needs lambda1 and lambda2")
        return Pose(**{k: vals.get(k) for k in POSE_KEYS})
    defaults = Pose()
    return Pose(**{k: vals.get(k, getattr(defaults, k)) for k in POSE_KEYS})


def start_pose(table: PoseTable, where: str = "start", vehicle: Vehicle | None = None) -> Pose:
    """A complete pose from a pose table whose missing coordinates take the start defaults
    (the reference shape at the origin), with angles wrapped; with ``vehicle``, its strains
    are checked against the vehicle's bounds."""
    pose = _wrapped(_pose(table, where, is_goal=False), Pose(None, None, None, None, None))[0]
    if vehicle is not None:
        _check_strains(pose, vehicle, where)
    return pose


def _wrapped(start: Pose, goal: Pose) -> tuple[Pose, Pose]:
    """Angles moved by whole turns: the start's sigma_r into (-pi, pi] and sigma_d into
    (-pi/2, pi/2]; the goal's within half a turn of the start's (the same shape; a request
    never means "turn ten times")."""
    assert start.sigma_r is not None and start.sigma_d is not None  # a start pose is complete
    sr = wrap(start.sigma_r, 2 * math.pi)
    sd = wrap(start.sigma_d, math.pi)
    start = replace(start, sigma_r=sr, sigma_d=sd)
    if goal.sigma_r is not None:
        goal = replace(goal, sigma_r=wrap(goal.sigma_r, 2 * math.pi, sr))
    if goal.sigma_d is not None:
        goal = replace(goal, sigma_d=wrap(goal.sigma_d, math.pi, sd))
    return start, goal


def _check_strains(pose: Pose, vehicle: Vehicle, where: str) -> None:
    lo, hi = vehicle.lambda_min, vehicle.limits.lambda_max
    for key in ("lambda1", "lambda2"):
        val = getattr(pose, key)
        if val is not None and not lo - 1e-12 <= val <= hi + 1e-12:
            raise BadInput(f"{where}.{key}: {val} outside the strain bounds [lambda_min = {lo:.4f}, lambda_max = {hi}]")


def request_from_table(table: Mapping[str, Any], *, base_dir: Path | None = None, where: str = "request",
                       allow_paths: bool = True, map_dir: Path | None = None) -> PlanRequest:
    """Parse and validate a request table (from TOML or JSON). ``allow_paths=False`` (the
    service) takes the vehicle only as a shipped name or an inline table, and a map path only
    as a file inside ``map_dir`` (the service's maps folder; None: no map paths)."""
    from planner.maps.spec import corridor_from_spec, map_spec

    rt, vehicle, start, goal = _head(table, base_dir, where, allow_paths)
    map_info = None
    map_source = None
    if rt.map is not None:
        corridor_tables, map_info, map_source = corridor_from_spec(map_spec(rt.map), vehicle, start.translation(), _goal_d(goal),
                                                                   base_dir, allow_paths, map_dir, poses=(start, goal))
    else:
        corridor_tables = list(rt.corridor)
    check_count(len(corridor_tables), BOUNDS.max_regions, "corridor", "regions")
    # the vertices as given, before their geometry (a corridor at 1e300 m overflowed in it)
    check_extent([(f"corridor[{i}].vertices[{k}]", v) for i, r in enumerate(corridor_tables) for k, v in enumerate(r.vertices)], vehicle)
    corridor = tuple(region_from_table(r, k) for k, r in enumerate(corridor_tables))
    return PlanRequest(
        vehicle=vehicle,
        start=start,
        goal=goal,
        corridor=corridor,
        objective=rt.objective.minimize,
        duration=rt.objective.duration,
        source=copy.deepcopy(dict(table)),
        map_info=map_info,
        start_rate=_start_rate(rt.start_velocity, vehicle),
        map_source=map_source,
    )


@dataclass(frozen=True)
class CheckedRequest:
    """A request table checked in bounded work (``check_request_table``). ``request`` is the
    parsed request, or None for a request with a map: its map is decoded and the corridor found
    on it by ``parsed()`` (in the service, inside a worker's memory limit), the table's one parse."""

    table: Mapping[str, Any]
    request: PlanRequest | None
    allow_paths: bool = True
    map_dir: Path | None = None

    def parsed(self) -> PlanRequest:
        if self.request is not None:
            return self.request
        return request_from_table(self.table, allow_paths=self.allow_paths, map_dir=self.map_dir)


def check_request_table(table: Mapping[str, Any], *, allow_paths: bool = True, map_dir: Path | None = None) -> CheckedRequest:
    """What ``request_from_table`` checks, in bounded work: a request without a map is parsed
    (and kept); one with a map is checked up to the map's header or its place in ``map_dir``
    (``planner.maps.spec.check_map_spec``), its decoding and the corridor search left to
    ``CheckedRequest.parsed``."""
    from planner.maps.spec import check_map_spec, map_spec

    if not (isinstance(table, Mapping) and table.get("map") is not None):
        return CheckedRequest(table, request_from_table(table, allow_paths=allow_paths, map_dir=map_dir), allow_paths, map_dir)
    rt, vehicle, _start, goal = _head(table, None, "request", allow_paths)
    _goal_d(goal)
    _start_rate(rt.start_velocity, vehicle)
    check_map_spec(map_spec(rt.map), allow_paths, map_dir)
    return CheckedRequest(table, None, allow_paths, map_dir)


def _goal_d(goal: Pose) -> tuple[float, float]:
    if goal.d is None:
        raise BadInput("goal.d: required with a map (the route needs the goal's position)")
    return goal.d


def _head(table: Mapping[str, Any], base_dir: Path | None, where: str, allow_paths: bool
          ) -> tuple[RequestTable, Vehicle, Pose, Pose]:
    """The typed request, its vehicle and its start and goal poses, with every check that
    needs no corridor (limits, strains, extents, objective; a map or a corridor, not both)."""
    if not isinstance(table, Mapping):
        raise BadInput(f"{where}: expected a table, got {type(table).__name__}")
    check_depth(table, where)
    rt = convert(table, RequestTable, where, root_only=True)
    vehicle = load_vehicle(rt.vehicle, base_dir=base_dir, allow_paths=allow_paths)
    if rt.limits is not None:
        limits = vehicle.limits.updated(rt.limits, "limits")
        check_tightened(rt.limits.given(), vehicle.limits, "limits")
        check_limits(limits, "limits")
        vehicle = vehicle.with_limits(limits)
    start = _pose(rt.start, "start", is_goal=False)
    goal = _pose(rt.goal, "goal", is_goal=True)
    start, goal = _wrapped(start, goal)
    _check_strains(start, vehicle, "start")
    _check_strains(goal, vehicle, "goal")
    if rt.map is not None and rt.corridor:
        raise BadInput("map: give a map or a corridor, not both")
    if rt.map is None and not rt.corridor:
        raise BadInput("corridor: need at least one region (or a map)")
    check_extent([("start.d", start.translation())] + ([("goal.d", goal.d)] if goal.d is not None else []), vehicle)
    objective, duration = rt.objective.minimize, rt.objective.duration
    if objective is Objective.EFFORT:
        if duration is None:
            raise BadInput("objective.duration: required")
        check_duration(duration, "objective.duration")
    elif duration is not None:
        raise BadInput("objective.duration: only with minimize = \"effort\"")
    return rt, vehicle, start, goal


def load_request(path: str | Path) -> PlanRequest:
    """Read a request file (TOML or JSON); vehicle paths are relative to the file."""
    path = Path(path)
    return request_from_table(load_table_file(path), base_dir=path.parent)


__all__ = ["Objective", "Pose", "PlanRequest", "CheckedRequest", "check_request_table", "request_from_table", "load_request", "COORD_NAMES", "LIMIT_KEYS",
           "START_CURRENT", "MeasuredStartNeeded", "start_velocity_table", "start_pose", "wants_current_start", "with_start"]
