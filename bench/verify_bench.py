"""Benchmark of the plan verifier: plans per second for 10-second seven-cell plans at 50 Hz.

Measures, in one run: ``verify_document`` in process (the checker alone), ``verify_file``
(with JSON parsing), the ``atugv verify`` command with one process and with ``--jobs 2``
(process start and the embedded Dask cluster's start included), and a straightforward baseline of two checks (speed by a
per-sample Python loop, corridor clearance by one shapely call per point) against the
verifier's vectorized versions of the same checks. Medians of several runs; the section
``verify`` of bench/RESULTS.md is replaced.

    .venv/bin/python bench/verify_bench.py [--plans 200] [--runs 5]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_md import update_section  # noqa: E402

from planner.api import Planner  # noqa: E402
from planner.request.parse import load_request  # noqa: E402
from planner.verification import checks as ck  # noqa: E402
from planner.verification import verify_document, verify_file  # noqa: E402
from planner.verification.samples import read_samples  # noqa: E402
from planner.verification.spec import spec_from_plan  # noqa: E402


def make_plan() -> dict:
    req = load_request(ROOT / "configs" / "scenarios" / "paper_simulation.toml")
    doc = Planner().plan(req, method="linear", duration=10.0).plan
    assert len(doc["samples"]["t"]) == 501 and len(doc["samples"]["cells"]) == 7
    return doc


def rate(fn, n: int, runs: int) -> float:
    """Median calls per second of ``fn`` over ``runs`` runs of ``n`` calls."""
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append(n / (time.perf_counter() - t0))
    return statistics.median(out)


# Baseline: the same two checks written the straightforward way --------------------------
def loop_speed(positions: np.ndarray, t: np.ndarray) -> float:
    worst = 0.0
    for k in range(len(t) - 1):  # per sample, per cell
        dt = t[k + 1] - t[k]
        for c in range(positions.shape[1]):
            dx = positions[k + 1, c, 0] - positions[k, c, 0]
            dy = positions[k + 1, c, 1] - positions[k, c, 1]
            worst = max(worst, math.hypot(dx, dy) / dt)
    return worst


def pointwise_corridor(points: np.ndarray, corridor) -> float:
    free = shapely.union_all([shapely.Polygon(v) for v in corridor])
    boundary = free.boundary
    worst = math.inf
    for x, y in points.reshape(-1, 2):  # one shapely call per point
        p = shapely.Point(x, y)
        d = boundary.distance(p)
        worst = min(worst, d if free.contains(p) else -d)
    return worst


def cli_rate(paths_dir: Path, n: int, jobs: int, runs: int) -> float:
    out = []
    cmd = [sys.executable, "-m", "atugv_cli", "verify", str(paths_dir), "--jobs", str(jobs)]
    for _ in range(runs):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        elapsed = time.perf_counter() - t0
        assert proc.returncode == 0, proc.stderr[-1000:]
        out.append(n / elapsed)
    return statistics.median(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plans", type=int, default=200, help="plans per timed run (default 200)")
    ap.add_argument("--runs", type=int, default=5, help="timed runs, median reported (default 5)")
    ap.add_argument("--no-write", action="store_true", help="print only, leave RESULTS.md alone")
    args = ap.parse_args()

    doc = make_plan()
    assert verify_document(doc).passed
    spec = spec_from_plan(doc)
    samples, _ = read_samples(doc, spec)
    dense = ck.dense(samples)
    tol = ck.Tolerances()

    n, runs = args.plans, args.runs
    doc_rate = rate(lambda: verify_document(doc), n, runs)

    # the two baseline checks against the verifier's own vectorized versions (same inputs)
    base_speed = rate(lambda: loop_speed(samples.positions, samples.t), max(5, n // 20), runs)
    vec_speed = rate(lambda: ck.check_speed(spec, samples, tol), n, runs)
    assert math.isclose(loop_speed(samples.positions, samples.t), ck.check_speed(spec, samples, tol).worst, rel_tol=1e-12)
    base_corr = rate(lambda: pointwise_corridor(dense.positions, spec.corridor), max(3, n // 50), runs)
    vec_corr = rate(lambda: ck.check_corridor(spec, dense, tol), n, runs)
    assert abs(pointwise_corridor(dense.positions, spec.corridor) - ck.check_corridor(spec, dense, tol).worst) < 1e-9

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        text = json.dumps(doc)
        for k in range(n):
            (folder / f"plan_{k:04d}.json").write_text(text)
        first = folder / "plan_0000.json"
        file_rate = rate(lambda: verify_file(first), max(20, n // 4), runs)
        cli1 = cli_rate(folder, n, 1, max(3, runs - 2))
        cli2 = cli_rate(folder, n, 2, max(3, runs - 2))
        size_kb = first.stat().st_size / 1024

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    md = "\n".join(
        [
            "## Plan verifier (`bench/verify_bench.py`)",
            "",
            f"10-second seven-cell plans at 50 Hz (501 samples, 7 cells, 12 links, {size_kb:.0f} KiB JSON); "
            f"median of {runs} runs of {n} plans; {cpus} CPUs available; "
            f"{time.strftime('%Y-%m-%d')}, numpy {np.__version__}, shapely {shapely.__version__}.",
            "",
            "| what | plans/s | note |",
            "|---|---:|---|",
            f"| `verify_document` (checker, in process) | {doc_rate:.0f} | all 14 checks, samples + midpoints |",
            f"| `verify_file` (JSON parse + checker) | {file_rate:.0f} | one process |",
            f"| `atugv verify DIR --jobs 1` | {cli1:.0f} | process start included |",
            f"| `atugv verify DIR --jobs 2` | {cli2:.0f} | embedded Dask LocalCluster of 2 workers, start included; x{cli2 / cli1:.2f} vs --jobs 1 |",
            "",
            "Baseline measured in the same run (same plan, same result asserted equal):",
            "",
            "| check | straightforward | vectorized | ratio |",
            "|---|---:|---:|---:|",
            f"| speed (per-sample Python loop) | {base_speed:.1f}/s | {vec_speed:.0f}/s | x{vec_speed / base_speed:.0f} |",
            f"| corridor (one shapely call per point) | {base_corr:.1f}/s | {vec_corr:.0f}/s | x{vec_corr / base_corr:.0f} |",
        ]
    )
    print(md)
    if not args.no_write:
        path = update_section("verify", md)
        print(f"\nwrote section 'verify' of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
