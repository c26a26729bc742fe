"""The plan file format ``atugv.plan/1`` (docs/formats.md): building and writing (reading:
``planner.plan_document``)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.atomic import write_json_atomic
from planner.plan_document import SCHEMA, PlanDocument, PlanStatus
from planner.request import PlanRequest, start_velocity_table
from planner.trajectory import Samples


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
    if request.start_rate is not None:
        doc["start_velocity"] = start_velocity_table(request.start_rate)  # a moving start (replanning)
    if request.map_info is not None:
        doc["map"] = dict(request.map_info)  # where the corridor came from (the request holds the corridor itself)
    doc["id"] = plan_id(doc)
    return doc


def plan_id(doc: PlanDocument | Mapping[str, Any]) -> str:
    """16 hex digits of SHA-256 over the request and the sampled coordinates."""
    if isinstance(doc, PlanDocument):
        doc = doc.to_dict()
    h = hashlib.sha256()
    h.update(json.dumps(doc["request"], sort_keys=True).encode())
    h.update(np.asarray(doc["samples"]["q"], dtype=float).tobytes())
    h.update(np.asarray(doc["samples"]["t"], dtype=float).tobytes())
    return h.hexdigest()[:16]


def write_plan(path: str | Path, doc: PlanDocument | Mapping[str, Any]) -> Path:
    """Write a plan atomically (temporary file, then rename)."""
    return write_json_atomic(path, doc.to_dict() if isinstance(doc, PlanDocument) else doc)


__all__ = ["SCHEMA", "PlanStatus", "build_plan", "plan_id", "samples_to_dict", "write_plan"]
