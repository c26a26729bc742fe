"""A map-planning worker for ``bench/map_bench.py``: plans requests with the planner of a given source tree.

``python bench/map_worker.py TREE``: imports ``planner`` from TREE (this tree, or a baseline
commit's tree exported by ``git archive``), then answers each request line on stdin (JSON:
``map`` path, ``start``, ``goal`` translations (m), ``time_limit`` s) with one JSON line:
``outcome`` (solved: a verified plan; infeasible: no corridor or the planner's infeasible;
failed: anything else), ``t_total`` (s, regions and planner), ``t_plan`` (s), ``regions``,
``gap`` (m), ``duration`` (s) and the message. Only the public API of the planner is used
(``request_from_table``, ``Planner.plan``, ``verify_document``), which both trees share.
"""

from __future__ import annotations

import json
import sys
import time


def main() -> int:
    sys.path.insert(0, sys.argv[1])
    from planner.api import Planner
    from planner.documents.plan_file import PlanStatus
    from planner.errors import AtugvError, Infeasible
    from planner.request.parse import request_from_table
    from planner.verification import verify_document

    planner = Planner()
    for line in sys.stdin:
        case = json.loads(line)
        out: dict = {}
        t0 = time.perf_counter()
        try:
            req = request_from_table({"vehicle": "four_cell", "map": case["map"], "start": {"d": case["start"]},
                                      "goal": {"d": case["goal"]}})
            out["regions"] = len(req.corridor)
            out["gap"] = (req.map_info or {}).get("bottleneck", {}).get("width")
            t1 = time.perf_counter()
            res = planner.plan(req, time_limit_s=case["time_limit"])
            out["t_plan"] = time.perf_counter() - t1
            if res.status is PlanStatus.OPTIMAL and res.plan is not None and verify_document(res.plan, req).passed:
                out.update(outcome="solved", duration=res.plan["duration"])
            elif res.status is PlanStatus.INFEASIBLE:
                out.update(outcome="infeasible", message=res.message)
            else:
                out.update(outcome="failed", message=res.message)
        except Infeasible as exc:
            out.update(outcome="infeasible", message=str(exc))
        except AtugvError as exc:
            out.update(outcome="failed", message=f"{type(exc).__name__}: {exc}")
        out["t_total"] = time.perf_counter() - t0
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
