"""Reading TOML and JSON table files (what they must contain: ``planner.formats.tables``).

Every error is a one-line ``BadInput`` that names the file.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from planner.errors import BadInput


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
