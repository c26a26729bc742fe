"""The plan document ``atugv.plan/1`` as a typed model, and its one reader.

Every consumer of a plan (streamer, warm start, demo, plots) reads it through
``PlanDocument.of`` / ``read_plan``: a plan that does not fit is a ``BadInput`` naming the
field (``plan.samples.elbows.6-3: expected 40 samples, got 39``). The independent verifier keeps
its own parser, by design (docs/verification.md). Units: m, m/s, m/s^2, rad, s.
"""

from __future__ import annotations

import math
from enum import Enum
from itertools import chain
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping

import msgspec
import numpy as np
from msgspec import Meta

from planner.errors import BadInput, one_line
from planner.settings import BOUNDS
from planner.typed import convert, decode_json, decode_msgpack, encode_json

CellId = Annotated[int, Meta(ge=1)]
Positive = Annotated[float, Meta(gt=0)]
NonNegative = Annotated[float, Meta(ge=0)]
Vec2 = tuple[float, float]
Coordinates = tuple[float, float, float, float, float, float]


SCHEMA = "atugv.plan/1"


class PlanStatus(str, Enum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


class PlanCell(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One cell as the plan's vehicle resolves it: ``reference`` a_i (m), ``arm_lengths`` (m)."""

    id: CellId
    powered: bool
    neighbors: tuple[CellId, ...]
    motorized: tuple[CellId, ...]
    arm_lengths: tuple[float, ...]
    layer: Annotated[int, Meta(ge=0)]
    reference: Vec2


class PlanVehicle(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The resolved vehicle of a plan: cell radius and minimum distance (m), lambda_min."""

    name: str
    cell_radius: Positive
    d_min: Positive
    lambda_min: Positive
    cells: Annotated[tuple[PlanCell, ...], Meta(min_length=3)]

    def __post_init__(self) -> None:
        ids = [c.id for c in self.cells]
        if len(set(ids)) != len(ids):
            raise ValueError("cells: cell ids must be unique")
        for c in self.cells:
            for j in c.motorized:
                if j not in c.neighbors:
                    raise ValueError(f"cells: cell {c.id}: motorized link {c.id}-{j} is not one of its neighbours")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells)

    @property
    def powered(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells if c.powered)

    @property
    def unpowered(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.cells if not c.powered)

    @property
    def links(self) -> tuple[tuple[int, int], ...]:
        """Every bar linkage (i, j) as listed by the cells' neighbours."""
        return tuple((c.id, j) for c in self.cells for j in c.neighbors)

    @property
    def motorized_links(self) -> tuple[str, ...]:
        """Names "i-j" of the links whose elbows are driven by servos, in cell order."""
        return tuple(f"{c.id}-{j}" for c in self.cells for j in c.motorized)


class PlanLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The limits the plan was made to: m/s, m/s^2, degrees, rad/s; strains."""

    v_max: Positive
    a_max: Positive
    elbow_min_deg: float
    elbow_max_deg: float
    elbow_rate_max: Positive
    lambda_max: Positive
    lambda_min: Positive
    clearance: NonNegative = 0.0
    headroom: NonNegative = 0.0


class PlanRegion(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A convex corridor region: its vertices (m)."""

    vertices: Annotated[tuple[Vec2, ...], Meta(min_length=3)]


class PlanPose(msgspec.Struct, omit_defaults=True, frozen=True, forbid_unknown_fields=True):
    """A pose of the six coordinates; a coordinate left out is free (a goal's)."""

    lambda1: float | None = None
    lambda2: float | None = None
    sigma_r: float | None = None
    sigma_d: float | None = None
    d: Vec2 | None = None


class PlanStartVelocity(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``p_i' = Q_rate a_i + d_rate`` at the start (1/s, m/s)."""

    Q_rate: tuple[tuple[float, float], tuple[float, float]]
    d_rate: tuple[float, float]


class PlanPhase(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The time (s) the plan spends in corridor region ``region`` (None: the linear method's
    single phase, not tied to a region)."""

    region: Annotated[int, Meta(ge=0)] | None
    t0: float
    t1: float


class PlanSamples(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The plan sampled at ``rate_hz`` (Hz) on times ``t`` (s): coordinates ``q`` (lambda1,
    lambda2, sigma_r, sigma_d, dx, dy), every cell's position (m), velocity (m/s) and
    acceleration (m/s^2) by cell id, every link's elbow angle (rad) and rate (rad/s) by name."""

    rate_hz: Positive
    t: list[float]
    q: list[Coordinates]
    cells: dict[str, list[Vec2]]
    cell_velocity: dict[str, list[Vec2]]
    cell_acceleration: dict[str, list[Vec2]]
    elbows: dict[str, list[float]]
    elbow_rates: dict[str, list[float]]

    def __post_init__(self) -> None:
        n = _check_times_and_coordinates(self.t, self.q)
        for name, width in (("cells", 2), ("cell_velocity", 2), ("cell_acceleration", 2), ("elbows", 0), ("elbow_rates", 0)):
            for key, rows in getattr(self, name).items():
                where = f"{name}.{one_line(key)}"
                if len(rows) != n:
                    raise ValueError(f"{where}: expected {n} samples (one per t), got {len(rows)}")
                if len(rows) and not np.all(np.isfinite(_rows(rows, width))):
                    raise ValueError(f"{where}: must be finite")

    def times(self) -> np.ndarray:
        """(n,) sample times (s)."""
        return np.asarray(self.t, dtype=float)

    def coordinates(self) -> np.ndarray:
        """(n, 6) coordinates."""
        return _rows(self.q, 6)

    def position(self, cell: int) -> np.ndarray:
        """(n, 2) positions (m) of ``cell``."""
        return _rows(self.cells[str(cell)], 2)

    def velocity(self, cell: int) -> np.ndarray:
        return _rows(self.cell_velocity[str(cell)], 2)

    def acceleration(self, cell: int) -> np.ndarray:
        return _rows(self.cell_acceleration[str(cell)], 2)

    def elbow(self, link: str) -> np.ndarray:
        """(n,) elbow angles (rad) of link "i-j"."""
        return np.asarray(self.elbows[link], dtype=float)


def _check_times_and_coordinates(t: Any, q: Any) -> int:
    """The number of samples; ``ValueError`` naming ``t`` or ``q`` when they do not fit."""
    n = len(t)
    if not 1 <= n <= BOUNDS.max_samples:
        raise ValueError(f"t: expected 1 to {BOUNDS.max_samples} samples, got {n}")
    times = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError("t: must be finite and strictly increasing")
    if len(q) != n:
        raise ValueError(f"q: expected {n} samples (one per t), got {len(q)}")
    if not np.all(np.isfinite(_rows(q, 6))):
        raise ValueError("q: must be finite")
    return n


class _CoordinateSamples(msgspec.Struct, frozen=True):
    """``PlanSamples``' times ``t`` (s) and coordinates ``q``, checked as there."""

    t: list[float]
    q: list[Coordinates]

    def __post_init__(self) -> None:
        _check_times_and_coordinates(self.t, self.q)

    def times(self) -> np.ndarray:
        return np.asarray(self.t, dtype=float)

    def coordinates(self) -> np.ndarray:
        return _rows(self.q, 6)


class PlanTrajectory(msgspec.Struct, frozen=True):
    """What a warm start reads of a plan: its phases and sampled coordinates, typed and checked
    as in ``PlanDocument``; nothing else of the document is read (the door's plan has 7 cells'
    positions, velocities and accelerations and 6 elbows per sample beside its coordinates)."""

    phases: tuple[PlanPhase, ...]
    samples: _CoordinateSamples

    @classmethod
    def of(cls, plan: "PlanDocument | Mapping[str, Any]", where: str = "plan") -> "PlanTrajectory | PlanDocument":
        """The phases and coordinates of ``plan`` (a document is returned as is)."""
        if isinstance(plan, PlanDocument):
            return plan
        if not isinstance(plan, Mapping):
            return convert(plan, cls, where)  # the error says what it is
        part = {k: plan[k] for k in ("phases", "samples") if k in plan}
        if isinstance(part.get("samples"), Mapping):
            part["samples"] = {k: v for k, v in part["samples"].items() if k in ("t", "q")}
        return convert(part, cls, where)


def _rows(rows: Any, width: int) -> np.ndarray:
    """(n, width) float array of ``rows`` (tuples of ``width`` floats; width 0: a flat list),
    3x faster than ``np.asarray`` on nested sequences."""
    if width == 0 or isinstance(rows, np.ndarray):
        return np.asarray(rows, dtype=float).reshape((len(rows), width) if width else (len(rows),))
    flat = np.fromiter(chain.from_iterable(rows), dtype=float, count=len(rows) * width)
    return flat.reshape(len(rows), width)


class PlanDocument(msgspec.Struct, omit_defaults=True, frozen=True, forbid_unknown_fields=True):
    """A plan (docs/formats.md): what was asked, what was found, and its samples. ``id`` is a
    hash of ``request`` and the samples (``planner.documents.plan_file.plan_id``); ``verification`` is
    the report attached by the planner (not trusted by the streamer, which verifies again)."""

    schema: Literal["atugv.plan/1"]  # SCHEMA
    id: Annotated[str, Meta(min_length=1, max_length=64)]
    status: PlanStatus
    message: str
    method: str
    objective: str
    duration: NonNegative
    vehicle: PlanVehicle
    limits: PlanLimits
    corridor: tuple[PlanRegion, ...]
    start: PlanPose
    goal: PlanPose
    request: dict[str, Any]
    solver: dict[str, Any]
    phases: tuple[PlanPhase, ...]
    active_constraints: tuple[str, ...]
    samples: PlanSamples
    verification: dict[str, Any] | None = None
    map: dict[str, Any] | None = None  # the map the corridor was found on (path, digest, bottleneck, ...)
    start_velocity: PlanStartVelocity | None = None  # the affine map's rate at a moving start; absent: at rest

    def __post_init__(self) -> None:
        s = self.samples
        for name, table in (("cells", s.cells), ("cell_velocity", s.cell_velocity), ("cell_acceleration", s.cell_acceleration)):
            for c in self.vehicle.ids:
                if str(c) not in table:
                    raise ValueError(f"samples.{name}: no cell {c}")
        for link in self.vehicle.motorized_links:
            if link not in s.elbows:
                raise ValueError(f"samples.elbows: no motorized link {link}")
        if not math.isclose(s.t[-1] - s.t[0], self.duration, rel_tol=1e-6, abs_tol=1e-6):
            raise ValueError(f"duration: {self.duration} s, but the samples span {s.t[-1] - s.t[0]} s")

    @property
    def optimal(self) -> bool:
        return self.status is PlanStatus.OPTIMAL

    def to_dict(self) -> dict[str, Any]:
        """The document as JSON builtins, lists and dicts (what ``write_plan`` writes and the
        verifier reads)."""
        return msgspec.json.decode(encode_json(self))

    @classmethod
    def of(cls, plan: "PlanDocument | Mapping[str, Any]", where: str = "plan") -> "PlanDocument":
        """``plan`` as a typed document (a dict is read, a document returned as is)."""
        if isinstance(plan, PlanDocument):
            return plan
        return convert(plan, cls, where)

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str, where: str = "plan") -> "PlanDocument":
        return decode_json(payload, cls, where)


class _BinarySamples(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``PlanSamples`` in the binary sibling: every table little-endian float64 bytes, C order."""

    rate_hz: Positive
    t: bytes
    q: bytes
    cells: dict[str, bytes]
    cell_velocity: dict[str, bytes]
    cell_acceleration: dict[str, bytes]
    elbows: dict[str, bytes]
    elbow_rates: dict[str, bytes]


# PlanDocument's fields, types and defaults, but the binary samples
_BinaryPlan = msgspec.defstruct(
    "_BinaryPlan",
    [(f.name, _BinarySamples if f.name == "samples" else f.type) if f.required else
     (f.name, f.type, f.default) for f in msgspec.structs.fields(PlanDocument)],
    frozen=True, forbid_unknown_fields=True, omit_defaults=True)


def is_binary_plan(data: bytes | bytearray | memoryview) -> bool:
    """The bytes are the binary sibling (a MessagePack map); JSON starts with ``{`` or a space."""
    return len(data) > 0 and (0x80 <= data[0] <= 0x8F or data[0] in (0xDE, 0xDF))


def _floats(data: bytes, width: int, where: str) -> np.ndarray:
    """(n,) or (n, width) read-only float64 view of ``data``."""
    row = 8 * max(width, 1)
    if len(data) % row:
        raise BadInput(f"{where}: {len(data)} bytes, not a whole number of rows of {max(width, 1)} float64")
    a = np.frombuffer(data, dtype="<f8")
    return a.reshape(-1, width) if width else a


def plan_from_binary(payload: bytes | bytearray | memoryview, where: str = "plan") -> PlanDocument:
    """The binary sibling of ``atugv.plan/1`` (docs/formats.md) as the typed document, its
    sample tables as float arrays (no list per row); the same checks as the JSON reader."""
    raw: Any = decode_msgpack(payload, _BinaryPlan, where)
    s = raw.samples
    at = f"{where}.samples"
    tables = {name: {k: _floats(v, width, f"{at}.{name}.{one_line(k)}") for k, v in getattr(s, name).items()}
              for name, width in (("cells", 2), ("cell_velocity", 2), ("cell_acceleration", 2), ("elbows", 0), ("elbow_rates", 0))}
    try:
        samples = PlanSamples(rate_hz=s.rate_hz, t=_floats(s.t, 0, f"{at}.t"), q=_floats(s.q, 6, f"{at}.q"), **tables)  # type: ignore[arg-type]
    except ValueError as exc:
        raise BadInput(f"{at}.{one_line(str(exc))}") from None
    fields = {f: getattr(raw, f) for f in raw.__struct_fields__ if f != "samples"}
    try:
        return PlanDocument(samples=samples, **fields)
    except ValueError as exc:
        raise BadInput(f"{where}.{one_line(str(exc))}") from None


def read_plan(path: str | Path) -> PlanDocument:
    """The plan in file ``path`` (JSON or its binary sibling); anything that is not a readable plan is a ``BadInput`` naming
    the file and the field."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    except OSError as exc:
        raise BadInput(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return plan_from_bytes(data)
    except BadInput as exc:
        raise BadInput(f"{path}: {exc}") from None


def plan_from_bytes(data: bytes | bytearray | memoryview, where: str = "plan") -> PlanDocument:
    """A plan's bytes, JSON or its binary sibling (told apart by the first byte), as the typed
    document."""
    return plan_from_binary(data, where) if is_binary_plan(data) else PlanDocument.from_json(data, where)


__all__ = ["PlanCell", "PlanDocument", "is_binary_plan", "plan_from_binary", "PlanLimits", "PlanPhase", "PlanPose", "PlanRegion", "PlanSamples", "PlanTrajectory",
           "PlanVehicle", "plan_from_bytes", "read_plan"]
