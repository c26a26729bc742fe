"""The plan file format ``atugv.plan/1`` (docs/formats.md): building, writing, reading."""

from __future__ import annotations

import hashlib
import json
from enum import Enum
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.atomic import write_json_atomic
from planner.errors import BadInput
from planner.request import PlanRequest
from planner.trajectory import Samples

SCHEMA = "atugv.plan/1"


class PlanStatus(str, Enum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


def samples_to_dict(samples: Samples, request: PlanRequest, rate_hz: float) -> dict[str, Any]:
    vehicle = request.vehicle
    return {
        "rate_hz": rate_hz,
        "t": samples.t.tolist(),
        "q": samples.q.tolist(),
        "cells": {str(c.id): samples.positions[:, k].tolist() for k, c in enumerate(vehicle.cells)},
        "cell_velocity": {str(c.id): samples.velocities[:, k].tolist() for k, c in enumerate(vehicle.cells)},
        "cell_acceleration": {str(c.id): samples.accelerations[:, k].tolist() for k, c in enumerate(vehicle.cells)},
        "elbows": {l.name: samples.elbows[:, k].tolist() for k, l in enumerate(vehicle.links)},
        "elbow_rates": {l.name: samples.elbow_rates[:, k].tolist() for k, l in enumerate(vehicle.links)},
    }


def build_plan(
    request: PlanRequest,
    samples: Samples,
    *,
    status: PlanStatus,
    method: str,
    rate_hz: float,
    solver: Mapping[str, Any],
    phases: list[dict[str, Any]] | None = None,
    active_constraints: list[str] | None = None,
    message: str = "",
) -> dict[str, Any]:
    """The plan document; its ``id`` is a hash of the request and the samples."""
    duration = float(samples.t[-1])
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "id": "",
        "status": status.value,
        "message": message,
        "method": method,
        "objective": request.objective.value,
        "duration": duration,
        "vehicle": request.vehicle.to_dict(),
        "limits": {**request.limits.to_dict(), "lambda_min": request.vehicle.lambda_min},
        "corridor": [r.to_dict() for r in request.corridor],
        "start": request.start.to_dict(),
        "goal": request.goal.to_dict(),
        "request": request.to_dict(),
        "solver": dict(solver),
        "phases": phases or [],
        "active_constraints": active_constraints or [],
        "samples": samples_to_dict(samples, request, rate_hz),
    }
    doc["id"] = plan_id(doc)
    return doc


def plan_id(doc: Mapping[str, Any]) -> str:
    """16 hex digits of SHA-256 over the request and the sampled coordinates."""
    h = hashlib.sha256()
    h.update(json.dumps(doc["request"], sort_keys=True).encode())
    h.update(np.asarray(doc["samples"]["q"], dtype=float).tobytes())
    h.update(np.asarray(doc["samples"]["t"], dtype=float).tobytes())
    return h.hexdigest()[:16]


def write_plan(path: str | Path, doc: Mapping[str, Any]) -> Path:
    """Write a plan atomically (temporary file, then rename)."""
    return write_json_atomic(path, doc)


def read_plan(path: str | Path) -> dict[str, Any]:
    """Read a plan file; anything that is not a readable plan is a ``BadInput`` naming why."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInput(f"{path}: not a JSON plan: {exc}") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise BadInput(f"{path}: schema: expected '{SCHEMA}'")
    return data
