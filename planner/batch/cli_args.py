"""The command-line options shared by ``atugv plan`` and ``atugv verify`` for where a batch runs."""

from __future__ import annotations

import argparse
from typing import Any

from planner.settings import BatchSettings


def add_cluster_args(p: argparse.ArgumentParser, what: str) -> None:
    g = p.add_argument_group("where the batch runs (Dask)")
    g.add_argument("--jobs", type=int, default=None, metavar="N",
                   help=f"worker processes of the embedded Dask LocalCluster (127.0.0.1); 1: in this process; default one per CPU, "
                        f"in this process for a batch too small to pay for a cluster's start ({what})")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://127.0.0.1:8786; tls://HOST:PORT with --tls-*; tcp:// beyond loopback only "
                        "with --insecure); its workers need the product installed (default: none, the embedded cluster)")
    g.add_argument("--tls-ca", default=None, metavar="CA.pem", help="CA of the scheduler's and workers' certificates (tls://; default none)")
    g.add_argument("--tls-cert", default=None, metavar="CERT.pem", help="this client's certificate (tls://; default none)")
    g.add_argument("--tls-key", default=None, metavar="KEY.pem", help="its private key (tls://; default none)")
    g.add_argument("--insecure", action="store_true", help="allow a tcp:// scheduler beyond loopback (plans cross the network in the clear)")


def executor_for(args: argparse.Namespace, tasks: int, min_tasks: int, *, short_tasks: bool = False,
                 settings: BatchSettings = BatchSettings()) -> Any:
    """The executor the options ask for (``planner.batch.executor.open_executor``)."""
    from planner.batch.address import tls_from_args
    from planner.batch.engine import open_executor
    from planner.batch.executor import check_jobs
    from planner.errors import BadInput

    check_jobs(args.jobs)
    tls = tls_from_args(args.tls_ca, args.tls_cert, args.tls_key)
    if args.scheduler is None and (tls is not None or args.insecure):
        raise BadInput("--tls-ca/--tls-cert/--tls-key/--insecure: only with --scheduler")
    if args.scheduler is not None and args.jobs is not None:
        raise BadInput("--jobs: sets the embedded cluster's workers; a --scheduler has its own")
    return open_executor(tasks, jobs=args.jobs, scheduler=args.scheduler, tls=tls, insecure=args.insecure,
                         min_tasks=min_tasks, short_tasks=short_tasks, settings=settings)
