"""The verifier's own reader of plan files: JSON straight into the arrays the checks use.

A plan file is decoded once with msgspec into a document whose sampled ``t``, ``q`` and cell
positions are float arrays (no Python list per row survives) and whose derived tables
(``cell_velocity``, ``cell_acceleration``, ``elbows``, ``elbow_rates``) are kept as lists of
undecoded rows: the verdict uses only their keys and lengths, so their numbers are never parsed.
Anything that does not fit this fast shape (a missing key, a string among the numbers, a row of
the wrong length, ``NaN``) is read again by the general path (``json.loads``) and verified as
before, so a broken file gets the same report, with the same reason, either way.

This reader is the verifier's, not ``planner.documents.plan_document``'s: the checker must not trust the
planner's reading of a plan (docs/verification.md).
"""

from __future__ import annotations

import json
from itertools import chain
from typing import Any

import msgspec
import numpy as np

Row2 = tuple[float, float]
Row6 = tuple[float, float, float, float, float, float]
_UNSET: Any = msgspec.UNSET


class _Samples(msgspec.Struct):
    rate_hz: float
    t: list[float]
    q: list[Row6]
    cells: dict[str, list[Row2]]
    cell_velocity: dict[str, list[msgspec.Raw]] | msgspec.UnsetType = _UNSET
    cell_acceleration: dict[str, list[msgspec.Raw]] | msgspec.UnsetType = _UNSET
    elbows: dict[str, list[msgspec.Raw]] | msgspec.UnsetType = _UNSET
    elbow_rates: dict[str, list[msgspec.Raw]] | msgspec.UnsetType = _UNSET


class _Plan(msgspec.Struct):
    """The keys the verifier reads; the others are skipped unparsed."""

    schema: str
    samples: _Samples
    duration: float
    vehicle: dict[str, Any]
    limits: dict[str, Any]
    corridor: list[Any]
    start: dict[str, Any]
    goal: dict[str, Any]
    id: Any = _UNSET
    start_velocity: Any = _UNSET


_DECODER = msgspec.json.Decoder(_Plan)
_PLAN_KEYS = tuple(f for f in _Plan.__struct_fields__ if f != "samples")


class NotJson(ValueError):
    """The bytes are not JSON (the message says where)."""


def _rows(rows: list[Any], width: int) -> np.ndarray:
    """(T, width) float array of fixed-width tuples (3x faster than ``np.asarray``)."""
    flat = np.fromiter(chain.from_iterable(rows), dtype=float, count=len(rows) * width)
    return flat.reshape(len(rows), width)


def _fast(data: bytes) -> dict[str, Any] | None:
    """The document with its sample arrays as numpy, or None when it is not of the usual shape."""
    try:
        plan = _DECODER.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
        return None
    s = plan.samples
    samples: dict[str, Any] = {
        "rate_hz": s.rate_hz,
        "t": np.asarray(s.t, dtype=float),
        "q": _rows(s.q, 6),
        "cells": {k: _rows(v, 2) for k, v in s.cells.items()},
    }
    for key in ("cell_velocity", "cell_acceleration", "elbows", "elbow_rates"):
        table = getattr(s, key)
        if table is not _UNSET:
            samples[key] = table  # lists of raw rows: keys and lengths are what is checked
    doc = {k: v for k in _PLAN_KEYS if (v := getattr(plan, k)) is not _UNSET}
    doc["samples"] = samples
    return doc


def load_plan_bytes(data: bytes) -> Any:
    """The JSON document in ``data`` for ``verify_document``: the fast shape when it fits,
    else ``json.loads`` of it (any JSON value). ``NotJson`` when it is not JSON."""
    doc = _fast(data)
    if doc is not None:
        return doc
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NotJson(f"not JSON: {exc}") from None
    except RecursionError:
        raise NotJson("not JSON: nested too deeply") from None
