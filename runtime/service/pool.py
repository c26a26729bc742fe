"""The planner service's worker pool: "spawn" processes made by ``runtime.service.worker``'s
initializer, with the generation it belongs to, their start reports and, when the pool breaks,
which worker died by itself."""

from __future__ import annotations

import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from runtime.service.worker import worker_init


class WorkerPool:
    """The worker pool with its generation; replaced as a whole when a worker dies."""

    def __init__(self, workers: int, generation: int, memory_mb: int = 0, nice: int = 0) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self.generation = generation
        self.started = ctx.SimpleQueue()  # (token, pid) from the workers; None ends the reader
        self.executor = ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=worker_init,
            initargs=(ctx.Barrier(workers), self.started, memory_mb, nice),
        )
        self.pids: set[int] = set()
        self.procs: dict[int, Any] = {}

    def remember_processes(self) -> None:
        """Keep the worker processes (the executor drops its own references when it breaks)."""
        self.procs = dict(getattr(self.executor, "_processes", None) or {})

    def culprits(self, wait_s: float = 1.0) -> dict[int, int]:
        """Workers that died by themselves (pid -> exit code): not alive, and not ended by the
        executor's own SIGTERM of the survivors once the pool broke. Called from the
        executor's thread as it fails the futures, before it ends the survivors: a worker
        killed a moment ago may not be reapable yet, so its exit code is awaited up to
        ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            out = {}
            for pid, proc in list(self.procs.items()):
                try:
                    code = proc.exitcode
                except (OSError, ValueError):  # already reaped elsewhere: unknown
                    continue
                if code is not None and code != -signal.SIGTERM:
                    out[pid] = code
            if out or time.monotonic() >= deadline or not self.procs:
                return out
            time.sleep(0.01)  # a poll of the exit status, bounded by wait_s

    def stop(self, grace_s: float = 2.0) -> None:
        """Shut the pool down for good: queued solves cancelled, each worker given ``grace_s`` (s)
        in all to exit by itself, then killed (an idle worker at nice 10 beside busy cores took
        more than the 5 s a supervisor waits to exit by itself), then the executor joined."""
        procs = dict(getattr(self.executor, "_processes", None) or {}) or dict(self.procs)
        self.executor.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + grace_s
        for proc in procs.values():
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in procs.values():
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        self.executor.shutdown(wait=True)
        self.retire()

    def retire(self) -> None:
        """Stop the start-report reader of this pool (from a helper thread: a worker killed
        inside its own put could hold the queue's lock)."""

        def put() -> None:
            try:
                self.started.put(None)
            except Exception:
                pass

        threading.Thread(target=put, name="atugv-retire", daemon=True).start()


def signal_name(code: int) -> str:
    if code < 0:
        try:
            return f": {signal.Signals(-code).name}" + (", e.g. out of memory" if -code == signal.SIGKILL else "")
        except ValueError:
            return ""
    return ""


__all__ = ["WorkerPool", "signal_name"]
