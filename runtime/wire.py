"""Runtime wire messages: typed models (msgspec ``Struct``) with strict JSON encoding and decoding.

``from_bytes``/``from_dict`` reject unknown or missing keys, wrong types and out-of-range or
non-finite numbers with a ``WireError`` naming the field (``CellSetpoint.p[1]``); building a
message checks that its numbers are finite (types are the code's own business, checked by mypy).
Their JSON Schemas are generated into docs/schemas/ (scripts/gen_schemas.py). Units: m, m/s, m/s^2, rad, UNIX s.
Payload shapes are those of ``runtime.keys``; ``docs/runtime.md`` documents them.

API (stable, shared with the agent/simulator/demo):
``msg.to_bytes()``, ``Cls.from_bytes(payload)``, ``Cls.from_dict(table)``, ``msg.to_dict()``;
``ErrorReply.from_exception(exc)``, ``ErrorReply.to_exception()``; ``decode_plan_reply(payload) -> dict | ErrorReply``;
``PlanQuery`` for the planner service's query payload.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, ClassVar, Literal, Mapping, get_args

import msgspec
from msgspec import Meta

from planner.errors import AtugvError, BadInput, one_line
from planner.formats.tables import PoseTable
from planner.typed import TypedInputError, convert, decode_json, encode_json

ErrorKind = Literal["bad_request", "infeasible", "failed", "busy"]
ERROR_KINDS: tuple[str, ...] = get_args(ErrorKind)
PlanMethod = Literal["ocp", "ipopt", "linear"]
PLAN_METHODS: tuple[str, ...] = get_args(PlanMethod)


class WireError(TypedInputError):
    """A payload that is not a valid message; ``field`` names the offending field."""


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


def _str(value: Any, where: str, *, nonempty: bool = True) -> str:
    if not isinstance(value, str):
        raise WireError(where, f"expected a string, got {type(value).__name__}")
    if nonempty and not value:
        raise WireError(where, "must not be empty")
    return value


def _choice(value: Any, where: str, allowed: tuple[str, ...]) -> str:
    _str(value, where)
    if value not in allowed:
        raise WireError(where, f"'{value}' is not one of: {', '.join(allowed)}")
    return value


# ---------------------------------------------------------------------------------------------
# Messages.


PlanId = Annotated[str, Meta(min_length=1, max_length=128)]
Seq = Annotated[int, Meta(ge=0)]
LinkName = Annotated[str, Meta(pattern=r"^[1-9][0-9]*-[1-9][0-9]*$")]


def _finite(value: float, field_name: str) -> None:
    # JSON cannot carry NaN/Infinity, but a dict or a constructor can
    if not math.isfinite(value):
        raise WireError(field_name, f"must be finite, got {value}")


class _Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Common encode/decode of the typed messages (msgspec): ``from_bytes``/``from_dict`` raise
    a ``WireError`` naming the field; ``to_bytes`` is compact JSON.

    Commands (setpoints, arm, abort) refuse unknown keys: a receiver never acts on what it does
    not understand. States that are watched for a reason to stop (``AgentState``,
    ``GatewayStatus``, ``ElbowState``) ignore unknown keys, so that a newer producer adding a
    field cannot silence a fault."""

    _NAME: ClassVar[str]

    def to_dict(self) -> dict[str, Any]:
        return msgspec.json.decode(self.to_bytes())

    def to_bytes(self) -> bytes:
        return encode_json(self)

    @classmethod
    def from_dict(cls, table: Any):
        return convert(table, cls, cls._NAME, error=WireError)

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview | str):
        return decode_json(payload, cls, cls._NAME, error=WireError)


class CellSetpoint(_Message, frozen=True, forbid_unknown_fields=True):
    """Setpoint of one powered cell at ``t_exec`` (UNIX s): position ``p`` (m), velocity ``v``
    (m/s), acceleration ``a`` (m/s^2), world frame. ``seq`` counts samples of one plan from 0;
    ``last`` marks its final sample."""

    plan_id: PlanId
    seq: Seq
    t_exec: float
    p: tuple[float, float]
    v: tuple[float, float]
    a: tuple[float, float]
    last: bool = False  # the plan's final sample: hold it, then report done

    _NAME: ClassVar[str] = "CellSetpoint"

    def __post_init__(self) -> None:
        _finite(self.t_exec, "CellSetpoint.t_exec")
        for key in ("p", "v", "a"):
            for k, x in enumerate(getattr(self, key)):
                _finite(x, f"CellSetpoint.{key}[{k}]")


class ElbowSetpoints(_Message, frozen=True, forbid_unknown_fields=True):
    """Elbow angles (rad) of the motorized links ("i-j") at ``t_exec`` (UNIX s)."""

    plan_id: PlanId
    seq: Seq
    t_exec: float
    angles: dict[LinkName, float] = msgspec.field(default_factory=dict)
    last: bool = False  # the plan's final sample

    _NAME: ClassVar[str] = "ElbowSetpoints"

    def __post_init__(self) -> None:
        _finite(self.t_exec, "ElbowSetpoints.t_exec")
        for name, x in self.angles.items():
            _finite(x, f"ElbowSetpoints.angles.{one_line(str(name))}")

    def __hash__(self) -> int:
        return hash((self.plan_id, self.seq, self.t_exec, tuple(sorted(self.angles.items())), self.last))


class Arm(_Message, frozen=True, forbid_unknown_fields=True):
    """Arm every agent for ``plan_id``, whose sample 0 executes at ``t_start`` (UNIX s).
    Agents follow only the most recently armed plan id (a newer arm preempts). With
    ``replaces`` (a replan while moving), an agent or gateway that follows that plan switches
    without a stop: it keeps the replaced plan's setpoints due before ``t_start``; such a
    switch is accepted only when ``armed_by`` (the Zenoh session id of the streamer that
    published it) is the session that armed the replaced plan. ``t`` is when it was issued (UNIX
    s, 0: unknown): the streamer repeats the same ``Arm`` until every party has confirmed it, and
    a repeat, or an ``Arm`` issued before the one a party follows or before the abort it obeys,
    changes nothing (``runtime.arming``)."""

    plan_id: PlanId
    t_start: float
    replaces: PlanId | None = None
    armed_by: Annotated[str, Meta(max_length=64)] = ""
    t: float = 0.0

    _NAME: ClassVar[str] = "Arm"

    def __post_init__(self) -> None:
        _finite(self.t_start, "Arm.t_start")
        _finite(self.t, "Arm.t")


class Abort(_Message, frozen=True, forbid_unknown_fields=True):
    """Stop every agent now (whatever plan is armed); ``reason`` is free text (may be empty or
    missing: an abort is obeyed however sloppy). ``abort_id`` names this abort: every agent
    and the gateway echo it in their state while it holds (their confirmation, what
    ``runtime.abort.send_abort`` waits for); ``t`` is when it was issued (UNIX s, 0: unknown).
    An abort holds (is latched) until the next ``Arm``."""

    reason: Annotated[str, Meta(max_length=1000)] = ""
    abort_id: Annotated[str, Meta(max_length=64)] = ""
    t: float = 0.0

    def __post_init__(self) -> None:
        _finite(self.t, "Abort.t")

    _NAME: ClassVar[str] = "Abort"


class Mode(str, Enum):
    """``mode`` of ``AgentState``."""

    IDLE = "idle"  # no plan armed
    ARMED = "armed"  # plan armed, no setpoint applied yet
    TRACKING = "tracking"
    DEADMAN = "deadman"  # setpoints or poses stopped for deadman_s (a fault)
    ABORTED = "aborted"
    DONE = "done"  # the plan's last setpoint held for deadman_s: completed, at rest


class AgentState(_Message, frozen=True, forbid_unknown_fields=False):
    """What an agent publishes on ``keys.agent_state_key``: UNIX time (s), mode, armed plan id,
    seq of the applied setpoint (-1 none), commanded world velocity (m/s), tracking error (m,
    null when unknown), setpoints dropped as late, setpoints ignored (other plan / idle),
    setpoints refused as implausible, payloads that did not decode; its latest pose and how old
    it is, and its limits."""

    t: float
    cell: Annotated[int, Meta(ge=1)]
    mode: Mode
    plan_id: str | None
    seq: Annotated[int, Meta(ge=-1)]
    v: tuple[float, float]
    error: float | None
    dropped: Annotated[int, Meta(ge=0)]
    ignored: Annotated[int, Meta(ge=0)]
    refused: Annotated[int, Meta(ge=0)] = 0
    bad: Annotated[int, Meta(ge=0)] = 0
    pose: tuple[float, float] | None = None  # the latest measured position (m), what pre-flight compares
    pose_age_s: float | None = None  # since it arrived (s); None: no pose yet
    v_max: float | None = None  # the agent's own limits (m/s, m/s^2): a plan may not exceed them
    a_max: float | None = None
    abort_reason: str | None = None  # in mode aborted: the reason of the Abort it obeyed
    abort_id: str | None = None  # in mode aborted: the id of the latest Abort it obeyed (its confirmation)
    arm_t: float | None = None  # Arm.t of the last Arm it took (its confirmation of that Arm); None: none yet

    _NAME: ClassVar[str] = "AgentState"

    def __post_init__(self) -> None:
        _finite(self.t, "AgentState.t")
        _finite(self.v[0], "AgentState.v[0]")
        _finite(self.v[1], "AgentState.v[1]")
        if self.error is not None and not math.isfinite(self.error):
            msgspec.structs.force_setattr(self, "error", None)  # unknown is null on the wire


class MocapPose(_Message, frozen=True, forbid_unknown_fields=True):
    """A motion-capture pose of one cell (the simulator's ``keys.mocap_pose_key``): UNIX time
    ``t`` (s), position ``p`` (m, world), heading ``yaw`` (rad)."""

    t: float
    p: tuple[float, float]
    yaw: float

    _NAME: ClassVar[str] = "MocapPose"

    def __post_init__(self) -> None:
        for name, x in (("t", self.t), ("p[0]", self.p[0]), ("p[1]", self.p[1]), ("yaw", self.yaw)):
            _finite(x, f"MocapPose.{name}")


class SimReset(_Message, frozen=True, forbid_unknown_fields=True):
    """Query payload of ``keys.SIM_RESET``: put the simulated vehicle at rest at ``pose`` (the six
    coordinates, each optional as in a request's start: the reference shape at the origin)."""

    pose: PoseTable = msgspec.field(default_factory=PoseTable)

    _NAME: ClassVar[str] = "SimReset"


class SimResetReply(_Message, frozen=True, forbid_unknown_fields=True):
    """Reply of ``keys.SIM_RESET``: every cell's new position (m) by cell id, and where the
    elbow angles now come from (``"reset"``: the simulator's servos were set to the pose;
    ``"gateway"``: a servo gateway is alive and its measured angles place the unpowered cells)."""

    positions: dict[str, tuple[float, float]]
    elbows: Literal["reset", "gateway"]

    _NAME: ClassVar[str] = "SimResetReply"


class SimCommand(_Message, frozen=True, forbid_unknown_fields=True):
    """A velocity command to a simulated robot: UNIX time ``t`` (s), world velocity ``v`` (m/s)."""

    t: float
    v: tuple[float, float]

    _NAME: ClassVar[str] = "SimCommand"

    def __post_init__(self) -> None:
        for name, x in (("t", self.t), ("v[0]", self.v[0]), ("v[1]", self.v[1])):
            _finite(x, f"SimCommand.{name}")


class GatewayState(str, Enum):
    """``state`` of ``GatewayStatus``."""

    STARTING = "starting"  # opening ports, handshaking
    IDLE = "idle"  # nodes answer, no plan armed
    ARMED = "armed"  # plan armed, waiting for its first setpoint
    RUNNING = "running"  # forwarding setpoints
    DONE = "done"  # the plan's last setpoint applied and held: completed
    HOLD = "hold"  # setpoints stale or refused: holding the last target
    ESTOP = "estop"  # abort (or recovered fault): ESTOP latched on every node
    FAULT = "fault"  # a node does not answer: ESTOP on the others
    STOPPED = "stopped"  # gateway shut down


class GatewayCounters(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """Setpoints the gateway applied, dropped as late, ignored (other plan), refused."""

    applied: Annotated[int, Meta(ge=0)] = 0
    dropped_late: Annotated[int, Meta(ge=0)] = 0
    ignored: Annotated[int, Meta(ge=0)] = 0
    refused: Annotated[int, Meta(ge=0)] = 0


class GatewayStatus(_Message, frozen=True, forbid_unknown_fields=False):
    """The servo gateway's ``keys.GATEWAY_STATUS``: UNIX time (s), state, free-text message,
    the plan the state concerns (or null: what a streamer compares, never the message)."""

    t: float
    state: GatewayState
    message: str = ""
    plan_id: str | None = None
    counters: GatewayCounters = msgspec.field(default_factory=GatewayCounters)
    vehicle: str | None = None  # its servo map's vehicle
    links: tuple[str, ...] = ()  # the motorized links it drives ("i-j"), what pre-flight compares
    abort_id: str | None = None  # while an abort holds the ESTOP: the id of the latest one obeyed (its confirmation)
    arm_t: float | None = None  # Arm.t of the last Arm it took (its confirmation of that Arm); None: none yet
    abort_reason: str | None = None  # while an abort holds the ESTOP: its reason (as AgentState.abort_reason)

    _NAME: ClassVar[str] = "GatewayStatus"

    def __post_init__(self) -> None:
        _finite(self.t, "GatewayStatus.t")


class ElbowState(_Message, frozen=True, forbid_unknown_fields=False):
    """The servo gateway's ``keys.ELBOW_STATE``: UNIX time (s), measured elbow angles (rad) by
    link "i-j" (fresh readings only), ``ok`` (every node fresh, configured, without fault)."""

    t: float
    angles: dict[LinkName, float]
    ok: bool

    _NAME: ClassVar[str] = "ElbowState"

    def __post_init__(self) -> None:
        _finite(self.t, "ElbowState.t")
        for name, x in self.angles.items():
            _finite(x, f"ElbowState.angles.{one_line(str(name))}")


class AbortLatch(_Message, frozen=True, forbid_unknown_fields=True):
    """Reply of ``keys.abort_latch_key(who)``: the abort in force at that party (the latest it
    obeyed and not yet cleared by an ``Arm``), or null. A party that starts or opens a new
    link asks every other party, so an abort in force is learned by whoever joins late."""

    who: Annotated[str, Meta(max_length=64)]
    abort: Abort | None = None

    _NAME: ClassVar[str] = "AbortLatch"


class PlanStored(_Message, frozen=True, forbid_unknown_fields=True):
    """Reply of ``keys.PLANNER_STORE``: the plan a streamer handed in passed the service's own
    verification and is in its archive under ``plan_id`` (``atugv check <plan_id>`` finds it)."""

    plan_id: Annotated[str, Meta(max_length=64)]

    _NAME: ClassVar[str] = "PlanStored"


class _ErrorBody(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    kind: ErrorKind
    message: str


class _ErrorEnvelope(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What the planner service replies on an error (``ErrorReply``'s wire form)."""

    error: _ErrorBody


@dataclass(frozen=True)
class ErrorReply:
    """Error reply of the planner service; encoded as ``{"error": {"kind", "message"}}``.
    ``kind``: bad_request (BadInput), infeasible (Infeasible), failed (anything else), busy."""

    kind: str
    message: str

    _NAME: ClassVar[str] = "ErrorReply"

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", _choice(self.kind, "ErrorReply.error.kind", ERROR_KINDS))
        object.__setattr__(self, "message", _str(self.message, "ErrorReply.error.message", nonempty=False))

    def to_dict(self) -> dict[str, Any]:
        return {"error": {"kind": self.kind, "message": self.message}}

    def to_bytes(self) -> bytes:
        return dumps(self.to_dict())

    @classmethod
    def _of(cls, env: _ErrorEnvelope) -> "ErrorReply":
        return cls(env.error.kind, env.error.message)

    @classmethod
    def from_dict(cls, table: Any) -> "ErrorReply":
        return cls._of(convert(table, _ErrorEnvelope, cls._NAME, error=WireError))

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview | str) -> "ErrorReply":
        return cls._of(decode_json(payload, _ErrorEnvelope, cls._NAME, error=WireError))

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


class _PlanQueryKeys(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The service keys of a plan query (see ``PlanQuery``)."""

    method: PlanMethod = "ocp"
    rate_hz: Annotated[float, Meta(gt=0)] = 50.0
    client: Annotated[str, Meta(max_length=64)] = ""
    timeout_s: Annotated[float, Meta(gt=0)] | None = None

    def __post_init__(self) -> None:
        _finite(self.rate_hz, "rate_hz")
        if self.timeout_s is not None:
            _finite(self.timeout_s, "timeout_s")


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
        given = {"method": self.method, "rate_hz": self.rate_hz, "client": self.client}
        if self.timeout_s is not None:
            given["timeout_s"] = self.timeout_s
        keys_ = convert(given, _PlanQueryKeys, "PlanQuery", error=WireError)
        for name in self.SERVICE_KEYS:
            object.__setattr__(self, name, getattr(keys_, name))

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
    "WireError", "CellSetpoint", "ElbowSetpoints", "Arm", "Abort", "AbortLatch", "PlanStored", "ErrorReply", "PlanQuery", "Mode", "AgentState",
    "MocapPose", "SimCommand", "SimReset", "SimResetReply", "GatewayState", "GatewayCounters", "GatewayStatus", "ElbowState",
    "decode_plan_reply", "ERROR_KINDS", "PLAN_METHODS", "loads", "dumps",
]
