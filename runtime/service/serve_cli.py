"""``atugv serve``: the planner service as a command."""

from __future__ import annotations

import threading
from typing import Any

from runtime.service.server import PlannerService, ServiceSettings
from runtime.termination import sleep_unless, stop_on_signals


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
            # the handlers before the ready line: a SIGTERM sent as soon as it is read stops cleanly
            # (it ended serve with -15 in 3 of 8 runs of test_serve_stops_at_once_even_when_a_worker_cannot_exit_by_itself)
            with stop_on_signals(stop):
                print(f"atugv serve: ready ({where}, archive {settings.archive}, "
                      f"max request {settings.max_request_bytes} bytes, max solve {settings.max_solve_s:g} s, "
                      f"pids {sorted(service.worker_pids)})", file=sys.stderr, flush=True)
                while not sleep_unless(stop, 0.5):
                    pass
    print("atugv serve: stopped", file=sys.stderr, flush=True)
    return 0



__all__ = ["run_serve"]
