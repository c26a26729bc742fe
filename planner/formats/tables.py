"""The shape of a request and of a vehicle table (docs/formats.md) as typed models (msgspec).

A table read from TOML or JSON is converted to these models first: unknown or missing keys,
wrong types, numbers out of their ranges and non-finite numbers are refused there, one line
naming the field (``start.lambda1: expected float > 0.0``). What needs more than one field
(the vehicle's graph and geometry, strains against lambda_min, the corridor's convexity, the
work bounds) is checked by ``planner.model.vehicle``, ``planner.model.corridor`` and ``planner.request.parse``
on the typed values. Units: m, m/s, m/s^2, degrees, rad, rad/s, s.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

Positive = Annotated[float, Meta(gt=0)]
NonNegative = Annotated[float, Meta(ge=0)]
Vec2 = tuple[float, float]


class Objective(str, Enum):
    TIME = "time"
    EFFORT = "effort"


def _finite(obj: msgspec.Struct) -> None:
    """Every float of ``obj``'s own fields (and of tuples of them) finite: TOML has nan and inf."""
    for name in obj.__struct_fields__:
        value = getattr(obj, name)
        items = value if isinstance(value, tuple) else (value,)
        for k, item in enumerate(items):
            parts = item if isinstance(item, tuple) else (item,)
            for j, x in enumerate(parts):
                if isinstance(x, float) and not math.isfinite(x):
                    where = name + (f"[{k}]" if isinstance(value, tuple) else "") + (f"[{j}]" if isinstance(item, tuple) else "")
                    raise ValueError(f"{where}: must be finite, got {x}")


class PoseTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A pose of the six coordinates; a goal may leave coordinates out (free)."""

    lambda1: Positive | None = None
    lambda2: Positive | None = None
    sigma_r: float | None = None  # rad
    sigma_d: float | None = None  # rad
    d: Vec2 | None = None  # m

    def __post_init__(self) -> None:
        _finite(self)


class LimitsTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """Limits to override (each optional): m/s, m/s^2, degrees, rad/s, strain, m, share."""

    v_max: Positive | None = None
    a_max: Positive | None = None
    elbow_min_deg: Positive | None = None
    elbow_max_deg: Positive | None = None
    elbow_rate_max: Positive | None = None
    lambda_max: Positive | None = None
    clearance: NonNegative | None = None
    headroom: Annotated[float, Meta(ge=0, le=0.5)] | None = None

    def __post_init__(self) -> None:
        _finite(self)

    def given(self) -> dict[str, float]:
        """The limits this table sets."""
        return {k: getattr(self, k) for k in self.__struct_fields__ if getattr(self, k) is not None}


class CellTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A cell: a boundary cell has no neighbours; an interior cell three, with one arm length
    (m) each (or the vehicle's ``arm_length``); ``motorized`` neighbours have servo elbows."""

    id: int
    powered: bool
    neighbors: tuple[int, ...] = ()
    motorized: tuple[int, ...] = ()
    arm_lengths: tuple[Positive, ...] | None = None

    def __post_init__(self) -> None:
        _finite(self)


class VehicleTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A vehicle: cell radius and default arm length (m), the boundary cells' reference
    positions (m, in the order of their ids), the cells, the vehicle's limits."""

    cell_radius: Positive
    name: str = "vehicle"
    arm_length: Positive | None = None
    boundary: tuple[Vec2, ...] | None = None
    cells: tuple[CellTable, ...] = ()
    limits: LimitsTable = msgspec.field(default_factory=LimitsTable)

    def __post_init__(self) -> None:
        _finite(self)


class RegionTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A convex corridor region: its vertices (m), either order."""

    vertices: tuple[Vec2, ...]

    def __post_init__(self) -> None:
        _finite(self)


class ObjectiveTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Minimize the time, or the effort over a given ``duration`` (s)."""

    minimize: Objective = Objective.TIME
    duration: Positive | None = None

    def __post_init__(self) -> None:
        _finite(self)


class MapTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An occupancy-grid map from which the corridor is found: a ROS ``map_server`` YAML file
    (``path``, relative to the request file), or the image inline (``image_base64``: a PNG or
    PGM file in base64, with the YAML's keys: ``resolution`` m/pixel, ``origin`` [x, y, 0] m,
    ``negate``, ``occupied_thresh``, ``free_thresh``, ``mode``) as the planner service takes it.
    ``unknown`` pixels are obstacles unless "free"."""

    path: Annotated[str, Meta(min_length=1)] | None = None
    image_base64: Annotated[str, Meta(min_length=1)] | None = None
    resolution: Annotated[float, Meta(ge=1e-4, le=100)] | None = None  # m/pixel, as a map YAML's
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    negate: bool = False
    occupied_thresh: Annotated[float, Meta(ge=0, le=1)] = 0.65
    free_thresh: Annotated[float, Meta(ge=0, le=1)] = 0.25
    mode: Literal["trinary", "scale", "raw"] = "trinary"
    unknown: Literal["obstacle", "free"] = "obstacle"

    def __post_init__(self) -> None:
        _finite(self)
        if (self.path is None) == (self.image_base64 is None):
            raise ValueError("path: give the map's path or its image_base64 (one of them)")
        if self.image_base64 is not None and self.resolution is None:
            raise ValueError("resolution: required with image_base64 (m/pixel)")


class StartVelocityTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The affine map's rate at the start: ``p_i' = Q_rate a_i + d_rate`` for every cell
    (``Q_rate`` row-major 2 x 2, 1/s; ``d_rate`` m/s). Absent: the start is at rest."""

    Q_rate: tuple[Vec2, Vec2] = ((0.0, 0.0), (0.0, 0.0))
    d_rate: Vec2 = (0.0, 0.0)

    def __post_init__(self) -> None:
        _finite(self)


class RequestTable(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A planning request: the vehicle (a shipped name, a file path, or an inline table),
    start (default: the reference shape at the origin; ``"current"``: the measured pose, which
    the planner service or ``atugv goto`` fits from the motion capture first) and goal poses, limits that tighten
    the vehicle's, the corridor (ordered, overlapping convex regions), the objective."""

    vehicle: str | VehicleTable
    start: PoseTable | Literal["current"] | None = None
    start_velocity: StartVelocityTable | None = None  # a moving start (replanning); absent: at rest
    goal: PoseTable | None = None
    limits: LimitsTable | None = None
    corridor: tuple[RegionTable, ...] = ()
    map: Annotated[str, Meta(min_length=1)] | MapTable | None = None  # instead of corridor: found on the map
    objective: ObjectiveTable = msgspec.field(default_factory=ObjectiveTable)


__all__ = ["CellTable", "LimitsTable", "MapTable", "Objective", "ObjectiveTable", "PoseTable", "RegionTable", "RequestTable", "StartVelocityTable", "VehicleTable"]
