"""The plan archive: every plan the service served, in SQLite, fetchable by plan id.

``PlanArchive`` is a plain SQLite store (WAL journal, one transaction per insert) to be used
from ONE thread. ``ArchiveThread`` owns a ``PlanArchive`` in a dedicated thread and offers a
thread-safe API returning ``concurrent.futures.Future`` objects, so Zenoh callbacks and the
worker pool's completion callbacks never touch the connection themselves.

Table ``plans(plan_id TEXT PRIMARY KEY, created REAL, request TEXT, plan BLOB)``: ``created``
is UNIX s, ``request`` the query payload as received (JSON), ``plan`` the served plan bytes
(JSON, exactly as replied). Serving the same plan id again replaces the row (the id is a hash
of the request and the samples, so the plan is the same; the newer copy may carry a newer
``verification``). A quota (rows, bytes) deletes the oldest plans in the same transaction as
the insert that exceeds it. The byte quota bounds what is on disk: after every insert the WAL
is checkpointed and truncated and the freed pages returned (``auto_vacuum = INCREMENTAL``), and
older plans go until the database, its WAL and its shared-memory index fit in the quota; a
plan larger than the quota by itself is refused (``SolverFailure``), never stored. During an
insert the WAL holds that plan once more.
"""

from __future__ import annotations

import os
import queue
import sqlite3
import threading
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from planner.errors import BadInput, SolverFailure

_SCHEMA = """
CREATE TABLE IF NOT EXISTS plans (
    plan_id TEXT PRIMARY KEY,
    created REAL NOT NULL,
    request TEXT NOT NULL,
    plan BLOB NOT NULL
)
"""


@dataclass(frozen=True)
class ArchivedPlan:
    """One archived plan; ``plan`` is the served JSON bytes, ``created`` UNIX s."""

    plan_id: str
    created: float
    request: str
    plan: bytes


class PlanArchive:
    """SQLite plan store; not thread-safe by design (use ``ArchiveThread`` from callbacks)."""

    def __init__(self, path: str | Path, max_rows: int | None = None, max_bytes: int | None = None) -> None:
        self.path = str(path)
        self.max_rows, self.max_bytes = max_rows, max_bytes
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None)
            # before the first table: deleted plans give their pages back to the file system
            self._db.execute("PRAGMA auto_vacuum=INCREMENTAL")
            if self._db.execute("PRAGMA auto_vacuum").fetchone()[0] != 2 and max_bytes is not None:
                self._db.execute("VACUUM")  # an archive made before: converted once
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(_SCHEMA)
        except sqlite3.Error as exc:
            raise BadInput(f"--archive {self.path}: cannot open SQLite archive: {exc}") from None
        self.journal_mode = str(mode).lower()

    def insert(self, plan_id: str, request: str, plan: bytes, created: float) -> None:
        """Store one plan in its own transaction (replaces a row with the same id); then,
        with a byte quota, fit the files on disk in it (the oldest plans go first)."""
        size = len(plan) + len(request.encode("utf-8"))
        if self.max_bytes is not None and size > self.max_bytes:
            raise SolverFailure(f"plan {plan_id} is {size} bytes with its request, more than the archive quota of "
                                f"{self.max_bytes} bytes (atugv serve --archive-max-bytes); not archived, not served")
        with _transaction(self._db):
            self._db.execute(
                "INSERT OR REPLACE INTO plans (plan_id, created, request, plan) VALUES (?, ?, ?, ?)",
                (plan_id, float(created), request, sqlite3.Binary(plan)),
            )
            self._enforce_quota(plan_id)
        if self.max_bytes is not None and self.path != ":memory:":
            self._fit_on_disk(plan_id)

    def disk_bytes(self) -> int:
        """Bytes of the database file, its WAL and its shared-memory index on disk."""
        return sum(os.path.getsize(p) for p in (self.path, self.path + "-wal", self.path + "-shm") if os.path.exists(p))

    def _fit_on_disk(self, keep: str) -> None:
        """Checkpoint and truncate the WAL, give freed pages back, and delete the oldest plans
        (never ``keep``) until ``disk_bytes`` is within ``max_bytes``."""
        assert self.max_bytes is not None
        while True:
            self._db.executescript("PRAGMA incremental_vacuum;")  # run to the end (execute() steps it once: one page)
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            if self.disk_bytes() <= self.max_bytes:
                return
            row = self._db.execute("SELECT plan_id FROM plans WHERE plan_id != ? ORDER BY created, plan_id LIMIT 1",
                                   (keep,)).fetchone()
            if row is None:
                return  # only the new plan is left: within the quota by itself, over it by SQLite's pages
            with _transaction(self._db):
                self._db.execute("DELETE FROM plans WHERE plan_id = ?", (row[0],))

    def _enforce_quota(self, keep: str) -> None:
        """Delete the oldest plans (never ``keep``, the one just stored) until the archive is
        within ``max_rows`` rows and ``max_bytes`` bytes of plans and requests."""
        if self.max_rows is not None:
            (rows,) = self._db.execute("SELECT COUNT(*) FROM plans").fetchone()
            if rows > self.max_rows:
                self._db.execute(
                    "DELETE FROM plans WHERE plan_id IN (SELECT plan_id FROM plans WHERE plan_id != ? ORDER BY created, plan_id LIMIT ?)",
                    (keep, rows - self.max_rows))
        if self.max_bytes is not None:
            (size,) = self._db.execute("SELECT COALESCE(SUM(LENGTH(plan) + LENGTH(request)), 0) FROM plans").fetchone()
            if size > self.max_bytes:
                over = size - self.max_bytes
                ids, freed = [], 0
                for pid, n in self._db.execute(
                        "SELECT plan_id, LENGTH(plan) + LENGTH(request) FROM plans WHERE plan_id != ? ORDER BY created, plan_id", (keep,)):
                    ids.append(pid)
                    freed += n
                    if freed >= over:
                        break
                self._db.executemany("DELETE FROM plans WHERE plan_id = ?", [(i,) for i in ids])

    def get(self, plan_id: str) -> ArchivedPlan | None:
        row = self._db.execute(
            "SELECT plan_id, created, request, plan FROM plans WHERE plan_id = ?", (plan_id,)
        ).fetchone()
        if row is None:
            return None
        return ArchivedPlan(row[0], float(row[1]), row[2], bytes(row[3]))

    def ids(self) -> list[str]:
        """Plan ids, oldest first."""
        return [r[0] for r in self._db.execute("SELECT plan_id FROM plans ORDER BY created, plan_id")]

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "PlanArchive":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _transaction:
    """BEGIN IMMEDIATE ... COMMIT, ROLLBACK on error (autocommit connection)."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> None:
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.db.execute("ROLLBACK" if exc_type is not None else "COMMIT")


_STOP = object()


class ArchiveThread:
    """A ``PlanArchive`` owned by one thread; every call returns a ``Future``."""

    def __init__(self, path: str | Path, max_rows: int | None = None, max_bytes: int | None = None) -> None:
        self._jobs: "queue.Queue[Any]" = queue.Queue()
        opened: Future = Future()
        self._quota = (max_rows, max_bytes)
        self._thread = threading.Thread(target=self._run, args=(str(path), opened), name="atugv-archive", daemon=True)
        self._thread.start()
        self.journal_mode: str = opened.result()  # re-raises BadInput if the file cannot be opened

    def _run(self, path: str, opened: Future) -> None:
        try:
            archive = PlanArchive(path, *self._quota)
        except BaseException as exc:  # reported to the constructor
            opened.set_exception(exc)
            return
        opened.set_result(archive.journal_mode)
        try:
            while True:
                job = self._jobs.get()
                if job is _STOP:
                    return
                fn, args, fut = job
                if not fut.set_running_or_notify_cancel():
                    continue
                try:
                    fut.set_result(fn(archive, *args))
                except BaseException as exc:
                    fut.set_exception(exc)
        finally:
            archive.close()

    def _submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        fut: Future = Future()
        self._jobs.put((fn, args, fut))
        return fut

    def insert(self, plan_id: str, request: str, plan: bytes, created: float) -> Future:
        return self._submit(PlanArchive.insert, plan_id, request, plan, created)

    def get(self, plan_id: str) -> Future:
        """Future of ``ArchivedPlan | None``."""
        return self._submit(PlanArchive.get, plan_id)

    def ids(self) -> Future:
        return self._submit(PlanArchive.ids)

    def close(self) -> None:
        """Finish queued jobs, close the connection, join the thread."""
        if self._thread.is_alive():
            self._jobs.put(_STOP)
            self._thread.join()

    def __enter__(self) -> "ArchiveThread":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
