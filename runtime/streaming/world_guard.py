"""The streamer's check of the running plan against every corridor update, off the tick thread.

``poll(doc, k_from)`` starts a check (``runtime.streaming.world.plan_fit`` and ``beyond_armed``) of the
running plan against the latest update heard, in its own thread, and hands the tick loop each
finished ``Verdict`` once. A replan is checked against the world as last heard before it may
be switched in (``misfit``). Every check is logged and kept as a record (``records``).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from planner.documents.plan_document import PlanDocument
from runtime.streaming.watch import HeardCorridor, StreamWatch
from runtime.streaming.world import CorridorFit, CorridorUpdate, armed_polygons, beyond_armed, plan_fit

log = logging.getLogger("atugv.stream")


@dataclass(frozen=True)
class Verdict:
    """One corridor update checked against one plan: ``fit`` (None: the update was invalid,
    ``error`` says why), ``beyond`` (what of it lies outside the armed corridor, or None),
    ``age_s`` how long ago it was heard when the check finished (s)."""

    version: int
    plan_id: str
    update: CorridorUpdate
    fit: CorridorFit | None
    beyond: str | None
    error: str | None
    age_s: float

    def record(self) -> dict[str, Any]:
        f = self.fit
        return {"version": self.version, "plan_id": self.plan_id, "fits": None if f is None else f.fits,
                "t_exit": None if f is None else f.t_exit, "cell": None if f is None else f.cell,
                "clearance_m": None if f is None else f.clearance_m, "need_m": None if f is None else f.need_m,
                "beyond_armed": self.beyond, "error": self.error, "age_s": self.age_s}


class WorldGuard:
    """Checks of the running plan against the corridor updates ``watch`` hears; ``doc`` is the
    plan the stream was armed with (its corridor is the one updates may not widen)."""

    def __init__(self, watch: StreamWatch, doc: PlanDocument) -> None:
        self.watch = watch
        self._armed = armed_polygons(doc)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="atugv-world")
        self._lock = threading.Lock()
        self._pending: Future | None = None
        self._checked: set[tuple[int, str]] = set()
        self._beyond: dict[int, str | None] = {}
        self._records: list[dict[str, Any]] = []

    def poll(self, doc: PlanDocument, k_from: int) -> Verdict | None:
        """(tick loop) A finished verdict about ``doc`` not yet handed out, starting the check of
        the latest update against ``doc`` from sample ``k_from`` when it is not done yet."""
        out = None
        if self._pending is not None and self._pending.done():
            verdict = self._pending.result()
            self._pending = None
            if verdict.plan_id == doc.id:  # else about a plan no longer running: checked anew below
                out = verdict
        heard = self.watch.corridor()
        if heard is not None and self._pending is None and (heard.version, doc.id) not in self._checked:
            self._checked.add((heard.version, doc.id))
            self._pending = self._pool.submit(self._check, heard, doc, k_from)
        return out

    def _check(self, heard: HeardCorridor, doc: PlanDocument, k_from: int) -> Verdict:
        t0 = time.monotonic()
        fit = beyond = error = None
        try:
            fit = plan_fit(doc, heard.update.polygons(), k_from)
            beyond = self._beyond_armed(heard)
        except ValueError as exc:
            error = str(exc)
        verdict = Verdict(heard.version, doc.id, heard.update, fit, beyond, error, time.monotonic() - heard.heard)
        with self._lock:
            self._records.append({"t": time.time(), **verdict.record(), "check_s": time.monotonic() - t0})
        if error is not None:
            log.warning("plan %s: corridor update ignored: %s", doc.id, error)
        elif fit is not None:
            log.log(logging.INFO if fit.fits else logging.WARNING, "plan %s: corridor update %d: %s%s", doc.id,
                    heard.version, fit.describe(), f"; {beyond}" if beyond else "")
        return verdict

    def _beyond_armed(self, heard: HeardCorridor) -> str | None:
        if heard.version not in self._beyond:
            self._beyond[heard.version] = beyond_armed(heard.update.polygons(), self._armed)
        return self._beyond[heard.version]

    def accepted(self, heard: HeardCorridor, allow_wider: bool = False) -> bool:
        """Whether ``heard`` may be re-routed in: valid, and inside the armed corridor (or allowed)."""
        try:
            return allow_wider or self._beyond_armed(heard) is None
        except ValueError:
            return False

    def misfit(self, doc: PlanDocument) -> str | None:
        """Why ``doc`` does not fit the corridor as last heard (None: it fits, or nothing heard)."""
        heard = self.watch.corridor()
        if heard is None:
            return None
        try:
            fit = plan_fit(doc, heard.update.polygons(), 0)
        except ValueError:
            return None  # an invalid update is ignored (logged when it was checked)
        return None if fit.fits else fit.describe()

    def version(self) -> int:
        heard = self.watch.corridor()
        return 0 if heard is None else heard.version

    def records(self) -> tuple[dict[str, Any], ...]:
        with self._lock:
            return tuple(self._records)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


__all__ = ["Verdict", "WorldGuard"]
