"""Real Dask processes for the batch and the planner service's tests: a ``dask scheduler`` and
``dask worker`` processes on 127.0.0.1 with free ports, BLAS/OpenMP pinned to one thread, always
torn down; and tasks that kill the worker running them (imported by the workers from this folder)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

HERE = Path(__file__).resolve().parent
DASK = str(Path(sys.executable).parent / "dask")


def make_certificates(folder: Path) -> tuple[Path, Path, Path]:
    """(CA, certificate, key) for a scheduler and its clients on 127.0.0.1, made by
    scripts/make_test_certs.py into ``folder``."""
    sys.path.insert(0, str(HERE.parent / "scripts"))
    from make_test_certs import make

    make(folder, ["localhost", "127.0.0.1"], [1], 1)
    return folder / "ca.pem", folder / "dask.pem", folder / "dask.key"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION="1.0", DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED="False",
               DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL="1s", DASK_DISTRIBUTED__WORKER__MEMORY__MONITOR_INTERVAL="1s",
               DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL="5s",
               PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    env.update(extra)
    return env


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 20
    for p in reversed(procs):
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


@contextmanager
def dask_cluster(port: int, workers: int = 2, allowed_failures: int = 1, log_dir: Path | None = None,
                 tls: tuple[Path, Path, Path] | None = None) -> Iterator[str]:
    """``tcp://127.0.0.1:PORT`` of a scheduler with ``workers`` worker processes (each under a
    nanny, which restarts it when it dies), ready; every process ended on exit. ``tls``: (CA,
    certificate, key) of every node: ``tls://127.0.0.1:PORT``, encryption required."""
    address = f"{'tls' if tls else 'tcp'}://127.0.0.1:{port}"
    sec_args = [] if tls is None else ["--tls-ca-file", str(tls[0]), "--tls-cert", str(tls[1]), "--tls-key", str(tls[2])]
    sec_env = {} if tls is None else {"DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True"}
    procs: list[subprocess.Popen] = []
    logs = []

    def start(args: list[str], name: str, **env: str) -> None:
        out = open(log_dir / f"{name}.log", "wb") if log_dir is not None else subprocess.DEVNULL
        if log_dir is not None:
            logs.append(out)
        procs.append(subprocess.Popen([DASK, *args], env=_env(**env), stdout=out, stderr=subprocess.STDOUT,
                                      cwd=str(HERE.parent), start_new_session=True))

    try:
        start(["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", *sec_args]
              + (["--protocol", "tls"] if tls else []), "scheduler",
              DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=str(allowed_failures), **sec_env)
        for k in range(workers):
            start(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                   "--name", f"w{k}", *sec_args], f"worker{k}", **sec_env)
        from distributed import Client

        with Client(address, timeout=120, set_as_default=False, security=_security(tls)) as client:
            client.wait_for_workers(workers, timeout=240)
        yield address
    finally:
        _stop(procs)
        for f in logs:
            f.close()


def _security(tls: tuple[Path, Path, Path] | None):
    if tls is None:
        return None
    from distributed.security import Security

    return Security(tls_ca_file=str(tls[0]), tls_client_cert=str(tls[1]), tls_client_key=str(tls[2]), require_encryption=True)


def worker_pids(address: str, restarting: bool = False) -> list[int]:
    """The pids of the worker processes (not their nannies). ``restarting``: a worker whose
    connection closes while it is asked (one a nanny is restarting) is left out, not an error,
    so the call can poll for a restart to finish."""
    from distributed import Client

    with Client(address, timeout=60, set_as_default=False) as client:
        return sorted(client.run(os.getpid, on_error="ignore" if restarting else "raise").values())


def die_on(item: str) -> str:
    """A task: SIGKILLs the process running it when ``item`` is "poison", else echoes it."""
    if item == "poison":
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return item


def pid_of(item: str) -> int:
    """A task: the pid of the process running it."""
    return os.getpid()


def die_job(item: str, *_limits: object) -> tuple[str, bytes]:
    """A planner-service job (``runtime.service.worker.WorkerJob``'s signature): SIGKILLs the
    process running it when ``item`` is "poison", else (item, its bytes)."""
    return item, die_on(item).encode()


@contextmanager
def dask_processes(address: str, port: int, workers: int = 1) -> Iterator[None]:
    """A new ``dask scheduler`` on ``port`` (after the old one was killed) and ``workers`` new
    ``dask worker`` processes for it; ended on exit."""
    procs: list[subprocess.Popen] = []
    try:
        procs.append(subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                                      env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, cwd=str(HERE.parent),
                                      start_new_session=True))
        for k in range(workers):
            procs.append(subprocess.Popen([DASK, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                                           "--no-dashboard", "--name", f"again{k}"], env=_env(), stdout=subprocess.DEVNULL,
                                          stderr=subprocess.STDOUT, cwd=str(HERE.parent), start_new_session=True))
        yield
    finally:
        _stop(procs)


def scheduler_pid(address: str) -> int:
    from distributed import Client

    with Client(address, timeout=60, set_as_default=False) as client:
        return int(client.run_on_scheduler(os.getpid))
