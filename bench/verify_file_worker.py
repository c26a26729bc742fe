"""One round of plan-file I/O with the code of a checkout, in a fresh process (run by
bench/scale_bench.py, alternating the baseline's code with this one's):

    python bench/verify_file_worker.py ROOT big CAPTURE.pickle FORMAT DIR   # FORMAT: json | msgpack
    python bench/verify_file_worker.py ROOT door PLAN.json

``big``: the 124-cell door's plan document rebuilt from the captured trajectory (sampling,
``build_plan`` on arrays, its verification recorded), written with ``write_plan`` to
DIR/big.FORMAT from the arrays, then read + verified with ``verify_file`` (the file just written,
in the page cache); prints JSON timings (s). ``door``: ``verify_file`` of the door plan, 5 runs
of 40; prints the median and best per second of CPU time and of wall time.
"""

from __future__ import annotations

import json
import pickle
import statistics
import sys
import time
from pathlib import Path


def big(capture: str, fmt: str, out_dir: Path) -> dict:
    import planner.model.trajectory as trajectory
    from planner.documents.plan_file import build_plan, write_plan
    from planner.verdict import apply_verdict
    from planner.verification import verify_document, verify_file

    with open(capture, "rb") as fh:
        args, _ = pickle.load(fh)
    request, traj, _, rate_hz, solver, status, message, active = args
    _, samples = trajectory.on_plan_grid(traj, request.vehicle, rate_hz, request.start.vector())
    doc = build_plan(request, samples, status=status, method="ocp", rate_hz=rate_hz, solver=solver, phases=[],
                     active_constraints=active, message=message, arrays=True)
    apply_verdict(doc, verify_document(doc))
    path = out_dir / f"big.{fmt}"
    t0 = time.perf_counter()
    write_plan(path, doc)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = verify_file(path)
    t_read = time.perf_counter() - t0
    size = path.stat().st_size
    path.unlink()
    return {"write": t_write, "read_verify": t_read, "passed": report.passed, "bytes": size}


def door(plan: str) -> dict:
    from planner.verification import verify_file

    assert verify_file(plan).passed
    cpu, wall = [], []
    for _ in range(5):
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(40):
            verify_file(plan)
        cpu.append(40 / (time.process_time() - c0))
        wall.append(40 / (time.perf_counter() - w0))
    return {"cpu_median": statistics.median(cpu), "cpu_best": max(cpu), "wall_median": statistics.median(wall), "wall_best": max(wall)}


def main() -> int:
    root, mode, *rest = sys.argv[1:]
    sys.path.insert(0, root)
    from planner.threads import pin_environment

    pin_environment()
    import planner.verification as pv

    if not pv.__file__.startswith(root):
        raise SystemExit(f"imported {pv.__file__}, not the code of {root}")
    out = big(rest[0], rest[1], Path(rest[2])) if mode == "big" else door(rest[0])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
