"""The streamer's switched-in replans handed to the planner service's archive
(``keys.PLANNER_STORE``), one at a time in a thread of its own, never in the tick loop: after
the run ``atugv check <id>`` and ``atugv stream <id>`` find them there. The service verifies
each again before it archives it. Without a service that answers a replan is not archived,
and its record says why; the run itself is not affected."""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

from planner.errors import one_line

log = logging.getLogger("atugv.stream")

ARCHIVED = "archived"


class ReplanArchive:
    """``offer`` a replan (plan id and the bytes streamed); ``close`` waits up to its bound for
    the ones offered and says of each plan id "archived" or "not archived: <why>"."""

    def __init__(self, session: Any, timeout_s: float = 10.0) -> None:
        self._session, self._timeout = session, timeout_s
        self._queue: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self._results: dict[str, str] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="atugv-replan-archive", daemon=True)
        self._thread.start()

    def offer(self, plan_id: str, body: bytes) -> None:
        self._queue.put((plan_id, body))

    def _run(self) -> None:
        from runtime.client import store_plan

        while (item := self._queue.get()) is not None:
            plan_id, body = item
            try:
                stored = store_plan(self._session, body, timeout=self._timeout)
                result = ARCHIVED if stored == plan_id else f"not archived: the service archived it as {stored}"
            except Exception as exc:  # typed errors of the reply, or the session closing under it
                result = f"not archived: {one_line(str(exc)) or type(exc).__name__}"
            log.info("replan %s: %s", plan_id, result)
            with self._lock:
                self._results[plan_id] = result

    def close(self, wait_s: float | None = None) -> dict[str, str]:
        """Stop after the replans offered so far (waiting up to ``wait_s``, default the store's
        timeout plus one second for each); plan id -> "archived" or "not archived: <why>"."""
        pending = self._queue.qsize()
        self._queue.put(None)
        self._thread.join((self._timeout + 1.0) * (pending + 1) if wait_s is None else wait_s)
        with self._lock:
            return dict(self._results)


__all__ = ["ARCHIVED", "ReplanArchive"]
