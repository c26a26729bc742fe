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


class _BinarySamples(msgspec.Struct):
    """The binary sibling's samples: float64 bytes (little-endian, C order) per table; the
    derived tables undecoded (their keys and lengths are what is checked)."""

    rate_hz: float
    t: bytes
    q: bytes
    cells: dict[str, bytes]
    cell_velocity: dict[str, msgspec.Raw] | msgspec.UnsetType = _UNSET
    cell_acceleration: dict[str, msgspec.Raw] | msgspec.UnsetType = _UNSET
    elbows: dict[str, msgspec.Raw] | msgspec.UnsetType = _UNSET
    elbow_rates: dict[str, msgspec.Raw] | msgspec.UnsetType = _UNSET


class _BinaryPlan(_Plan):
    samples: _BinarySamples  # type: ignore[assignment]


_DECODER = msgspec.json.Decoder(_Plan)
_BINARY_DECODER = msgspec.msgpack.Decoder(_BinaryPlan)
_WIDTHS = {"cells": 2, "cell_velocity": 2, "cell_acceleration": 2, "elbows": 0, "elbow_rates": 0}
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


def _floats(data: bytes, width: int) -> np.ndarray | None:
    if len(data) % (8 * max(width, 1)):
        return None
    a = np.frombuffer(data, dtype="<f8")
    return a.reshape(-1, width) if width else a


class _NotBin(Exception):
    """A derived table's value is not a MessagePack bin."""


def _unread_rows(raw: msgspec.Raw, width: int) -> Any:
    """A derived table's bin, its numbers not read: an array of its shape filled with NaN
    (read-only, no memory per row), or its bytes when the length is not whole rows (as
    ``_floats``; the ``shapes`` check names it)."""
    view = memoryview(raw)
    tag = view[0]
    size_bytes = {0xC4: 1, 0xC5: 2, 0xC6: 4}.get(tag)
    if size_bytes is None:
        raise _NotBin
    n = int.from_bytes(view[1:1 + size_bytes], "big")
    row = 8 * max(width, 1)
    if n % row:
        return bytes(view[1 + size_bytes:])
    return np.broadcast_to(np.nan, (n // row, width) if width else (n // row,))


def _generic(data: Any) -> Any:
    try:
        return msgspec.msgpack.decode(data)  # any MessagePack value: the checks say what is wrong
    except (msgspec.DecodeError, RecursionError) as exc:
        raise NotJson(f"not JSON, nor a binary plan: {exc}") from None


def _binary(data: Any) -> Any:
    """The binary sibling (MessagePack, float64 tables) as the document the checks take; a
    table of the wrong byte length stays bytes (the ``shapes`` check names it)."""
    try:
        plan = _BINARY_DECODER.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
        return _generic(data)
    s = plan.samples

    def arr(b: bytes, width: int) -> Any:
        a = _floats(b, width)
        return b if a is None else a

    samples: dict[str, Any] = {"rate_hz": s.rate_hz, "t": arr(s.t, 0), "q": arr(s.q, 6), "cells": {k: arr(v, 2) for k, v in s.cells.items()}}
    try:
        for key, width in _WIDTHS.items():
            table = getattr(s, key)
            if table is not _UNSET and key != "cells":
                samples[key] = {k: _unread_rows(v, width) for k, v in table.items()}
    except _NotBin:
        return _generic(data)  # as a table of another type always was
    doc = {k: v for k in _PLAN_KEYS if (v := getattr(plan, k)) is not _UNSET}
    doc["samples"] = samples
    return doc


def load_plan_bytes(data: Any) -> Any:
    """The document in ``data`` for ``verify_document``: JSON in the fast shape when it fits,
    else ``json.loads`` of it (any JSON value); the binary sibling (a MessagePack map, first
    byte 0x80-0x8f, 0xde or 0xdf) read by ``_binary``. ``NotJson`` when it is neither. ``data``:
    bytes or any buffer (a memory-mapped file)."""
    if data[:1] and (0x80 <= data[0] <= 0x8F or data[0] in (0xDE, 0xDF)):
        return _binary(data)
    doc = _fast(data)
    if doc is not None:
        return doc
    try:
        return json.loads(data if isinstance(data, (bytes, bytearray)) else bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NotJson(f"not JSON: {exc}") from None
    except RecursionError:
        raise NotJson("not JSON: nested too deeply") from None
