"""The planner service's solves on a Dask cluster (``atugv serve --scheduler ADDRESS``).

The same contract as the local pool (``runtime.service.server``): ``solve(job, deadline)`` gives
a ``concurrent.futures.Future`` of (plan id, plan bytes), or the typed error the reply names.
Each solve is one Dask task (``pure=False``; ``runtime.service.dask_tasks.run_solve``). Its
time limit counts from the worker's start report (a Dask event): at ``max_solve_s`` the query
is answered ``failed`` "solve time limit N s exceeded" at once, its task is cancelled, and its
worker is restarted by its nanny (a Dask worker's thread cannot be stopped otherwise). A
worker that dies mid-solve: the scheduler runs the task again on another worker (its time
limit starts again with it); a task that killed ``allowed-failures`` + 1 workers ends as
``KilledWorker``, answered ``failed``, and only that query fails. The queue bound stays the
service's own (queries admitted and not replied), whatever the cluster's size.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass
from typing import Any

from planner.errors import Abandoned, SolverFailure, one_line
from planner.settings import BatchSettings
from runtime.service.settings import PLANNER_SHARE, ServiceSettings
from runtime.service.worker import WorkerJob

log = logging.getLogger("atugv.service")

WARM_WAIT_S = 60.0  # for the start reports of the warm-up tasks, once their results are in
RESTART_TIMEOUT_S = 60.0  # for a nanny to restart the worker of a solve past its limit
RECONNECT_JOIN_S = 15.0  # for a reconnection under way when the service closes (its connect times out at 10 s)


@dataclass
class _Solve:
    """One query's task: its future, and the worker that last reported starting it."""

    token: int
    outer: Future
    current: Any = None  # the distributed.Future
    worker: str | None = None
    pid: int | None = None
    timer: threading.Timer | None = None
    settled: bool = False  # its query's outcome is decided


class DaskSolves:
    """The service's solves on the scheduler of ``settings.scheduler``; ``connect``, then
    ``solve``; ``close`` cancels what is left."""

    def __init__(self, executor: Any, settings: ServiceSettings) -> None:
        self._executor = executor
        self.client = executor.client
        self.settings = settings
        self.id = uuid.uuid4().hex[:12]  # this service's tasks and events on a shared cluster
        self._lock = threading.Lock()
        self._solves: dict[int, _Solve] = {}
        self._next = 0
        self._closing = False
        self._warm_seen: set[str] = set()
        self._warm_event = threading.Event()
        self._warm_wanted: set[str] = set()
        self.pids: dict[str, int] = {}  # worker address -> pid, from the start reports
        self._stopped = threading.Event()
        self._reconnecting: threading.Thread | None = None
        self._comm: Any = None  # the client's scheduler connection its subscription and plugin were made on
        self.reconnects = 0
        self.time_limit_kills = 0  # workers restarted for a solve past its limit
        self.abandoned = 0

    @classmethod
    def connect(cls, settings: ServiceSettings) -> "DaskSolves":
        """Connected to the scheduler (``planner.batch.address``'s rules), its workers warm;
        ``BadInput`` when it cannot be reached or has no worker."""
        executor = _open(settings)
        solves = cls(executor, settings)
        try:
            solves._warm(executor.client)
        except BaseException:
            executor.close()
            raise
        solves._comm = executor.client.scheduler_comm
        return solves

    @property
    def where(self) -> str:
        return f"scheduler {self.settings.scheduler}"

    def _warm(self, client: Any) -> None:
        """The plugin that loads the planner on every worker (those joining later too), then one
        warm-up task per worker now, awaited with its start report (the events flow)."""
        from runtime.service.dask_tasks import TOPIC, ServicePlugin, warm

        client.subscribe_topic(TOPIC, self._on_event)
        client.register_plugin(ServicePlugin(), name="atugv-service")
        workers = sorted(client.nthreads())
        with self._lock:
            self._warm_wanted, self._warm_seen = set(workers), set()
            self._warm_event.clear()
        futs = [client.submit(warm, self.id, workers=[w], allow_other_workers=False, pure=False, key=f"atugv-warm-{self.id}-{k}")
                for k, w in enumerate(workers)]
        deadline = time.monotonic() + WARM_WAIT_S
        try:
            for f in futs:
                f.result(timeout=max(0.1, deadline - time.monotonic()))
        except TimeoutError:  # e.g. a worker that left between the listing and its warm-up
            late = [f for f in futs if not f.done()]
            client.cancel(late)
            raise SolverFailure(f"--scheduler: {len(late)} of {len(futs)} workers did not warm up within {WARM_WAIT_S:g} s") from None
        if not self._warm_event.wait(WARM_WAIT_S):
            raise SolverFailure(f"--scheduler: the workers' start reports did not arrive within {WARM_WAIT_S:g} s "
                                "(Dask events through the scheduler)")

    # -- events from the workers (the client's event loop: quick, no waiting) ----------------

    def _on_event(self, event: Any) -> None:
        _, msg = event
        if not isinstance(msg, dict) or msg.get("service") != self.id:
            return
        worker, pid = str(msg.get("worker")), int(msg.get("pid", 0))
        with self._lock:
            self.pids[worker] = pid
            if msg.get("kind") == "warm":
                self._warm_seen.add(worker)
                if self._warm_seen >= self._warm_wanted:
                    self._warm_event.set()
                return
            solve = self._solves.get(int(msg.get("token", -1)))
            if solve is None or solve.settled:
                return
            if solve.timer is not None:  # run again after its worker died: the limit counts from now
                solve.timer.cancel()
            solve.worker, solve.pid = worker, pid
            timer = threading.Timer(self.settings.max_solve_s, self._on_deadline, (solve, worker))
            timer.daemon = True
            solve.timer = timer
        timer.start()

    # -- solves ----------------------------------------------------------------------------

    def solve(self, job: WorkerJob, client_deadline: float | None = None) -> Future:
        """Future of (plan id, plan bytes) for ``job``, under the solve-time limit."""
        from runtime.service.dask_tasks import run_solve

        client = self._usable_client()
        with self._lock:
            if self._closing:
                raise SolverFailure("planner service is shutting down")
            self._next += 1
            solve = _Solve(self._next, Future())
            self._solves[solve.token] = solve
        try:
            fut = client.submit(run_solve, self.id, solve.token, job.fn, job.args, PLANNER_SHARE * self.settings.max_solve_s,
                                client_deadline, self.settings.max_reply_bytes, pure=False, key=f"atugv-solve-{self.id}-{solve.token}")
        except Exception as exc:  # the client closed between the check and the submission
            with self._lock:
                self._solves.pop(solve.token, None)
            raise SolverFailure(f"--scheduler {self.settings.scheduler}: could not submit the solve: "
                                f"{type(exc).__name__}: {one_line(str(exc))}") from None
        solve.current = fut
        fut.add_done_callback(lambda f: self._settle(solve, f))
        return solve.outer

    def _finish(self, solve: _Solve, result: Any = None, exc: BaseException | None = None) -> None:
        """Settle ``solve``'s query once (the first of deadline, completion, shutdown wins)."""
        with self._lock:
            self._solves.pop(solve.token, None)
            if solve.timer is not None:
                solve.timer.cancel()
                solve.timer = None
            if solve.settled:
                return
            solve.settled = True
            if isinstance(exc, Abandoned):
                self.abandoned += 1
        # outside the lock: the future's callbacks archive and reply
        if exc is not None:
            solve.outer.set_exception(exc)
        else:
            solve.outer.set_result(result)

    def _on_deadline(self, solve: _Solve, worker: str) -> None:
        with self._lock:
            if solve.settled or solve.worker != worker or self._closing:
                return
            self.time_limit_kills += 1
        log.warning("solve exceeded %.3g s: cancelling it and restarting Dask worker %s", self.settings.max_solve_s, worker)
        self._finish(solve, exc=SolverFailure(f"solve time limit {self.settings.max_solve_s:g} s exceeded "
                                              "(atugv serve --max-solve-s); the solve was stopped"))
        try:
            solve.current.cancel()  # first: the scheduler must not run it again once its worker goes
            status = solve.current.client.restart_workers([worker], timeout=RESTART_TIMEOUT_S, raise_for_error=False)
        except Exception as exc:  # the scheduler went away: nothing left to stop from here
            log.error("could not restart Dask worker %s: %s", worker, one_line(str(exc)))
            return
        if status.get(worker) != "OK":
            log.error("Dask worker %s was not restarted (%s): a worker needs a nanny for the service's time limit; "
                      "its solve may still run", worker, status.get(worker))

    def _settle(self, solve: _Solve, fut: Any) -> None:
        try:
            self._finish(solve, *self._outcome(solve, fut))
        except BaseException as exc:  # never leave a query without an answer
            log.exception("settling a solve failed", exc_info=exc)
            self._finish(solve, exc=SolverFailure(f"planner service error while finishing the solve: {exc}"))

    def _outcome(self, solve: _Solve, fut: Any) -> tuple[Any, BaseException | None]:
        from distributed.scheduler import KilledWorker

        if fut.cancelled():
            if self._closing:
                return None, CancelledError()
            self._start_reconnect()
            return None, SolverFailure("the solve was lost with the Dask scheduler's connection; reconnecting")
        try:
            return fut.result(), None
        except KilledWorker as exc:
            last = getattr(getattr(exc, "last_worker", None), "address", None) or solve.worker
            times = exc.allowed_failures + 1 if isinstance(getattr(exc, "allowed_failures", None), int) else None
            return None, SolverFailure(f"planner worker process died during the solve, each time the Dask cluster ran it "
                                       f"(KilledWorker: {times or 'all'} workers died" + (f", the last {last}" if last else "")
                                       + "); given up")
        except Exception as exc:  # the job's own typed error, or a crash inside it
            return None, exc

    @property
    def solving(self) -> dict[int, int]:
        """Worker pid -> solves it reported starting and that are not settled."""
        with self._lock:
            out: dict[int, int] = {}
            for s in self._solves.values():
                if s.pid is not None:
                    out[s.pid] = out.get(s.pid, 0) + 1
            return out

    # -- the scheduler's connection --------------------------------------------------------

    def _usable_client(self) -> Any:
        """The client, or ``SolverFailure`` once its connection was lost: a thread then connects
        a new client (Dask's own reconnection would not renew the event subscription on a
        restarted scheduler, and it gives up after its timeout), the query is answered at once."""
        with self._lock:
            client = self.client
            lost = (client.status in ("closing", "closed") or client.scheduler_comm is not self._comm) and not self._closing
        if lost:
            self._start_reconnect()
            raise SolverFailure(f"--scheduler {self.settings.scheduler}: the connection to the Dask scheduler was lost; "
                                "reconnecting, try again later")
        return client

    def _start_reconnect(self) -> None:
        with self._lock:
            if self._reconnecting is not None or self._closing:
                return
            self._reconnecting = threading.Thread(target=self._reconnect, name="atugv-dask-reconnect", daemon=True)
            self._reconnecting.start()

    def _reconnect(self) -> None:
        """Connect anew (1 s, 2 s, ... 30 s apart) until connected and warm, or closed."""
        delay = 1.0
        while not self._stopped.wait(delay):
            delay = min(2 * delay, 30.0)
            try:
                executor = _open(self.settings)
            except Exception as exc:
                log.warning("Dask scheduler %s not reachable: %s", self.settings.scheduler, one_line(str(exc)))
                continue
            try:
                self._warm(executor.client)
            except Exception as exc:
                log.warning("Dask scheduler %s: warm-up failed: %s", self.settings.scheduler, one_line(str(exc)))
                executor.close()
                continue
            with self._lock:
                old, self._executor, self.client = self._executor, executor, executor.client
                self._comm = executor.client.scheduler_comm
                self._reconnecting = None
                self.reconnects += 1
                closing = self._closing
            log.warning("reconnected to the Dask scheduler %s", self.settings.scheduler)
            old.close()
            if closing:
                executor.close()
            return
        with self._lock:
            self._reconnecting = None

    def close(self) -> None:
        """Cancel what is left (its queries answered "shutting down"), then disconnect."""
        self._stopped.set()
        with self._lock:
            self._closing = True
            left = list(self._solves.values())
            reconnecting = self._reconnecting
        if reconnecting is not None:  # it closes what it connected once it sees the service closing
            reconnecting.join(RECONNECT_JOIN_S)
        for solve in left:
            self._finish(solve, exc=CancelledError())
        futs = [s.current for s in left if s.current is not None]
        try:
            if futs:
                self.client.cancel(futs)
            from runtime.service.dask_tasks import TOPIC

            self.client.unsubscribe_topic(TOPIC)
        except Exception as exc:  # the scheduler is gone already
            log.warning("closing the Dask client: %s", one_line(str(exc)))
        self._executor.close()


def _open(settings: ServiceSettings) -> Any:
    """A ``planner.batch.dask_executor.DaskExecutor`` connected to ``settings.scheduler``."""
    from planner.batch.dask_executor import DaskExecutor

    assert settings.scheduler is not None
    return DaskExecutor.connect(settings.scheduler, tls=settings.scheduler_tls, insecure=settings.scheduler_insecure,
                                settings=BatchSettings())


__all__ = ["DaskSolves"]
