"""The plan of a running stream, served to the observers (``keys.stream_plan_key``).

A plan made with ``atugv plan`` and streamed from its file is in no service's archive, so an
observer that hears its ``Arm`` (``atugv view``, ``atugv record``) could not draw its scene.
While it streams, the streamer answers ``atugv/stream/plan/<plan_id>`` with the JSON of every
plan it has armed (``PlanShare``: its own, and each replan it switches to), encoded once
before the arm so that a query costs the streamer no encoding. An observer that sees an armed
plan it does not know asks there first and then the service's archive (``fetch_armed_plan``).
A streamer that does not hold the id asked for stays silent (another streamer may hold it).
"""

from __future__ import annotations

import logging
import re
import threading
from typing import Any

from planner.documents.plan_document import PlanDocument
from planner.errors import AtugvError, BadInput, SolverFailure
from planner.typed import encode_json
from runtime import keys

log = logging.getLogger("atugv.plan_share")

PLAN_ID_CHUNK = re.compile(r"[A-Za-z0-9_.-]{1,64}")  # a plan id usable as one key chunk (no '*', '$', '/', '?', '#')
ARCHIVE_ID = re.compile(r"[0-9a-f]{16}")  # the service archives plans by their 16-hex-digit id (homing plans are not)
KEEP = 8  # plans held per stream (its own and its replans): bounded memory over many replans


class PlanShare:
    """Answers ``keys.stream_plan_key(id)`` with the JSON of the plans offered; ``undeclare()``
    when the stream ends. Thread-safe."""

    def __init__(self, session: Any, doc: PlanDocument) -> None:
        self._lock = threading.Lock()
        self._plans: dict[str, bytes] = {}
        self.offer(doc.id, encode_json(doc))
        self._queryable = session.declare_queryable(keys.STREAM_PLAN + "/*", self._on_query)

    def offer(self, plan_id: str, body: bytes) -> None:
        """Serve ``body`` (the plan's JSON) for ``plan_id`` from now on (the oldest of more
        than ``KEEP`` goes)."""
        with self._lock:
            self._plans[plan_id] = bytes(body)
            while len(self._plans) > KEEP:
                self._plans.pop(next(iter(self._plans)))

    def _on_query(self, query: Any) -> None:
        key = str(query.key_expr)
        plan_id = key[len(keys.STREAM_PLAN) + 1:]
        with self._lock:
            body = self._plans.get(plan_id)
        if body is None:
            return  # not ours: another streamer may hold it
        try:
            query.reply(keys.stream_plan_key(plan_id), body)
        except Exception:  # the querier is gone or the session closed
            log.warning("could not answer a plan query on %s", key, exc_info=True)

    def undeclare(self) -> None:
        self._queryable.undeclare()


def _stream_reply(session: Any, plan_id: str, timeout: float) -> bytes | None:
    """The first plan a streamer answers for ``plan_id`` (every streamer is asked), or None.
    A session that does not know a streamer's queryable yet waits up to ``timeout`` for it."""
    import zenoh

    from runtime.zenoh_bridge import wait_matched

    querier = session.declare_querier(keys.stream_plan_key(plan_id), target=zenoh.QueryTarget.ALL, timeout=timeout)
    try:
        if not wait_matched(querier, timeout):
            return None
        for reply in querier.get():
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
        return None
    finally:
        querier.undeclare()


def fetch_armed_plan(session: Any, plan_id: str, *, timeout: float = 2.0) -> PlanDocument:
    """The plan ``plan_id`` from the streamer that armed it or else from the service's archive;
    ``BadInput`` for an id that cannot be a key chunk, ``SolverFailure`` when neither has it.
    At most 3 ``timeout`` (s): waiting for a streamer, its answer, the archive's."""
    if not PLAN_ID_CHUNK.fullmatch(plan_id):
        raise BadInput(f"plan id '{plan_id[:80]}': not a plan id (letters, digits, '_', '.', '-')")
    body = _stream_reply(session, plan_id, timeout)
    if body is not None:
        return PlanDocument.from_json(body, f"plan {plan_id} from its streamer")
    if ARCHIVE_ID.fullmatch(plan_id):
        from runtime.client import fetch_plan_bytes

        try:
            return PlanDocument.from_json(fetch_plan_bytes(session, plan_id, timeout=timeout), f"plan {plan_id} from the archive")
        except AtugvError as exc:
            raise SolverFailure(f"plan {plan_id}: no streamer answered {keys.stream_plan_key(plan_id)}, "
                                f"and the service's archive: {exc}") from None
    raise SolverFailure(f"plan {plan_id}: no streamer answered {keys.stream_plan_key(plan_id)} (not an archive id)")


__all__ = ["ARCHIVE_ID", "KEEP", "PLAN_ID_CHUNK", "PlanShare", "fetch_armed_plan"]
