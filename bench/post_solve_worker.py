"""One round of the 124-cell door's work after the solve, with the code of another checkout:
``python bench/post_solve_worker.py ROOT CAPTURE.pickle`` prints JSON timings (s) of sampling
(``on_plan_grid``), verification on the arrays (``verify_document``) and the lists of the
returned dict (``samples_as_lists``). Run by bench/scale_bench.py, alternating the baseline's
code with this one's on the same captured trajectory (a pickle of ``_document``'s arguments)."""

from __future__ import annotations

import json
import pickle
import sys
import time


def main() -> int:
    root, capture = sys.argv[1], sys.argv[2]
    sys.path.insert(0, root)
    from planner.threads import pin_environment

    pin_environment()
    import planner.model.trajectory as trajectory

    if not trajectory.__file__.startswith(root):
        raise SystemExit(f"imported {trajectory.__file__}, not the code of {root}")
    from planner.documents.plan_file import build_plan, samples_as_lists
    from planner.verification import verify_document

    with open(capture, "rb") as fh:
        args, _ = pickle.load(fh)
    request, traj, _, rate_hz, solver, status, message, active = args
    out = {}
    t0 = time.perf_counter()
    _, samples = trajectory.on_plan_grid(traj, request.vehicle, rate_hz, request.start.vector())
    out["sampling"] = time.perf_counter() - t0
    doc = build_plan(request, samples, status=status, method="ocp", rate_hz=rate_hz, solver=solver, phases=[],
                     active_constraints=active, message=message, arrays=True)
    t0 = time.perf_counter()
    report = verify_document(doc)
    out["verify"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    samples_as_lists(doc["samples"])
    out["lists"] = time.perf_counter() - t0
    out["passed"] = report.passed
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
