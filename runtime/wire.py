"""Runtime wire messages: frozen dataclasses with strict JSON encoding and decoding.

Every message is validated when it is built (so an invalid message can neither be sent nor
received); ``decode`` rejects unknown or missing keys, wrong types and non-finite numbers with a
``WireError`` naming the field (``CellSetpoint.p[1]``). Units: m, m/s, m/s^2, rad, UNIX s.
Payload shapes are those of ``runtime.keys``; ``docs/runtime.md`` documents them.

API (stable, shared with the agent/simulator/demo):
``msg.to_bytes()``, ``Cls.from_bytes(payload)``, ``Cls.from_dict(table)``, ``msg.to_dict()``;
``ErrorReply.from_exception(exc)``, ``ErrorReply.to_exception()``; ``decode_plan_reply(payload) -> dict | ErrorReply``;
``PlanQuery`` for the planner service's query payload.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

from planner.errors import AtugvError, BadInput, one_line

ERROR_KINDS = ("bad_request", "infeasible", "failed", "busy")
PLAN_METHODS = ("ocp", "ipopt", "linear")
_LINK_RE = re.compile(r"^[1-9][0-9]*-[1-9][0-9]*$")


class WireError(BadInput):
    """A payload that is not a valid message; ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self._message = message

    def __reduce__(self):  # picklable across the worker pool
        return (type(self), (self.field, self._message))


# ---------------------------------------------------------------------------------------------
# Field checks (each names the field it checks).


def loads(payload: bytes | bytearray | memoryview | str, where: str) -> Any:
    """Parse JSON; a ``WireError`` naming ``where`` if it is not JSON. NaN/Infinity parse to
    floats here and are rejected by the field checks, which name the field."""
    try:
        if not isinstance(payload, str):
            payload = bytes(payload).decode("utf-8")
        return json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:
        raise WireError(where, f"not valid JSON: {exc}") from None
    except RecursionError:
        raise WireError(where, "not valid JSON: nested too deeply") from None


def dumps(obj: Any) -> bytes:
    """Compact UTF-8 JSON; refuses non-finite numbers."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def wire_table(value: Any, where: str, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise WireError(where, f"expected an object, got {type(value).__name__}")
    allowed = keys + optional
    for key in value:
        if key not in allowed:
            raise WireError(f"{where}.{one_line(str(key))}", f"unknown key (allowed: {', '.join(allowed)})")
    for key in keys:
        if key not in value:
            raise WireError(f"{where}.{key}", "required")
    return value


def wire_number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireError(where, f"expected a number, got {type(value).__name__}")
    x = float(value)
    if not math.isfinite(x):
        raise WireError(where, f"must be finite, got {x}")
    return x


def _int(value: Any, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(where, f"expected an integer, got {type(value).__name__}")
    if value < minimum:
        raise WireError(where, f"must be >= {minimum}, got {value}")
    return int(value)


def _str(value: Any, where: str, *, nonempty: bool = True) -> str:
    if not isinstance(value, str):
        raise WireError(where, f"expected a string, got {type(value).__name__}")
    if nonempty and not value:
        raise WireError(where, "must not be empty")
    return value


def _vec2(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise WireError(where, "expected [x, y] (2 numbers)")
    return (wire_number(value[0], f"{where}[0]"), wire_number(value[1], f"{where}[1]"))


def _choice(value: Any, where: str, allowed: tuple[str, ...]) -> str:
    _str(value, where)
    if value not in allowed:
        raise WireError(where, f"'{value}' is not one of: {', '.join(allowed)}")
    return value


# ---------------------------------------------------------------------------------------------
# Messages.


class _Message:
    """Common encode/decode; subclasses define ``_NAME``, ``_KEYS``, ``to_dict``, ``_parse``."""

    _NAME: ClassVar[str]
    _KEYS: ClassVar[tuple[str, ...]]

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    def to_bytes(self) -> bytes:
        return dumps(self.to_dict())

    @classmethod
    def from_dict(cls, table: Any):
        return cls._parse(wire_table(table, cls._NAME, cls._KEYS))

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview | str):
        return cls.from_dict(loads(payload, cls._NAME))

    @classmethod
    def _parse(cls, table: Mapping[str, Any]):  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True)
class CellSetpoint(_Message):
    """Setpoint of one powered cell at ``t_exec`` (UNIX s): position ``p`` (m), velocity ``v``
    (m/s), acceleration ``a`` (m/s^2), world frame. ``seq`` counts samples of one plan from 0."""

    plan_id: str
    seq: int
    t_exec: float
    p: tuple[float, float]
    v: tuple[float, float]
    a: tuple[float, float]

    _NAME: ClassVar[str] = "CellSetpoint"
    _KEYS: ClassVar[tuple[str, ...]] = ("plan_id", "seq", "t_exec", "p", "v", "a")

    def __post_init__(self) -> None:
        n = self._NAME
        object.__setattr__(self, "plan_id", _str(self.plan_id, f"{n}.plan_id"))
        object.__setattr__(self, "seq", _int(self.seq, f"{n}.seq"))
        object.__setattr__(self, "t_exec", wire_number(self.t_exec, f"{n}.t_exec"))
        for key in ("p", "v", "a"):
            object.__setattr__(self, key, _vec2(getattr(self, key), f"{n}.{key}"))

    def to_dict(self) -> dict[str, Any]:
        return {"plan_id": self.plan_id, "seq": self.seq, "t_exec": self.t_exec,
                "p": list(self.p), "v": list(self.v), "a": list(self.a)}

    @classmethod
    def _parse(cls, t: Mapping[str, Any]) -> "CellSetpoint":
        return cls(t["plan_id"], t["seq"], t["t_exec"], t["p"], t["v"], t["a"])


@dataclass(frozen=True)
class ElbowSetpoints(_Message):
    """Elbow angles (rad) of the motorized links ("i-j") at ``t_exec`` (UNIX s)."""

    plan_id: str
    seq: int
    t_exec: float
    angles: Mapping[str, float] = field(default_factory=dict)

    _NAME: ClassVar[str] = "ElbowSetpoints"
    _KEYS: ClassVar[tuple[str, ...]] = ("plan_id", "seq", "t_exec", "angles")

    def __post_init__(self) -> None:
        n = self._NAME
        object.__setattr__(self, "plan_id", _str(self.plan_id, f"{n}.plan_id"))
        object.__setattr__(self, "seq", _int(self.seq, f"{n}.seq"))
        object.__setattr__(self, "t_exec", wire_number(self.t_exec, f"{n}.t_exec"))
        if not isinstance(self.angles, Mapping):
            raise WireError(f"{n}.angles", f"expected an object, got {type(self.angles).__name__}")
        angles: dict[str, float] = {}
        for name, val in self.angles.items():
            if not isinstance(name, str) or not _LINK_RE.match(name):
                raise WireError(f"{n}.angles", f"link name '{name}' is not of the form 'i-j'")
            angles[name] = wire_number(val, f"{n}.angles.{name}")
        object.__setattr__(self, "angles", angles)

    def __hash__(self) -> int:
        return hash((self.plan_id, self.seq, self.t_exec, tuple(sorted(self.angles.items()))))

    def to_dict(self) -> dict[str, Any]:
        return {"plan_id": self.plan_id, "seq": self.seq, "t_exec": self.t_exec, "angles": dict(self.angles)}

    @classmethod
    def _parse(cls, t: Mapping[str, Any]) -> "ElbowSetpoints":
        return cls(t["plan_id"], t["seq"], t["t_exec"], t["angles"])


@dataclass(frozen=True)
class Arm(_Message):
    """Arm every agent for ``plan_id``, whose sample 0 executes at ``t_start`` (UNIX s).
    Agents follow only the most recently armed plan id (a newer arm preempts)."""

    plan_id: str
    t_start: float

    _NAME: ClassVar[str] = "Arm"
    _KEYS: ClassVar[tuple[str, ...]] = ("plan_id", "t_start")

    def __post_init__(self) -> None:
        object.__setattr__(self, "plan_id", _str(self.plan_id, "Arm.plan_id"))
        object.__setattr__(self, "t_start", wire_number(self.t_start, "Arm.t_start"))

    def to_dict(self) -> dict[str, Any]:
        return {"plan_id": self.plan_id, "t_start": self.t_start}

    @classmethod
    def _parse(cls, t: Mapping[str, Any]) -> "Arm":
        return cls(t["plan_id"], t["t_start"])


@dataclass(frozen=True)
class Abort(_Message):
    """Stop every agent now (whatever plan is armed); ``reason`` is free text (may be empty)."""

    reason: str = ""

    _NAME: ClassVar[str] = "Abort"
    _KEYS: ClassVar[tuple[str, ...]] = ("reason",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "reason", _str(self.reason, "Abort.reason", nonempty=False))

    def to_dict(self) -> dict[str, Any]:
        return {"reason": self.reason}

    @classmethod
    def _parse(cls, t: Mapping[str, Any]) -> "Abort":
        return cls(t["reason"])


@dataclass(frozen=True)
class ErrorReply(_Message):
    """Error reply of the planner service; encoded as ``{"error": {"kind", "message"}}``.
    ``kind``: bad_request (BadInput), infeasible (Infeasible), failed (anything else)."""

    kind: str
    message: str

    _NAME: ClassVar[str] = "ErrorReply"
    _KEYS: ClassVar[tuple[str, ...]] = ("error",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", _choice(self.kind, "ErrorReply.error.kind", ERROR_KINDS))
        object.__setattr__(self, "message", _str(self.message, "ErrorReply.error.message", nonempty=False))

    def to_dict(self) -> dict[str, Any]:
        return {"error": {"kind": self.kind, "message": self.message}}

    @classmethod
    def _parse(cls, t: Mapping[str, Any]) -> "ErrorReply":
        inner = wire_table(t["error"], "ErrorReply.error", ("kind", "message"))
        return cls(inner["kind"], inner["message"])

    @classmethod
    def from_exception(cls, exc: BaseException) -> "ErrorReply":
        """The one mapping of exceptions to error kinds: a typed ``AtugvError`` carries its kind;
        anything else (a crash) is ``failed`` with the exception's type in the message."""
        if isinstance(exc, AtugvError):
            return cls(exc.kind if exc.kind in ERROR_KINDS else "failed", one_line(str(exc)))
        return cls("failed", one_line(f"{type(exc).__name__}: {exc}"))

    def to_exception(self) -> AtugvError:
        """The typed exception of this reply (client side): BadInput, Infeasible or SolverFailure."""
        from planner.errors import Busy, Infeasible, SolverFailure

        cls = {"bad_request": BadInput, "infeasible": Infeasible, "busy": Busy}.get(self.kind, SolverFailure)
        return cls(self.message)


@dataclass(frozen=True)
class PlanQuery:
    """Query payload of ``keys.PLANNER_PLAN``: a request table (the request-file schema) plus
    the optional service keys ``method`` ("ocp" default, "ipopt" or "linear"), ``rate_hz`` (> 0,
    default 50 Hz), ``client`` (an id for the per-client share of the queue; the client
    helpers send their session's zid) and ``timeout_s`` (the querier's timeout: a query still
    queued when it has passed is dropped unsolved). The request table itself is validated by
    the planner."""

    request: Mapping[str, Any]
    method: str = "ocp"
    rate_hz: float = 50.0
    client: str = ""
    timeout_s: float | None = None

    SERVICE_KEYS: ClassVar[tuple[str, ...]] = ("method", "rate_hz", "client", "timeout_s")

    def __post_init__(self) -> None:
        if not isinstance(self.request, Mapping):
            raise WireError("request", f"expected an object, got {type(self.request).__name__}")
        object.__setattr__(self, "method", _choice(self.method, "method", PLAN_METHODS))
        rate = wire_number(self.rate_hz, "rate_hz")
        if rate <= 0:
            raise WireError("rate_hz", f"must be > 0, got {rate}")
        object.__setattr__(self, "rate_hz", rate)
        client = _str(self.client, "client", nonempty=False)
        if len(client) > 64:
            raise WireError("client", f"at most 64 characters, got {len(client)}")
        if self.timeout_s is not None:
            t = wire_number(self.timeout_s, "timeout_s")
            if t <= 0:
                raise WireError("timeout_s", f"must be > 0 s, got {t}")
            object.__setattr__(self, "timeout_s", t)

    def to_dict(self) -> dict[str, Any]:
        out = {**dict(self.request), "method": self.method, "rate_hz": self.rate_hz}
        if self.client:
            out["client"] = self.client
        if self.timeout_s is not None:
            out["timeout_s"] = self.timeout_s
        return out

    def to_bytes(self) -> bytes:
        return dumps(self.to_dict())

    def archived(self) -> dict[str, Any]:
        """What the archive keeps of the query: the request, ``method`` and ``rate_hz``."""
        return {**dict(self.request), "method": self.method, "rate_hz": self.rate_hz}

    @classmethod
    def from_dict(cls, table: Any) -> "PlanQuery":
        if not isinstance(table, Mapping):
            raise WireError("request", f"expected an object, got {type(table).__name__}")
        request = {k: v for k, v in table.items() if k not in cls.SERVICE_KEYS}
        return cls(request, table.get("method", "ocp"), table.get("rate_hz", 50.0), table.get("client", ""), table.get("timeout_s"))

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview | str) -> "PlanQuery":
        return cls.from_dict(loads(payload, "request"))


def decode_plan_reply(payload: bytes | bytearray | memoryview | str) -> "dict[str, Any] | ErrorReply":
    """A planner-service reply: the plan document (a dict with ``schema``), or an ``ErrorReply``."""
    data = loads(payload, "reply")
    if isinstance(data, Mapping) and "error" in data:
        return ErrorReply.from_dict(data)
    if not isinstance(data, dict) or "schema" not in data:
        raise WireError("reply", "neither a plan document (no 'schema') nor an error reply")
    return data


__all__ = [
    "WireError", "CellSetpoint", "ElbowSetpoints", "Arm", "Abort", "ErrorReply", "PlanQuery",
    "decode_plan_reply", "ERROR_KINDS", "PLAN_METHODS", "loads", "dumps",
]
