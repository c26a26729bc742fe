"""The planner service on a Dask cluster beside its local pool (``atugv serve --scheduler``).

Writes its section ``serve_dask`` of bench/RESULTS.md (``bench/results_md.update_section``).

The same service (``PlannerService`` in this process, a client session over loopback TCP)
twice in one run: with its local pool of 2 spawn workers (the baseline, ``worker_nice`` 0) and
with ``scheduler`` = a ``dask scheduler`` and two ``dask worker --nthreads 1`` processes on
127.0.0.1 started here. Per case: the first query alone, then the median of ``--repeats``
one after another; and ``--burst`` queries sent at once (wall time until the last reply).
Ratio = Dask / local. Also the service's start (warm-up) in each mode.

Usage: ``python bench/serve_dask_bench.py [--repeats 7] [--burst 8] [--no-write]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

CASES = [("paper_simulation", "linear"), ("paper_experiment", "linear"), ("door", "ocp")]


def measure(mode: str, address: str | None, repeats: int, burst: int) -> dict[str, Any]:
    from conftest import free_port
    from conftest import scenario_table as table

    from runtime import keys
    from runtime.client import request_plan_bytes, wait_for_service
    from runtime.service.server import PlannerService, ServiceSettings
    from runtime.wire import PlanQuery
    from runtime.zenoh_bridge import open_session, peer_settings

    port = free_port()
    out: dict[str, Any] = {"mode": mode, "cases": []}
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        server = stack.enter_context(open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])))
        client = stack.enter_context(open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])))
        t0 = time.perf_counter()
        settings = ServiceSettings(archive=Path(tmp) / "a.sqlite", workers=2, worker_nice=0, max_queue=max(8, burst),
                                   max_per_client=max(4, burst), scheduler=address)
        stack.enter_context(PlannerService(server, settings))
        out["startup_s"] = time.perf_counter() - t0
        if not wait_for_service(client, 30):
            raise SystemExit("the service's liveliness token never reached the client session")
        for scenario, method in CASES:
            query = PlanQuery(table(scenario), method, 50.0)
            times = []
            for _ in range(repeats + 1):
                t = time.perf_counter()
                request_plan_bytes(client, query, timeout=300)
                times.append(time.perf_counter() - t)
            out["cases"].append({"case": f"{scenario} ({method})", "first_s": times[0], "median_s": statistics.median(times[1:])})
        # a burst: queries at once (get() does not block), until the last reply
        query = PlanQuery(table("paper_simulation"), "linear", 50.0).to_bytes()
        t = time.perf_counter()
        handlers = [client.get(keys.PLANNER_PLAN, payload=query, timeout=300) for _ in range(burst)]
        ok = sum(1 for h in handlers for r in h if r.ok is not None)
        out["burst_s"], out["burst_ok"] = time.perf_counter() - t, ok
    return out


def render(local: dict[str, Any], dask: dict[str, Any], repeats: int, burst: int, load: tuple[float, ...]) -> str:
    import distributed

    lines = [
        "## The planner service on a Dask cluster (`bench/serve_dask_bench.py`)",
        "",
        f"{time.strftime('%Y-%m-%d')}, load average at the start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
        f"(other engineers' work on the same 2 cores), distributed {distributed.__version__}. The same in-process "
        "service and client session over loopback; baseline: its local pool of 2 spawn workers (nice 0); Dask: a "
        "`dask scheduler` and 2 `dask worker --nthreads 1` on 127.0.0.1. Round trip of a plan query (verified plan "
        f"received): the first alone, then the median of {repeats} one after another; a burst of {burst} "
        "paper_simulation (linear) queries sent at once, until the last reply.",
        "",
        "| case | local first (s) | local median (s) | Dask first (s) | Dask median (s) | ratio of medians Dask / local |",
        "|---|---|---|---|---|---|",
    ]
    for a, b in zip(local["cases"], dask["cases"], strict=True):
        lines.append(f"| {a['case']} | {a['first_s']:.3f} | {a['median_s']:.3f} | {b['first_s']:.3f} | {b['median_s']:.3f} | "
                     f"{b['median_s'] / a['median_s']:.2f} |")
    lines.append(f"| burst of {burst} (wall) | — | {local['burst_s']:.3f} ({local['burst_ok']} ok) | — | "
                 f"{dask['burst_s']:.3f} ({dask['burst_ok']} ok) | {dask['burst_s'] / local['burst_s']:.2f} |")
    lines.append(f"| service start (warm-up; Dask: connect and warm a running cluster, its own start not counted) | — | {local['startup_s']:.2f} | — | {dask['startup_s']:.2f} | "
                 f"{dask['startup_s'] / local['startup_s']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="queries after the first, per case (default 7)")
    ap.add_argument("--burst", type=int, default=8, help="queries sent at once (default 8)")
    ap.add_argument("--no-write", action="store_true", help="print, do not update bench/RESULTS.md")
    args = ap.parse_args()
    from conftest import free_port
    from dask_support import dask_cluster

    load = os.getloadavg()
    local = measure("local", None, args.repeats, args.burst)
    print(local, flush=True)
    with dask_cluster(free_port(), workers=2) as address:
        dask = measure("dask", address, args.repeats, args.burst)
    print(dask, flush=True)
    md = render(local, dask, args.repeats, args.burst, load)
    print(md)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "bench"))
        from results_md import update_section

        update_section("serve_dask", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
