"""The plan file format ``atugv.plan/1`` (docs/formats.md): building and writing (reading:
``planner.documents.plan_document``)."""

from __future__ import annotations

import gc
import hashlib
import json
from contextlib import contextmanager
from itertools import chain
from pathlib import Path
from typing import Any, Iterator, Mapping

import msgspec
import numpy as np

from planner.atomic import write_bytes_atomic
from planner.documents.plan_document import SCHEMA, PlanDocument, PlanStatus
from planner.model.trajectory import Samples
from planner.request.parse import PlanRequest, start_velocity_table
from planner.typed import encode_json, encode_msgpack


def samples_to_dict(samples: Samples, request: PlanRequest, rate_hz: float, *, arrays: bool = False) -> dict[str, Any]:
    """The ``samples`` table of a plan: lists of numbers, or (``arrays``) numpy arrays of the
    same shapes, which the verifier and the JSON writer take as they are (no list per row)."""
    vehicle = request.vehicle
    out = {
        "rate_hz": rate_hz,
        "t": samples.t,
        "q": samples.q,
        "cells": {str(c.id): samples.positions[:, k] for k, c in enumerate(vehicle.cells)},
        "cell_velocity": {str(c.id): samples.velocities[:, k] for k, c in enumerate(vehicle.cells)},
        "cell_acceleration": {str(c.id): samples.accelerations[:, k] for k, c in enumerate(vehicle.cells)},
        "elbows": {l.name: samples.elbows[:, k] for k, l in enumerate(vehicle.links)},
        "elbow_rates": {l.name: samples.elbow_rates[:, k] for k, l in enumerate(vehicle.links)},
    }
    return out if arrays else samples_as_lists(out)


def samples_as_lists(table: Mapping[str, Any]) -> dict[str, Any]:
    """A ``samples`` table with its numpy arrays as lists of numbers. The garbage collector is
    paused meanwhile: a 124-cell plan makes millions of small lists, each of which would
    otherwise count towards a collection of everything alive (4x the time)."""
    def plain(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, Mapping):
            return {k: plain(x) for k, x in v.items()}
        return v

    with paused_gc():
        return {k: plain(v) for k, v in table.items()}


@contextmanager
def paused_gc() -> Iterator[None]:
    """No cyclic garbage collection inside (reference counting still frees everything), and
    what was made meanwhile joins the oldest generation at the end: the next young collections
    do not traverse a plan's hundreds of thousands of small lists (about 4 ms on the door, a
    tenth of a warm plan), which reference counting frees when the plan is dropped. Not done
    while someone else holds objects frozen (``gc.freeze``): ``gc.unfreeze`` would release them."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if gc.get_freeze_count() == 0:
            gc.freeze()  # every tracked object to the permanent generation, and back to the
            gc.unfreeze()  # oldest one (two list splices, no traversal)
        if was:
            gc.enable()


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
    arrays: bool = False,
) -> dict[str, Any]:
    """The plan document; its ``id`` is a hash of the request and the samples. ``arrays``:
    the samples as numpy arrays (``samples_to_dict``)."""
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
        "samples": samples_to_dict(samples, request, rate_hz, arrays=arrays),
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
        request, q, t = doc.request, doc.samples.coordinates(), doc.samples.times()
    else:
        request, q, t = doc["request"], doc["samples"]["q"], doc["samples"]["t"]
    h = hashlib.sha256()
    h.update(json.dumps(request, sort_keys=True).encode())
    h.update(np.ascontiguousarray(q, dtype=float).tobytes())
    h.update(np.ascontiguousarray(t, dtype=float).tobytes())
    return h.hexdigest()[:16]


def plan_bytes(doc: PlanDocument | Mapping[str, Any]) -> bytes:
    """The plan as compact UTF-8 JSON (msgspec: 3 ms for the door's 1.7 MB where ``json.dumps``
    took 55 ms). Floats are written in their shortest form that reads back to the same double,
    so a plan read back has the same samples and the same id; numpy arrays in the samples are
    written as lists."""
    return encode_json(doc)


BINARY_SUFFIX = ".msgpack"
_OPTIONAL = ("verification", "map", "start_velocity")  # PlanDocument's fields that default to None
_WIDTHS = (("cells", 2), ("cell_velocity", 2), ("cell_acceleration", 2), ("elbows", 0), ("elbow_rates", 0))


def _f8(x: Any, width: int) -> bytes:
    """Little-endian float64 bytes (C order) of an array or of a list of numbers / rows."""
    if not isinstance(x, np.ndarray):
        x = np.fromiter(chain.from_iterable(x), dtype=float, count=len(x) * width) if width and len(x) else np.asarray(x, dtype=float)
    return np.ascontiguousarray(x, dtype="<f8").tobytes()


def plan_binary_bytes(doc: PlanDocument | Mapping[str, Any]) -> bytes:
    """The binary sibling of the plan (docs/formats.md): the same document as MessagePack, its
    sample tables as float64 bytes (8 bytes a number where JSON takes ~21; no float is printed
    or parsed). Read back by ``read_plan`` and ``atugv verify``."""
    if isinstance(doc, PlanDocument):  # as the JSON encoder writes it: optional tables left out when absent
        table = {k: v for k, v in msgspec.structs.asdict(doc).items() if not (v is None and k in _OPTIONAL)}
        source: Mapping[str, Any] = {name: getattr(doc.samples, name) for name in doc.samples.__struct_fields__}
    else:
        table = dict(doc)
        source = doc["samples"]

    def get(name: str) -> Any:
        return source[name]

    samples: dict[str, Any] = {"rate_hz": float(get("rate_hz")), "t": _f8(get("t"), 0), "q": _f8(get("q"), 6)}
    for name, width in _WIDTHS:
        samples[name] = {k: _f8(v, width) for k, v in get(name).items()}
    table["samples"] = samples
    return encode_msgpack(table)


def write_plan(path: str | Path, doc: PlanDocument | Mapping[str, Any]) -> Path:
    """Write a plan atomically (temporary file, then rename): JSON, or the binary sibling when
    ``path`` ends in ``.msgpack``."""
    binary = Path(path).suffix == BINARY_SUFFIX
    return write_bytes_atomic(path, plan_binary_bytes(doc) if binary else plan_bytes(doc))


__all__ = ["BINARY_SUFFIX", "SCHEMA", "PlanStatus", "build_plan", "plan_binary_bytes", "plan_bytes", "plan_id", "samples_as_lists", "samples_to_dict", "write_plan"]
