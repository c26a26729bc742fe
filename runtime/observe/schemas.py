"""The JSON Schema of each Zenoh topic in a run log, generated from the message models.

Every ``atugv/**`` key with a typed message has that message's schema (``runtime.wire``, the
corridor update of ``runtime.streaming.world``), as ``docs/schemas/`` has them: one source, the
models. The replan records have their own model here. Any other key is ``atugv.Json``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Literal

import msgspec

from planner.typed import json_schema
from runtime import keys, wire
from runtime.streaming.world import CorridorUpdate


class ReplanRecord(msgspec.Struct, frozen=True):
    """What a streamer publishes on ``keys.REPLAN_EVENTS`` per replan attempt (UNIX s, s)."""

    t: float
    reason: str
    replaces: str
    k_switch: int
    outcome: Literal["switched", "late", "failed", "pending"]
    plan_id: str | None
    latency_s: float | None
    message: str


# (key prefix, model); the first matching prefix wins
MODELS: tuple[tuple[str, Any], ...] = (
    ("atugv/mocap/cell/", wire.MocapPose),
    ("atugv/setpoint/cell/", wire.CellSetpoint),
    (keys.ELBOW_SETPOINTS, wire.ElbowSetpoints),
    ("atugv/sim/cmd/", wire.SimCommand),
    ("atugv/state/agent/", wire.AgentState),
    (keys.ELBOW_STATE, wire.ElbowState),
    (keys.GATEWAY_STATUS, wire.GatewayStatus),
    (keys.CONTROL_ARM, wire.Arm),
    (keys.CONTROL_ABORT, wire.Abort),
    (keys.REPLAN_EVENTS, ReplanRecord),
    (keys.PLAN_CORRIDOR, CorridorUpdate),
)


@lru_cache(maxsize=None)
def _schema(model: Any) -> dict[str, Any]:
    return {"title": model.__name__, **json_schema(model)}


def schema_for(topic: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON Schema) of a topic's messages."""
    for prefix, model in MODELS:
        if topic.startswith(prefix):
            return f"atugv.{model.__name__}", _schema(model)
    return "atugv.Json", {"title": "Json", "type": "object"}


__all__ = ["MODELS", "ReplanRecord", "schema_for"]
