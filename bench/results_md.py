"""Shared helper for bench/RESULTS.md: each benchmark owns one marked section.

``update_section(name, markdown)`` replaces the text between ``<!-- BEGIN name -->`` and
``<!-- END name -->`` (or appends a new marked section at the end), keeps everything else
byte for byte, and writes the file atomically. An advisory lock (a file in the temp folder,
named after the results path) serialises concurrent benchmarks so that two writers never lose
each other's section.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import tempfile
from pathlib import Path

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_DEFAULT = Path(__file__).resolve().parent / "RESULTS.md"


def quantile(xs: list[float], q: float) -> float:
    """The ``q`` quantile of ``xs`` (the sample at rank round(q (n - 1)) in sorted order); nan when empty."""
    if not xs:
        return float("nan")
    ordered = sorted(xs)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def ms(x: float) -> str:
    """Seconds as whole milliseconds, for a table."""
    return f"{x * 1e3:.0f} ms"


def load() -> str:
    """The load averages (1 / 5 / 15 min), for a section's machine line."""
    a, b, c = os.getloadavg()
    return f"{a:.2f} / {b:.2f} / {c:.2f}"


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"


def replace_section(text: str, name: str, markdown: str) -> str:
    """Return ``text`` with section ``name`` set to ``markdown`` (pure function)."""
    if not _NAME.match(name):
        raise ValueError(f"section name {name!r}: use letters, digits, '_', '.', '-' only")
    begin, end = _markers(name)
    if begin in markdown or end in markdown:
        raise ValueError(f"section {name!r}: markdown must not contain its own markers")
    block = f"{begin}\n{markdown.strip()}\n{end}"
    i = text.find(begin)
    if i >= 0:
        j = text.find(end, i + len(begin))
        if j < 0:
            raise ValueError(f"section {name!r}: BEGIN marker without END marker in RESULTS.md")
        return text[:i] + block + text[j + len(end):]
    if text and not text.endswith("\n"):
        text += "\n"
    sep = "\n" if text else ""
    return f"{text}{sep}{block}\n"


def publish(name: str, md: list[str], t_start: float, write: bool = True) -> str:
    """A benchmark's section: ``md`` with its wall time since ``t_start`` (``time.time()``),
    printed, and written as section ``name`` unless ``write`` is False."""
    import time

    text = "\n".join([*md, f"Benchmark wall time: {(time.time() - t_start) / 60:.1f} min."]) + "\n"
    print(text)
    if write:
        update_section(name, text)
    return text


def _write_atomic(path: Path, data: str) -> None:
    from planner.atomic import write_bytes_atomic

    write_bytes_atomic(path, data.encode("utf-8"))


def update_section(name: str, markdown: str, path: str | Path = _DEFAULT) -> Path:
    """Replace (or append) section ``name`` of ``path`` with ``markdown``; atomic, locked."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:16]
    lock = Path(tempfile.gettempdir()) / f"atugv-results-{key}.lock"
    with open(lock, "a") as lf:
        fcntl.flock(lf.fileno(), fcntl.LOCK_EX)
        try:
            text = path.read_text(encoding="utf-8") if path.exists() else ""
            _write_atomic(path, replace_section(text, name, markdown))
        finally:
            fcntl.flock(lf.fileno(), fcntl.LOCK_UN)
    return path
