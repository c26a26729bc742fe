"""Atomic file writes: a temporary file in the same folder, fsync, then rename."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from planner.errors import BadInput


def check_writable(path: str | Path) -> Path:
    """``path`` can be written as a regular file: it is one or does not exist (never a
    directory, a device or a pipe), and its folder exists or can be made and is writable.
    ``BadInput`` naming the path otherwise; nothing is created."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise BadInput(f"{path}: exists and is not a regular file (a directory or a device); give a file path")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise BadInput(f"{path}: cannot write into {folder} (not a folder)")
    try:  # a real probe: permission bits say nothing for root, nor about read-only mounts
        fd, probe = tempfile.mkstemp(prefix=".atugv-probe.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise BadInput(f"{path}: cannot write into {folder}: {exc.strerror or exc}") from None
    return path


def write_bytes_atomic(path: str | Path, data: bytes, mode: int = 0o644) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one, with
    permissions ``mode`` from the start (0o600 for a secret). ``BadInput`` naming the path when
    it cannot be written (a folder or device in the way, a read-only or full disk); the
    temporary file is removed then."""
    path = check_writable(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return _write(path, data, mode)
    except OSError as exc:
        raise BadInput(f"{path}: cannot write: {exc.strerror or exc}") from None


def _write(path: Path, data: bytes, mode: int) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, mode)  # mkstemp makes 0600; a plan or a plot is meant to be shared (0o644)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_bytes_atomic(path, json.dumps(obj, indent=None, separators=(",", ":")).encode("utf-8"))
