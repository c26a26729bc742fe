"""``atugv serve``: the planner service as a command."""

from __future__ import annotations

import threading
from typing import Any

from runtime.service.server import PlannerService, ServiceSettings
from runtime.termination import wait_for_termination


def run_serve(args: Any) -> int:
    """``atugv serve [--archive PATH.sqlite] [--workers N | --scheduler ADDRESS] [--max-request-bytes N]
    [--max-solve-s S]``: serve until SIGTERM/Ctrl-C. A refused ``--scheduler`` address is a
    ``BadInput`` before any Zenoh session is opened."""
    import sys

    from planner.batch.address import tls_from_args
    from runtime.zenoh_bridge import open_session, settings_from_args

    d = ServiceSettings()
    scheduler = getattr(args, "scheduler", d.scheduler)
    settings = ServiceSettings(
        archive=args.archive or d.archive, workers=args.workers, scheduler=scheduler,
        scheduler_tls=tls_from_args(getattr(args, "tls_ca", None), getattr(args, "tls_cert", None), getattr(args, "tls_key", None)),
        scheduler_insecure=bool(getattr(args, "insecure", False)) and scheduler is not None,
        **{name: getattr(args, name, getattr(d, name)) for name in (
            "max_request_bytes", "max_solve_s", "max_queue", "max_per_client", "max_reply_bytes", "worker_memory_mb",
            "worker_nice", "archive_max_rows", "archive_max_bytes", "maps")},
    )
    zsettings = settings_from_args(args)
    stop = threading.Event()
    with open_session(zsettings) as session:
        with PlannerService(session, settings) as service:
            where = service.cluster.where if service.cluster is not None else f"{settings.workers} workers"
            print(f"atugv serve: ready ({where}, archive {settings.archive}, "
                  f"max request {settings.max_request_bytes} bytes, max solve {settings.max_solve_s:g} s, "
                  f"pids {sorted(service.worker_pids)})", file=sys.stderr, flush=True)
            wait_for_termination(stop)
    print("atugv serve: stopped", file=sys.stderr, flush=True)
    return 0



__all__ = ["run_serve"]
