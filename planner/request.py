"""Planning requests: parsing and validation of the request format (docs/formats.md)."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.bounds import check_count, check_depth, check_duration, check_extent, check_limits, check_tightened, wrap
from planner.corridor import Region, region_from_table
from planner.errors import BadInput, Infeasible
from planner.kinematics import COORD_NAMES, q_matrix
from planner.request_model import Objective, PoseTable, RequestTable, StartVelocityTable
from planner.schema import load_table_file
from planner.settings import BOUNDS
from planner.typed import convert
from planner.vehicle import LIMIT_KEYS, Limits, Vehicle, load_vehicle

POSE_KEYS: tuple[str, ...] = PoseTable.__struct_fields__


@dataclass(frozen=True)
class Pose:
    """Generalized coordinates; ``None`` marks a coordinate left free (goal only)."""

    lambda1: float | None = 1.0
    lambda2: float | None = 1.0
    sigma_r: float | None = 0.0
    sigma_d: float | None = 0.0
    d: tuple[float, float] | None = (0.0, 0.0)

    @property
    def is_complete(self) -> bool:
        return None not in (self.lambda1, self.lambda2, self.sigma_r, self.sigma_d, self.d)

    def vector(self) -> np.ndarray:
        """(6,) coordinates in COORD_NAMES order (requires a complete pose)."""
        assert self.is_complete
        return np.array([self.lambda1, self.lambda2, self.sigma_r, self.sigma_d, *self.translation()], dtype=float)

    def translation(self) -> tuple[float, float]:
        """d (m) of a pose whose translation is fixed."""
        if self.d is None:
            raise ValueError("this pose leaves its translation d free")
        return self.d

    def channels(self) -> np.ndarray:
        """(6,) (Q11, Q12, Q21, Q22, d1, d2) of a complete pose."""
        m = q_matrix(self.lambda1, self.lambda2, self.sigma_r, self.sigma_d)
        return np.array([*m, *self.translation()], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in POSE_KEYS:
            val = getattr(self, key)
            if val is not None:
                out[key] = list(val) if key == "d" else val
        return out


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
    map_info = None
    map_source = None
    if rt.map is not None:
        if rt.corridor:
            raise BadInput("map: give a map or a corridor, not both")
        corridor_tables, map_info, map_source = _corridor_from_map(rt, vehicle, start, goal, base_dir, allow_paths, map_dir)
    else:
        if not rt.corridor:
            raise BadInput("corridor: need at least one region (or a map)")
        corridor_tables = list(rt.corridor)
    check_count(len(corridor_tables), BOUNDS.max_regions, "corridor", "regions")
    corridor = tuple(region_from_table(r, k) for k, r in enumerate(corridor_tables))
    check_extent([("start.d", start.translation())] + ([("goal.d", goal.d)] if goal.d is not None else [])
                 + [(f"corridor[{r.index}].vertices[{k}]", v) for r in corridor for k, v in enumerate(r.vertices)], vehicle)
    objective, duration = rt.objective.minimize, rt.objective.duration
    start_rate = _start_rate(rt.start_velocity, vehicle)
    if objective is Objective.EFFORT:
        if duration is None:
            raise BadInput("objective.duration: required")
        check_duration(duration, "objective.duration")
    elif duration is not None:
        raise BadInput("objective.duration: only with minimize = \"effort\"")
    return PlanRequest(
        vehicle=vehicle,
        start=start,
        goal=goal,
        corridor=corridor,
        objective=objective,
        duration=duration,
        source=copy.deepcopy(dict(table)),
        map_info=map_info,
        start_rate=start_rate,
        map_source=map_source,
    )


def _inline_grid(spec: Any) -> Any:
    """The occupancy grid of an inline map (``map.image_base64``)."""
    import base64
    import binascii

    from planner.occupancy import INLINE_MAX_PIXELS, decode_image, grid_from_values

    if abs(spec.origin[2]) > 1e-9:
        raise BadInput(f"map.origin: yaw {spec.origin[2]} rad: rotated maps are not supported (rotate the image)")
    if not spec.free_thresh < spec.occupied_thresh:
        raise BadInput(f"map: free_thresh {spec.free_thresh} must be below occupied_thresh {spec.occupied_thresh}")
    try:
        data = base64.b64decode(spec.image_base64, validate=True)
    except (binascii.Error, ValueError):
        raise BadInput("map.image_base64: not valid base64") from None
    values, digest = decode_image(data, "map.image_base64", max_pixels=INLINE_MAX_PIXELS)
    return grid_from_values(values, spec.resolution, (spec.origin[0], spec.origin[1]), negate=spec.negate,
                            occupied_thresh=spec.occupied_thresh, free_thresh=spec.free_thresh, mode=spec.mode,
                            unknown=spec.unknown, digest=digest, source="(inline map)")


def _corridor_from_map(rt: RequestTable, vehicle: Vehicle, start: Pose, goal: Pose, base_dir: Path | None,
                       allow_paths: bool, map_dir: Path | None = None) -> tuple[list[Any], dict[str, Any], "MapSource"]:
    """The corridor tables found on the request's map, and what the plan records of the map."""
    from planner.feasibility import narrowest_width
    from planner.map_regions import corridor_from_map, settings_for
    from planner.occupancy import load_any_map
    from planner.request_model import MapTable

    spec = rt.map if isinstance(rt.map, MapTable) else MapTable(path=str(rt.map))
    if goal.d is None:
        raise BadInput("goal.d: required with a map (the route needs the goal's position)")
    if spec.image_base64 is not None:
        grid = _inline_grid(spec)
        path = None
    else:
        assert spec.path is not None
        if not allow_paths:
            if map_dir is None:
                raise BadInput("map.path: this planner service has no maps folder; send the image inline "
                               "(map.image_base64 with its resolution and origin)")
            path = served_map_path(spec.path, map_dir)
        else:
            path = Path(spec.path)
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
        grid = load_any_map(path, unknown=spec.unknown)
    w_min = narrowest_width(vehicle, vehicle.limits.clearance)
    found = corridor_from_map(grid, start.translation(), goal.d, w_min, settings_for(vehicle))
    base: dict[str, Any] = {"path": spec.path or "(inline)"}
    if path is not None:
        base["file"] = str(path.resolve())  # where the plot finds it again
    base.update(digest=grid.digest, unknown=spec.unknown, min_width=w_min)
    source = MapSource(grid, start.translation(), goal.d, w_min, settings_for(vehicle), base, (found.route,),
                       (found.bottleneck[1],))
    return _region_tables(found), source.record(found), source


def _region_tables(found: Any) -> list[Any]:
    from planner.request_model import RegionTable

    return [RegionTable(tuple((float(x), float(y)) for x, y in r)) for r in found.regions]


@dataclass(frozen=True, eq=False)
class MapSource:
    """The map a request's corridor was found on, kept to find the next best route when the
    planner fails on the routes in ``routes`` (``planner.map_regions``). ``base``: what the
    plan records of the map itself (path, file, digest, unknown, min_width)."""

    grid: Any  # planner.occupancy.OccupancyGrid
    start: tuple[float, float]
    goal: tuple[float, float]
    w_min: float
    settings: Any  # planner.map_regions.RegionSettings
    base: Mapping[str, Any]
    routes: tuple[np.ndarray, ...]
    bottlenecks: tuple[tuple[float, float], ...]  # per route, its narrowest place (m)

    def record(self, found: Any) -> dict[str, Any]:
        """The plan's ``map`` record of corridor ``found`` (route ``len(routes) - 1``)."""
        return {**self.base, "bottleneck": {"width": found.bottleneck[0], "at": list(found.bottleneck[1])},
                "overlaps": list(found.overlaps), "route_length": float(np.linalg.norm(np.diff(found.route, axis=0), axis=1).sum()),
                "route_index": len(self.routes) - 1}

    def next_route(self, request: "PlanRequest") -> "PlanRequest | None":
        """``request`` on the next best route, away from ``routes`` (None when there is none: no
        corridor, or one through the narrowest place of a route already tried: where the
        planner failed is most likely where the vehicle squeezes most, so a new route passes
        elsewhere)."""
        from planner.map_regions import corridor_from_map

        try:
            found = corridor_from_map(self.grid, self.start, self.goal, self.w_min, self.settings, avoid=self.routes)
        except (BadInput, Infeasible):
            return None
        if any(float(np.min(np.linalg.norm(found.route - np.asarray(b), axis=1))) <= self.w_min for b in self.bottlenecks):
            return None  # through a narrowest place already tried
        source = replace(self, routes=(*self.routes, found.route), bottlenecks=(*self.bottlenecks, found.bottleneck[1]))
        corridor = tuple(region_from_table(r, k) for k, r in enumerate(_region_tables(found)))
        return replace(request, corridor=corridor, map_info=source.record(found), map_source=source)


def served_map_path(name: str, map_dir: Path) -> Path:
    """The file ``name`` (relative, e.g. ``depot.yaml``) inside the service's maps folder
    ``map_dir``; BadInput naming ``map.path`` for an absolute name, one that leaves the folder,
    or one that is not there (listing the maps it has)."""
    given = Path(name)
    root = Path(map_dir).resolve()
    if given.is_absolute():
        raise BadInput(f"map.path: '{name}': give a map of the service's maps folder by its name, not an absolute path")
    path = (root / given).resolve()
    if root not in path.parents:
        raise BadInput(f"map.path: '{name}' is outside the service's maps folder")
    if not path.is_file():
        have = sorted(p.name for p in root.iterdir() if p.suffix in (".yaml", ".yml", ".toml", ".json")) if root.is_dir() else []
        raise BadInput(f"map.path: '{name}' is not in the service's maps folder (it has: {', '.join(have) or 'none'})")
    return path


def load_request(path: str | Path) -> PlanRequest:
    """Read a request file (TOML or JSON); vehicle paths are relative to the file."""
    path = Path(path)
    return request_from_table(load_table_file(path), base_dir=path.parent)


__all__ = ["Objective", "Pose", "PlanRequest", "request_from_table", "load_request", "COORD_NAMES", "LIMIT_KEYS",
           "START_CURRENT", "MeasuredStartNeeded", "served_map_path", "start_velocity_table", "start_pose", "wants_current_start", "with_start"]
