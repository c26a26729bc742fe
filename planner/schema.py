"""Small helpers for reading validated values out of TOML/JSON tables.

Every error is a one-line ``BadInput`` that names the field (``where.key``).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping

from planner.errors import BadInput


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Reject unknown keys, listing the allowed ones."""
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            raise BadInput(f"{where}: unknown key {str(key)!r} (allowed: {', '.join(allowed)})")


def require_table(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise BadInput(f"{where}: expected a table, got {type(value).__name__}")
    return value


def get_float(
    table: Mapping[str, Any],
    key: str,
    where: str,
    *,
    default: float | None = None,
    minimum: float | None = None,
    maximum: float | None = None,
    positive: bool = False,
) -> float:
    """A finite real number from ``table[key]``; ``default`` when absent (None: required)."""
    if key not in table:
        if default is None:
            raise BadInput(f"{where}.{key}: required")
        return float(default)
    return as_float(table[key], f"{where}.{key}", minimum=minimum, maximum=maximum, positive=positive)


def as_float(
    value: Any,
    where: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    positive: bool = False,
) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BadInput(f"{where}: expected a number, got {type(value).__name__}")
    x = float(value)
    if not math.isfinite(x):
        raise BadInput(f"{where}: must be finite, got {x}")
    if positive and x <= 0:
        raise BadInput(f"{where}: must be > 0, got {x}")
    if minimum is not None and x < minimum:
        raise BadInput(f"{where}: must be >= {minimum}, got {x}")
    if maximum is not None and x > maximum:
        raise BadInput(f"{where}: must be <= {maximum}, got {x}")
    return x


def as_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInput(f"{where}: expected an integer, got {type(value).__name__}")
    return int(value)


def as_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise BadInput(f"{where}: expected true or false, got {type(value).__name__}")
    return value


def as_point(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise BadInput(f"{where}: expected [x, y]")
    return (as_float(value[0], f"{where}[0]"), as_float(value[1], f"{where}[1]"))


def as_list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise BadInput(f"{where}: expected a list, got {type(value).__name__}")
    return list(value)


def load_table_file(path: Path) -> dict[str, Any]:
    """Read a TOML or JSON file into a dict; any read or parse error is a ``BadInput``."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path}: cannot read: {exc}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise BadInput(f"{path}: malformed {path.suffix.lstrip('.') or 'toml'}: {exc}") from None
    except RecursionError:
        raise BadInput(f"{path}: nested too deeply to parse") from None
    if not isinstance(data, dict):
        raise BadInput(f"{path}: expected a table at top level")
    return data
