"""The planner service: plans requests received over Zenoh, verifies and archives them.

Queryables:
- ``keys.PLANNER_PLAN``: query payload = ``wire.PlanQuery`` JSON (a request table plus optional
  ``method``/``rate_hz``); reply = the verified plan JSON (``query.reply``), or an
  ``ErrorReply`` JSON ``{"error": {"kind", "message"}}`` sent with ``query.reply_err``.
- ``keys.PLANNER_ARCHIVE + "/*"``: get ``keys.archive_key(id)`` -> the archived plan bytes,
  identical to the bytes served, or an ``ErrorReply`` (bad_request for an unknown id).
- ``keys.PLANNER_STORE``: query payload = a plan JSON a streamer replanned; verified in a
  worker and archived; reply = ``wire.PlanStored``, or an ``ErrorReply`` (bad_request when the
  service's own verification refuses it).

Solving never runs in Zenoh callback threads: a ``ProcessPoolExecutor`` of "spawn" workers,
each with its own ``planner.api.Planner`` (its solver cache) created once by the initializer,
does it. The callback only parses the payload, submits the job and keeps the query alive; the
reply is sent from the future's completion. Exceptions become error replies in exactly one
place (``_send_reply``). A worker that dies (``BrokenProcessPool``) fails only the queries it
had; the pool is recreated. Every served plan is archived (``runtime.service.archive``) before it is
replied. The liveliness token ``keys.ALIVE_PLANNER`` is declared once the workers are warm.

Limits (one client cannot exhaust the service): a query payload longer than
``max_request_bytes`` is answered ``bad_request`` before it is parsed; a solve running longer
than ``max_solve_s`` (wall clock, counted from the moment a worker starts it) is stopped by
killing its worker (SIGKILL) and answered ``failed`` "solve time limit N s exceeded"; the pool
is rebuilt and the other solves the kill interrupted are resubmitted once to the new pool.

With ``ServiceSettings.scheduler`` the solves go to a Dask cluster instead
(``runtime.service.dask_pool``), under the same queue, limits and replies.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from concurrent.futures import CancelledError, Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable

from planner.errors import Abandoned, AtugvError, BadInput, Busy, SolverFailure, one_line
from runtime import keys
from runtime.abort import AbortHolder
from runtime.service.archive import ArchiveThread
from runtime.service.dask_pool import DaskSolves
from runtime.service.intake import payload_bytes, validate_query
from runtime.service.pool import WorkerPool, signal_name
from runtime.service.settings import DEFAULT_ARCHIVE, DEFAULT_MAX_REQUEST_BYTES, DEFAULT_MAX_SOLVE_S, PLANNER_SHARE, ServiceSettings
from runtime.service.worker import WorkerJob, solve_job, store_job, worker_pid
from runtime.wire import ErrorReply, PlanStored, dumps

log = logging.getLogger("atugv.service")

STORE_CLIENT = "streamer replans"  # the queue share of the plans handed in for the archive

@dataclass
class _Solve:
    """One plan query's solve across attempts (a resubmission after a pool kill)."""

    token: int
    job: WorkerJob
    outer: Future
    client_deadline: float | None = None  # UNIX s
    attempts: int = 0
    generation: int = -1
    current: Future | None = None
    pid: int | None = None
    timer: threading.Timer | None = None
    timed_out: bool = False
    pool: Any = None  # the WorkerPool of the current attempt


@dataclass
class _Job:
    """A query being answered: what it is and when it came (for its one log line)."""

    query: Any
    t0: float  # monotonic s
    what: str
    detail: str = ""


class PlannerService:
    """The service on an open Zenoh session. Use as a context manager (``start``/``close``)."""

    def __init__(self, session: Any, settings: ServiceSettings = ServiceSettings()) -> None:
        self.session = session
        self.settings = settings
        self._lock = threading.Lock()
        self._pool: WorkerPool | None = None
        self.cluster: DaskSolves | None = None  # with settings.scheduler: the solves go to Dask
        self._pending: dict[int, _Job] = {}  # job -> its query (alive until replied) and its log line
        self._admitted: dict[int, str] = {}  # plan jobs queued or solving -> client id
        self._next_job = 0
        self._archive: ArchiveThread | None = None
        self._entities: list[Any] = []
        self._closed = threading.Event()
        self._solves: dict[int, _Solve] = {}
        self._next_token = 0
        self.restarts = 0
        self.time_limit_kills = 0
        self._abandoned = 0  # local pool: queries dropped unsolved (see ``abandoned``)
        self._mocap: Any = None  # motion capture, for start = "current"
        self._abort_holder: AbortHolder | None = None
        # the callback waits at most this long for fresh poses (they flow at 100 Hz when the rig runs)
        from runtime.vehicle.measured_state import MeasureSettings

        self._measure = MeasureSettings(wait_s=0.2)

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> "PlannerService":
        if self.settings.scheduler is not None:  # first: an unreachable scheduler leaves nothing open
            self.cluster = DaskSolves.connect(self.settings)
        try:
            self._archive = ArchiveThread(self.settings.archive, self.settings.archive_max_rows, self.settings.archive_max_bytes)
        except BaseException:
            if self.cluster is not None:
                self.cluster.close()
            raise
        if self.cluster is None:
            with self._lock:
                self._pool = WorkerPool(self.settings.workers, 0, self.settings.worker_memory_mb, self.settings.worker_nice)
            self._watch_starts(self._pool)
            self._warm(self._pool, wait=True)
        from runtime.vehicle.measured_state import MocapCache

        self._mocap = MocapCache(self.session)
        self._entities.append(self._mocap)
        # the service drives nothing, but holds the abort in force for a party that restarts alone
        self._abort_holder = AbortHolder(self.session)
        self._entities.append(self.session.declare_queryable(keys.PLANNER_PLAN, self._on_plan_query))
        self._entities.append(self.session.declare_queryable(keys.PLANNER_ARCHIVE + "/*", self._on_archive_query))
        self._entities.append(self.session.declare_queryable(keys.PLANNER_STORE, self._on_store_query))
        self._entities.append(self.session.liveliness().declare_token(keys.ALIVE_PLANNER))
        log.info("planner service ready: %s, archive %s", self.cluster.where if self.cluster else f"{self.settings.workers} workers",
                 self.settings.archive)
        return self

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        if self._abort_holder is not None:
            self._abort_holder.close()
            self._abort_holder = None
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # already undeclared with the session
                pass
        self._entities.clear()
        with self._lock:
            pool, self._pool = self._pool, None
            timers = [s.timer for s in self._solves.values() if s.timer is not None]
        for t in timers:
            t.cancel()
        if pool is not None:
            pool.stop()
        if self.cluster is not None:
            self.cluster.close()
        if self._archive is not None:
            self._archive.close()

    def __enter__(self) -> "PlannerService":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- introspection (tests, logs) --------------------------------------------------------

    @property
    def worker_pids(self) -> set[int]:
        """Pids of the current pool's warm workers (on Dask: of the workers that reported)."""
        if self.cluster is not None:
            return set(self.cluster.pids.values())
        with self._lock:
            return set(self._pool.pids) if self._pool is not None else set()

    @property
    def abandoned(self) -> int:
        """Queries dropped unsolved: their querier had stopped waiting (local pool or Dask)."""
        return self._abandoned + (self.cluster.abandoned if self.cluster is not None else 0)

    @property
    def solving(self) -> dict[int, int]:
        """Worker pid -> how many solves it has started and not finished (tests, logs)."""
        if self.cluster is not None:
            return self.cluster.solving
        with self._lock:
            out: dict[int, int] = {}
            for solve in self._solves.values():
                if solve.pid is not None:
                    out[solve.pid] = out.get(solve.pid, 0) + 1
            return out

    @property
    def in_flight(self) -> int:
        """Queries received and not yet replied."""
        with self._lock:
            return len(self._pending)

    # -- pool -------------------------------------------------------------------------------

    def _warm(self, pool: WorkerPool, *, wait: bool) -> None:
        """Spawn every worker (one ping each) so the first request does not pay the start-up."""
        futs = [pool.executor.submit(worker_pid) for _ in range(self.settings.workers)]

        def record(f: Future) -> None:
            if not f.cancelled() and f.exception() is None:
                with self._lock:
                    pool.pids.add(f.result())
                    pool.remember_processes()

        for f in futs:
            f.add_done_callback(record)
        if wait:
            for f in futs:
                f.result()

    def _replace_pool(self, broken_generation: int) -> None:
        """Recreate the pool if the one of ``broken_generation`` is still current."""
        with self._lock:
            old = self._pool
            if old is None or old.generation != broken_generation or self._closed.is_set():
                return
            self._pool = WorkerPool(self.settings.workers, old.generation + 1, self.settings.worker_memory_mb,
                               self.settings.worker_nice)
            new = self._pool
            self.restarts += 1
        log.warning("planner worker died; pool recreated (restart %d)", self.restarts)
        old.executor.shutdown(wait=False, cancel_futures=True)
        old.retire()
        self._watch_starts(new)
        self._warm(new, wait=False)

    # -- solves with the time limit ---------------------------------------------------------

    def _watch_starts(self, pool: WorkerPool) -> None:
        """A reader thread of ``pool``'s start reports: each starts that solve's deadline."""

        def run() -> None:
            while True:
                try:
                    item = pool.started.get()
                except Exception:  # the queue broke with a killed worker
                    return
                if item is None:
                    return
                self._on_started(pool.generation, *item)

        threading.Thread(target=run, name=f"atugv-starts-{pool.generation}", daemon=True).start()

    def _solve(self, job: WorkerJob, client_deadline: float | None = None) -> Future:
        """Future of (plan id, plan bytes) for ``job``, under the solve-time limit."""
        if self.cluster is not None:
            return self.cluster.solve(job, client_deadline)
        solve = _Solve(0, job, Future(), client_deadline)
        self._attempt(solve)
        return solve.outer

    def _attempt(self, solve: _Solve) -> None:
        """Submit ``solve`` under a fresh token (one per attempt: a start report names it)."""
        with self._lock:
            self._next_token += 1
            solve.token, solve.current, solve.pid = self._next_token, None, None
            self._solves[solve.token] = solve
        try:
            fut, pool = self._submit(solve.job, solve.token, solve.client_deadline)
        except BaseException:
            with self._lock:
                self._solves.pop(solve.token, None)
            raise
        with self._lock:
            solve.current, solve.generation, solve.pool = fut, pool.generation, pool
        attempt = solve.attempts
        fut.add_done_callback(lambda f: self._solved(solve, f, attempt))

    def _on_started(self, generation: int, token: int, pid: int) -> None:
        with self._lock:
            if self._pool is not None and self._pool.generation == generation:
                self._pool.remember_processes()
            solve = self._solves.get(token)
            if solve is None or (solve.current is not None and solve.current.done()):
                return
            solve.pid = pid
            timer = threading.Timer(self.settings.max_solve_s, self._on_deadline, (solve, solve.attempts))
            timer.daemon = True
            solve.timer = timer
        timer.start()

    def _on_deadline(self, solve: _Solve, attempt: int) -> None:
        with self._lock:
            if solve.attempts != attempt or solve.pid is None or (solve.current is not None and solve.current.done()):
                return
            solve.timed_out = True
            pid = solve.pid
            self.time_limit_kills += 1
        log.warning("solve exceeded %.3g s: killing worker %d", self.settings.max_solve_s, pid)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def _solved(self, solve: _Solve, fut: Future, attempt: int) -> None:
        try:
            self._settle(solve, fut)
        except BaseException as exc:  # never leave a query without an answer
            log.exception("settling a solve failed", exc_info=exc)
            if not solve.outer.done():
                solve.outer.set_exception(SolverFailure(f"planner service error while finishing the solve: {exc}"))

    def _settle(self, solve: _Solve, fut: Future) -> None:
        with self._lock:
            self._solves.pop(solve.token, None)
            if solve.timer is not None:
                solve.timer.cancel()
                solve.timer = None
        exc = None if fut.cancelled() else fut.exception()
        culprits: dict[int, int] = {}
        if isinstance(exc, BrokenProcessPool):
            # read the exit codes now: this runs as the pool breaks, before the executor ends the
            # surviving workers (so a worker that died by itself is told from the collateral)
            culprits = solve.pool.culprits() if solve.pool is not None else {}
            self._replace_pool(solve.generation)
        if solve.timed_out:
            exc = SolverFailure(f"solve time limit {self.settings.max_solve_s:g} s exceeded "
                                "(atugv serve --max-solve-s); the solve was stopped")
        elif isinstance(exc, BrokenProcessPool) and not self._closed.is_set():
            # a dead worker fails only the query it was solving; the others (queued, or
            # running on a worker the broken pool ended) are solved once more on the new pool
            mine = solve.pid is not None and (solve.pid in culprits or not culprits)
            if mine:
                code = culprits.get(solve.pid) if solve.pid is not None else None
                exc = SolverFailure("planner worker process died during the solve"
                                    + (f" (exit code {code}{signal_name(code)})" if code is not None else "")
                                    + "; the pool was restarted")
            elif solve.attempts == 0:
                solve.attempts += 1
                try:
                    self._attempt(solve)
                    return
                except BaseException as again:
                    exc = again
        if isinstance(exc, Abandoned):
            with self._lock:
                self._abandoned += 1
        if fut.cancelled() and exc is None:
            solve.outer.set_exception(CancelledError())
        elif exc is not None:
            solve.outer.set_exception(exc)
        else:
            solve.outer.set_result(fut.result())

    def _submit(self, job: WorkerJob, token: int | None = None, client_deadline: float | None = None) -> tuple[Future, "WorkerPool"]:
        """Submit to the current pool; one retry on a fresh pool if it is already broken."""
        for attempt in (0, 1):
            with self._lock:
                pool = self._pool
            if pool is None:
                raise SolverFailure("planner service is shutting down")
            try:
                # the planner answers by itself within 80 % of the limit; the kill is the backstop
                fut = pool.executor.submit(job.fn, *job.args, token, PLANNER_SHARE * self.settings.max_solve_s, client_deadline,
                                           self.settings.max_reply_bytes)
            except BrokenProcessPool:
                self._replace_pool(pool.generation)
                if attempt:
                    raise
                continue
            return fut, pool
        raise AssertionError("unreachable")

    # -- queries ----------------------------------------------------------------------------

    def _keep(self, query: Any, what: str) -> int:
        with self._lock:
            self._next_job += 1
            job = self._next_job
            self._pending[job] = _Job(query, time.monotonic(), what)
        return job

    def _describe(self, job: int, detail: str) -> None:
        """Add to the job's log line (client, method, plan id)."""
        with self._lock:
            entry = self._pending.get(job)
            if entry is not None:
                entry.detail += detail

    def _on_plan_query(self, query: Any) -> None:
        """Zenoh callback: parse and validate (a bad request is answered at once, never
        queued), admit (``busy`` when the queue or this client's share is full), hand to the
        pool, return. Replies come from ``_send_reply``."""
        job = self._keep(query, "plan query")
        outcome: Future = Future()
        try:
            valid = validate_query(payload_bytes(query, self.settings.max_request_bytes), self._mocap, self._measure,
                                   self.settings.maps_dir())
            parsed = valid.query
            self._describe(job, f" client={one_line(parsed.client) or '-'} method={parsed.method}")
            self._admit(job, parsed.client)
            deadline = time.time() + parsed.timeout_s if parsed.timeout_s is not None else None
            solved = self._solve(WorkerJob(solve_job, (valid.request, parsed.method, parsed.rate_hz)), deadline)
        except BaseException as exc:
            outcome.set_exception(exc)
            self._send_reply(job, keys.PLANNER_PLAN, outcome)
            return
        archived = dumps(parsed.archived())
        solved.add_done_callback(lambda f: self._archive_then_reply(job, archived, f, outcome))

    def _admit(self, job: int, client: str) -> None:
        """Count ``job`` against the queue and its client's share, or raise ``Busy``."""
        with self._lock:
            if len(self._admitted) >= self.settings.max_queue:
                raise Busy(f"planner service busy: {len(self._admitted)} queries queued or solving "
                           f"(atugv serve --max-queue {self.settings.max_queue}); try again later")
            mine = sum(1 for c in self._admitted.values() if c == client)
            if mine >= self.settings.max_per_client:
                raise Busy(f"planner service busy for client '{client or 'anonymous'}': {mine} of its queries are queued or "
                           f"solving (atugv serve --max-per-client {self.settings.max_per_client})")
            self._admitted[job] = client

    def _archive_then_reply(self, job: int, request: bytes, solved: Future, outcome: Future, key: str = keys.PLANNER_PLAN,
                            reply: Callable[[str, bytes], bytes] | None = None) -> None:
        """Once ``solved`` gives (plan id, plan bytes): archive the plan, then reply the plan
        (or ``reply(plan_id, plan)``) on ``key``; an exception at any step is the reply."""
        try:
            plan_id, plan = solved.result()
        except BaseException as exc:
            outcome.set_exception(exc)
            self._send_reply(job, key, outcome)
            return
        assert self._archive is not None
        self._describe(job, f" plan={plan_id}")
        stored = self._archive.insert(plan_id, request.decode("utf-8", "replace"), plan, time.time())

        def done(f: Future) -> None:
            if f.cancelled() or f.exception() is None:
                outcome.set_result(plan if reply is None else reply(plan_id, plan))
            else:
                outcome.set_exception(f.exception())
            self._send_reply(job, key, outcome)

        stored.add_done_callback(done)

    def _on_store_query(self, query: Any) -> None:
        """Zenoh callback: a streamer's replan for the archive. Only its size is checked here; a
        worker reads and verifies it (the queue, the share and the time limit hold as for a plan
        query); archived, it is answered ``PlanStored``."""
        job = self._keep(query, "store query")
        outcome: Future = Future()
        try:
            plan = payload_bytes(query, self.settings.max_reply_bytes, "the plan", "--max-reply-bytes")
            self._admit(job, STORE_CLIENT)
            solved = self._solve(WorkerJob(store_job, (plan,)))
        except BaseException as exc:
            outcome.set_exception(exc)
            self._send_reply(job, keys.PLANNER_STORE, outcome)
            return
        solved.add_done_callback(lambda f: self._archive_then_reply(
            job, b"(a replan handed in by its streamer)", f, outcome, keys.PLANNER_STORE,
            lambda plan_id, _plan: PlanStored(plan_id).to_bytes()))

    def _on_archive_query(self, query: Any) -> None:
        key = str(query.key_expr)
        job = self._keep(query, f"archive query {one_line(key)[:120]}")
        plan_id = key[len(keys.PLANNER_ARCHIVE) + 1 :] if key.startswith(keys.PLANNER_ARCHIVE + "/") else ""
        outcome: Future = Future()
        if not plan_id or "*" in plan_id or "$" in plan_id:
            outcome.set_exception(BadInput(f"archive: give one plan id ({keys.archive_key('<plan_id>')}), got '{key}'"))
            self._send_reply(job, key, outcome)
            return
        assert self._archive is not None
        fetched = self._archive.get(plan_id)

        def done(f: Future) -> None:
            try:
                row = f.result()
                if row is None:
                    raise BadInput(f"archive: unknown plan id '{plan_id}'")
                outcome.set_result(row.plan)
            except BaseException as exc:
                outcome.set_exception(exc)
            self._send_reply(job, keys.archive_key(plan_id), outcome)

        fetched.add_done_callback(done)

    def _send_reply(self, job: int, key: str, outcome: Future) -> None:
        """THE place where outcomes become replies: bytes -> reply, exception -> error reply."""
        with self._lock:
            entry = self._pending.pop(job, None)
            self._admitted.pop(job, None)
        if entry is None:
            return
        query = entry.query
        took = time.monotonic() - entry.t0
        try:
            try:
                payload = outcome.result()
            except BrokenProcessPool:
                err = ErrorReply("failed", "planner worker process died during the solve; the pool was restarted")
            except CancelledError:
                err = ErrorReply("failed", "planner service is shutting down")
            except BaseException as exc:  # typed errors keep their kind, crashes are 'failed'
                if not isinstance(exc, AtugvError):
                    log.exception("planner job crashed", exc_info=exc)
                err = ErrorReply.from_exception(exc)
            else:
                log.info("%s%s: ok, %d bytes in %.2f s", entry.what, entry.detail, len(payload), took)
                query.reply(key, payload, encoding=_json_encoding())
                return
            log.info("%s%s: %s in %.2f s: %s", entry.what, entry.detail, err.kind, took, err.message)
            query.reply_err(err.to_bytes(), encoding=_json_encoding())
        except Exception:  # the querier is gone or the session closed: nothing left to tell
            log.warning("could not reply to a query on %s", key, exc_info=True)
        finally:
            try:
                query.drop()
            except Exception:
                pass


def _json_encoding():
    import zenoh

    return zenoh.Encoding.APPLICATION_JSON


__all__ = ["PlannerService", "ServiceSettings", "DEFAULT_ARCHIVE", "DEFAULT_MAX_REQUEST_BYTES", "DEFAULT_MAX_SOLVE_S"]
