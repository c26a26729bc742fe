"""Fleet-scale benchmark: plan I/O, then batches of plans verified and requests planned in this
process, on the embedded LocalCluster with 1 and 2 workers, and through a ``dask scheduler`` with
two ``dask worker`` processes on 127.0.0.1. Writes the section ``scale`` of bench/RESULTS.md.

    .venv/bin/python bench/scale_bench.py [--quick] [--plans 1000] [--requests 100] [--no-write]

Plan I/O beside the previous code path in the same run: reading + verifying a door plan (the
old path: ``json.loads`` then the checks on lists), writing it (old: ``json.dumps``), and the
124-cell scaled door's document, verification and file (full run only). Batches go through the
real command line (``atugv verify DIR``, ``atugv plan DIR -o OUT``), start-up included; the
per-task overhead of Dask is the difference per task between a one-worker cluster and this
process on the same tasks, start-up excluded. The load average is printed: on a shared machine
the speed-ups are not those of an idle one.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))

from planner.threads import pin_environment  # noqa: E402

pin_environment()

from results_md import update_section  # noqa: E402

ATUGV = str(Path(sys.executable).parent / "atugv")


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def median_rate(fn, n: int, runs: int, clock=time.perf_counter) -> float:
    out = []
    for _ in range(runs):
        t0 = clock()
        for _ in range(n):
            fn()
        out.append(n / max(clock() - t0, 1e-9))
    return statistics.median(out)


MEASURED: dict[str, float] = {}
BASELINE: Path | None = None  # --baseline: another checkout whose post-solve code is timed beside this one


def io_section(door: Path, full: bool, runs: int) -> list[str]:
    import numpy as np

    from planner.atomic import write_json_atomic
    from planner.documents.plan_document import read_plan
    from planner.documents.plan_file import write_plan
    from planner.verification import verify_document, verify_file

    table = json.loads(door.read_bytes())
    size = door.stat().st_size / 1e6
    out_dir = Path(tempfile.mkdtemp(prefix="atugv-io-"))
    binary = write_plan(out_dir / "door.msgpack", table)
    rows = []
    for label, fn, n in [
        ("read + verify (`verify_file`)", lambda: verify_file(door), 40),
        ("read + verify, previous path (`json.loads`, checks on lists)", lambda: verify_document(json.loads(door.read_bytes())), 15),
        ("read (`read_plan`, the typed document)", lambda: read_plan(door), 40),
        ("write (`write_plan`: msgspec, temporary file, fsync, rename)", lambda: write_plan(out_dir / "w.json", table), 40),
        ("write, previous path (`json.dumps`, same atomic write)", lambda: write_json_atomic(out_dir / "o.json", table), 15),
        ("binary sibling: read + verify (`verify_file` of the `.msgpack`)", lambda: verify_file(binary), 40),
        ("binary sibling: read (`read_plan`)", lambda: read_plan(binary), 40),
        ("binary sibling: write (`write_plan` to `.msgpack`)", lambda: write_plan(out_dir / "w.msgpack", table), 40),
    ]:
        wall = median_rate(fn, n, runs)
        cpu = median_rate(fn, n, runs, time.process_time)
        MEASURED.setdefault("verify_cpu_s", 1.0 / cpu)
        MEASURED.setdefault(f"rate {label}", wall)
        MEASURED.setdefault(f"cpu rate {label}", cpu)
        rows.append(f"| {label} | {wall:.0f} | {cpu:.0f} |")
    lines = [f"Door plan: {size:.2f} MB of JSON ({binary.stat().st_size / 1e6:.2f} MB as the binary sibling), {len(table['samples']['t'])} "
             f"samples, 7 cells; median of {runs} runs.", "",
             "| plan I/O | per second (wall) | per second of one core's CPU time |", "|---|---:|---:|", *rows]
    if full:
        lines += ["", *big_plan(out_dir, np)]
        if BASELINE is not None:
            lines += ["", *baseline_rounds(out_dir, BASELINE, 3)]
            lines += ["", *file_rounds(out_dir, BASELINE, door, 3)]
    import shutil

    shutil.rmtree(out_dir, ignore_errors=True)
    return lines


def _big_files(out_dir: Path, doc: dict, arrays_doc: dict) -> tuple[float, ...]:
    """The 124-cell plan written and read + verified (s), as JSON and as the binary sibling (from
    the planner's arrays and from the returned dict's lists); the sizes (MB)."""
    from planner.documents.plan_document import read_plan
    from planner.documents.plan_file import write_plan
    from planner.verification import verify_file

    path = out_dir / "big.json"
    t0 = time.perf_counter()
    write_plan(path, doc)
    t_write = time.perf_counter() - t0
    size = path.stat().st_size / 1e6
    t0 = time.perf_counter()
    rep = verify_file(path)
    t_read = time.perf_counter() - t0
    path.unlink()
    bpath = out_dir / "big.msgpack"
    t0 = time.perf_counter()
    write_plan(bpath, arrays_doc)  # as the planner has it before the lists: the binary writer takes the arrays
    t_bwrite = time.perf_counter() - t0
    t0 = time.perf_counter()
    write_plan(bpath, doc)  # from the returned dict's lists
    t_bwrite_lists = time.perf_counter() - t0
    bsize = bpath.stat().st_size / 1e6
    t0 = time.perf_counter()
    brep = verify_file(bpath)
    t_bread = time.perf_counter() - t0
    t0 = time.perf_counter()
    read_plan(bpath)
    t_bplan = time.perf_counter() - t0
    bpath.unlink()
    assert rep.passed and brep.passed
    return size, t_write, t_read, bsize, t_bwrite, t_bwrite_lists, t_bread, t_bplan


def _json_costs(doc: dict) -> tuple[int, float, float]:
    """How many numbers the samples hold, and the time (s) to encode them as JSON and only to
    scan that JSON (nothing decoded)."""
    import msgspec

    from planner.documents.plan_file import paused_gc

    arrays = [a for v in samples_arrays(doc) for a in v]
    floats = sum(len(a) * (len(a[0]) if a and isinstance(a[0], (list, tuple)) else 1) for a in arrays)
    with paused_gc():
        t0 = time.perf_counter()
        data = msgspec.json.encode(doc["samples"])
        t_encode = time.perf_counter() - t0
        t0 = time.perf_counter()
        msgspec.json.decode(data, type=msgspec.Raw)
        t_scan = time.perf_counter() - t0
    return floats, t_encode, t_scan


def big_plan(out_dir: Path, np) -> list[str]:
    """The 124-cell scaled door: document + verification in the planner (new: on arrays; old: on
    lists), then the file written and read + verified."""
    from plan_bench import scaled_door

    import planner.solvers.solve as solve
    from planner.api import Planner
    from planner.documents.plan_file import samples_as_lists
    from planner.model.vehicle import subdivided_vehicle
    from planner.request.parse import request_from_table
    from planner.verification import verify_document

    times: dict[str, float] = {}

    def timed(name, fn):
        def wrap(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                times[name] = times.get(name, 0.0) + time.perf_counter() - t0
        return wrap

    request = request_from_table(scaled_door(subdivided_vehicle(5)))
    orig_document = solve._document
    captured: list[tuple] = []

    def capture(*a, **k):
        captured.append((a, k))
        return orig_document(*a, **k)

    solve._document = capture
    orig = (solve.on_plan_grid, solve.build_plan)
    built: list[dict] = []

    def keep(*a, **k):
        out = orig[1](*a, **k)
        built.append({**out, "samples": dict(out["samples"])})  # its arrays, before Planner.plan makes them lists
        return out

    solve.on_plan_grid = timed("sampling", solve.on_plan_grid)
    solve.build_plan = timed("document", keep)
    import planner.api as api

    api.samples_as_lists = timed("lists", api.samples_as_lists)  # Planner.plan's lists for the returned dict
    import planner.verification as pv

    pv_orig = pv.verify_document
    pv.verify_document = timed("verify", pv.verify_document)
    t0 = time.perf_counter()
    result = Planner().plan(request, time_limit_s=120.0)
    total = time.perf_counter() - t0
    solve.on_plan_grid, solve.build_plan = orig[0], orig[1]
    solve._document = orig_document
    import pickle

    with open(out_dir / "capture.pickle", "wb") as fh:
        pickle.dump(captured[-1], fh)
    api.samples_as_lists = samples_as_lists
    pv.verify_document = pv_orig
    doc = result.plan
    assert doc is not None, result.message
    arrays_doc = {**next(b for b in built if b["id"] == doc["id"]), "verification": doc.get("verification"), "status": doc["status"], "message": doc["message"]}
    n = len(doc["samples"]["t"])
    t0 = time.perf_counter()
    old = verify_document(doc)  # the previous path: the checks on the document's lists
    old_verify = time.perf_counter() - t0
    assert old.passed
    size, t_write, t_read, bsize, t_bwrite, t_bwrite_lists, t_bread, t_bplan = _big_files(out_dir, doc, arrays_doc)
    MEASURED.update(big_json=t_write + t_read, big_binary=t_bwrite + t_bread, big_verify=times.get("verify", 0),
                    big_lists=times.get("lists", 0), big_binary_lists=t_bwrite_lists)
    floats, t_encode, t_scan = _json_costs(doc)
    after = times.get("sampling", 0) + times.get("document", 0) + times.get("verify", 0) + times.get("lists", 0)
    return [f"124-cell scaled door ({n} samples, {size:.0f} MB of JSON): `Planner.plan` {total:.1f} s, of which after the solve "
            f"{after:.1f} s: sampling {times.get('sampling', 0):.2f} s, verification on arrays {times.get('verify', 0):.2f} s "
            f"(the same checks on the returned lists: {old_verify:.2f} s), lists for the returned dict {times.get('lists', 0):.2f} s. "
            f"The file: written in {t_write:.1f} s, read + verified in {t_read:.1f} s.", "",
            f"What JSON itself costs here ({floats / 1e6:.1f} M numbers in the samples, {size * 1e6 / max(floats, 1):.1f} bytes each): "
            f"lists from the arrays {times.get('lists', 0):.2f} s (above) + encoding them {t_encode:.2f} s is "
            f"{times.get('lists', 0) + t_encode:.1f} s before a byte is written; only scanning the bytes (msgspec, nothing "
            f"decoded) {t_scan:.2f} s. The same numbers as raw float64: {floats * 8 / 1e6:.0f} MB.", "",
            f"The binary sibling (`.msgpack`, {bsize:.0f} MB): written in {t_bwrite:.2f} s from the planner's arrays "
            f"({t_bwrite_lists:.2f} s from the returned dict's lists), read + verified in {t_bread:.2f} s "
            f"(write + read/verify {t_bwrite + t_bread:.2f} s against JSON's {t_write + t_read:.1f} s); `read_plan` of it "
            f"(the typed document, arrays inside) {t_bplan:.2f} s."]


def samples_arrays(doc) -> list[list]:
    """The sample tables of a plan dict: its lists of rows."""
    s = doc["samples"]
    return [[s["t"], s["q"]], *([*s[k].values()] for k in ("cells", "cell_velocity", "cell_acceleration", "elbows", "elbow_rates"))]


def baseline_rounds(out_dir: Path, baseline: Path, rounds: int) -> list[str]:
    """The work after the solve with ``baseline``'s code and this one's, taking turns, on the
    trajectory ``big_plan`` captured: medians of ``rounds`` each."""
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for _ in range(rounds):
        for name, root in (("baseline", baseline), ("this", ROOT)):
            proc = subprocess.run([sys.executable, str(ROOT / "bench" / "post_solve_worker.py"), str(root), str(out_dir / "capture.pickle")],
                                  capture_output=True, text=True, check=True)
            runs[name].append(json.loads(proc.stdout.splitlines()[-1]))
    med = {n: {k: statistics.median(r[k] for r in rs) for k in ("sampling", "verify", "lists")} for n, rs in runs.items()}
    ok = all(r["passed"] for rs in runs.values() for r in rs)
    rows = [f"| {k} | {med['baseline'][k]:.2f} | {med['this'][k]:.2f} | x{med['baseline'][k] / med['this'][k]:.2f} |"
            for k in ("sampling", "verify", "lists")]
    commit = subprocess.run(["git", "-C", str(baseline), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True).stdout.strip()
    return [f"After the solve, the 124-cell door's trajectory (captured above) with the code of `{commit}` ({baseline}) and this "
            f"code, taking turns, {rounds} rounds each, fresh processes (median s; every verification {'passed' if ok else 'NOT all passed'}):",
            "", "| work | baseline s | this s | speed-up |", "|---|---:|---:|---:|", *rows]


def file_rounds(out_dir: Path, baseline: Path, door: Path, rounds: int) -> list[str]:
    """The 124-cell door's file written (from the planner's arrays) and read + verified, as JSON
    and as the binary sibling, and the door plan's read + verify rate, with ``baseline``'s code
    and this one's, taking turns in fresh processes (bench/verify_file_worker.py): medians."""
    worker = str(ROOT / "bench" / "verify_file_worker.py")
    big: dict[tuple[str, str], list[dict]] = {}
    door_runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    loads = []
    for _ in range(rounds):
        for name, root in (("baseline", baseline), ("this", ROOT)):
            for fmt in ("json", "msgpack"):
                proc = subprocess.run([sys.executable, worker, str(root), "big", str(out_dir / "capture.pickle"), fmt, str(out_dir)],
                                      capture_output=True, text=True, check=True)
                big.setdefault((name, fmt), []).append(json.loads(proc.stdout.splitlines()[-1]))
            proc = subprocess.run([sys.executable, worker, str(root), "door", str(door)], capture_output=True, text=True, check=True)
            door_runs[name].append(json.loads(proc.stdout.splitlines()[-1]))
            loads.append(os.getloadavg()[0])

    def med(name: str, fmt: str, key: str) -> float:
        return statistics.median(r[key] for r in big[(name, fmt)])

    ok = all(r["passed"] for rs in big.values() for r in rs)
    rows = []
    for fmt, label in (("json", "JSON"), ("msgpack", "binary sibling (`.msgpack`)")):
        for key, what in (("write", "written (`write_plan`, from the arrays)"), ("read_verify", "read + verified (`verify_file`)")):
            b, t = med("baseline", fmt, key), med("this", fmt, key)
            rows.append(f"| {label}: {what} | {b:.2f} | {t:.2f} | x{b / t:.2f} |")
        b = med("baseline", fmt, "write") + med("baseline", fmt, "read_verify")
        t = med("this", fmt, "write") + med("this", fmt, "read_verify")
        MEASURED[f"big_{fmt}_rounds"] = t
        rows.append(f"| **{label}: written + read/verified** | {b:.2f} | **{t:.2f}** | x{b / t:.2f} |")
    for key, what in (("cpu_median", "per second of CPU time"), ("wall_median", "per second (wall)")):
        b = statistics.median(r[key] for r in door_runs["baseline"])
        t = statistics.median(r[key] for r in door_runs["this"])
        MEASURED[f"door_{key}"] = (b, t)
        rows.append(f"| door plan read + verified (`verify_file`), {what} | {b:.0f} | {t:.0f} | x{t / b:.2f} |")
    commit = subprocess.run(["git", "-C", str(baseline), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True).stdout.strip()
    return [f"Plan files with the code of `{commit}` ({baseline}) and this code, taking turns, {rounds} rounds, fresh processes "
            f"(bench/verify_file_worker.py; median; the 124-cell file read right after it was written, from the page cache; "
            f"every verification {'passed' if ok else 'NOT all passed'}; 1-minute load average during the rounds "
            f"{min(loads):.1f}-{max(loads):.1f} on 2 CPUs):",
            "", "| 124-cell door (s) / door plan (per second) | baseline | this | speed-up |", "|---|---:|---:|---:|", *rows]


def targets() -> list[str]:
    """Issue 24's targets against this run's numbers, met or not, said plainly."""
    m = MEASURED
    rv = m.get("cpu rate read + verify (`verify_file`)", 0.0)
    w = m.get("rate write (`write_plan`: msgspec, temporary file, fsync, rename)", 0.0)
    out = ["Targets (issue 24) against this run:", "",
           f"* door plan read + verified >= 50 per second per core: {rv:.0f} per second of one core's CPU time "
           f"({'met' if rv >= 50 else 'not met'});",
           f"* door plan written >= 50 per second: {w:.0f} ({'met' if w >= 50 else 'not met'});"]
    if "big_json_rounds" in m:
        js, bi = m["big_json_rounds"], m["big_msgpack_rounds"]
        out.append(f"* 124-cell door written + read/verified <= 2 s (medians of the rounds above, written from the planner's arrays): "
                   f"{js:.1f} s as JSON, {bi:.2f} s as the binary sibling ({'met' if min(js, bi) <= 2 else 'not met'}"
                   f"{' by the binary sibling only: JSON cannot get there, its numbers alone take longer to encode and scan' if bi <= 2 < js else ''}); "
                   f"`atugv plan -o X.msgpack` writes from the planner's arrays too (`Planner.plan(sample_arrays=True)`); from "
                   f"a plan's lists (`-o X.json` has `Planner.plan` make them: {m['big_lists']:.1f} s in the run above) the binary "
                   f"is written in {m['big_binary_lists']:.1f} s;")
    elif "big_json" in m:
        out.append(f"* 124-cell door written + read/verified <= 2 s: {m['big_json']:.1f} s as JSON, {m['big_binary']:.1f} s as the "
                   f"binary sibling ({'met' if min(m['big_json'], m['big_binary']) <= 2 else 'not met'}; the verification alone, "
                   f"on the planner's arrays, took {m['big_verify']:.1f} s);")
    if "door_cpu_median" in m:
        b, t = m["door_cpu_median"]
        out.append(f"* door plan read + verify per second, not to regress: {t:.0f} per second of CPU time against the baseline's {b:.0f} "
                   f"in the same rounds ({'no regression' if t >= 0.97 * b else 'REGRESSED'});")
    for what in ("verify", "plan"):
        if f"{what} jobs2 wall" in m:
            wall, cpu, ld = m[f"{what} jobs2 wall"], m[f"{what} jobs2 cpu"], m[f"{what} jobs2 load"]
            out.append(f"* `{what}` with `--jobs 2` >= 1.6x `--jobs 1`: x{wall:.2f} by wall time "
                       f"({'met' if wall >= 1.6 else 'not met'}) at a load average of {ld:.1f} on 2 CPUs; by CPU time x{cpu:.2f} "
                       f"(the speed-up two idle cores would give; not measured as such)"
                       + (";" if what == "verify" else "."))
    return out


def make_plans(folder: Path, door: Path, n: int) -> None:
    folder.mkdir(parents=True)
    for k in range(n):  # hard links: n distinct files, one copy on disk
        os.link(door, folder / f"plan_{k:04d}.json")


def make_requests(folder: Path, n: int) -> None:
    from scenario_family import DEFAULT_SEED, family

    folder.mkdir(parents=True)
    k, seed = 0, DEFAULT_SEED
    while k < n:
        for _, table in family(seed):
            if k >= n:
                break
            (folder / f"req_{k:03d}.json").write_text(json.dumps(table))
            k += 1
        seed += 1


def children_cpu() -> float:
    """CPU seconds (user + system) of this process's waited-for children and theirs."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def cli(args: list[str], report: Path) -> tuple[float, float, dict]:
    """(wall s, CPU s of the command and the processes it started, report)."""
    c0, t0 = children_cpu(), time.perf_counter()
    proc = subprocess.run([ATUGV, *args, "--report", str(report)], cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1) or not report.exists():
        raise RuntimeError(f"{args}: exit {proc.returncode}: {proc.stderr[-800:]}")
    return wall, children_cpu() - c0, json.loads(report.read_text())


def overhead_per_task(door: Path, n: int) -> tuple[float, float, float]:
    """(in process s/task, one-worker LocalCluster s/task, cluster start s) on ``n`` verifications."""
    from planner.batch.dask_executor import SATURATION_SHORT, DaskExecutor
    from planner.batch.executor import InProcess
    from planner.batch.tasks import VerifyJob, verify_task

    jobs = [VerifyJob(str(door))] * n
    t0 = time.perf_counter()
    list(InProcess().run(verify_task, jobs))
    local = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    with DaskExecutor.local(1, saturation=SATURATION_SHORT) as ex:  # as atugv verify's
        start = time.perf_counter() - t0
        list(ex.run(verify_task, jobs[:4]))  # warm: imports on the worker
        t1 = time.perf_counter()
        list(ex.run(verify_task, jobs))
        dask = (time.perf_counter() - t1) / n
    return local, dask, start


def estimate(verify_s: float, plan_s: float, plan_bytes: int, overhead_s: float) -> list[str]:
    """Where the bottleneck moves at 10 and 100 machines, from this run's numbers (assumptions:
    docs/verification.md, "Where the bottleneck moves")."""
    sched_s = 1e-3  # the scheduler's cost of a task: Dask's documented ~1 ms (the measured overhead is latency, not its CPU)
    link = {"1 GbE": 125e6, "10 GbE": 1.25e9}
    rows = ["| machines (2 workers each) | job | workers' demand /s | client link: plans/s (1 GbE / 10 GbE) | scheduler: tasks/s | bottleneck |",
            "|---:|---|---:|---:|---:|---|"]
    for m in (1, 10, 100):
        w = 2 * m
        for job, t in (("verify", verify_s), ("plan", plan_s)):
            demand = w / t
            nets = [v / plan_bytes for v in link.values()]
            cap = {"workers": demand, "1 GbE link": nets[0], "scheduler": 1 / sched_s}
            neck = min(cap, key=lambda k: cap[k])
            rows.append(f"| {m} | {job} | {demand:.0f} | {nets[0]:.0f} / {nets[1]:.0f} | {1 / sched_s:.0f} | {neck} |")
    return ["Estimate from these numbers (plans travel with their tasks; per-task CPU: verification "
            f"{1e3 * verify_s:.1f} ms, a plan {plan_s:.2f} s on a worker; {plan_bytes / 1e6:.2f} MB per plan on the network; "
            f"scheduler {1e3 * sched_s:.2f} ms per task, Dask's figure; the overhead measured below is a task's latency):", "", *rows]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 plans, 10 requests, no 124-cell plan (a CI-like check)")
    ap.add_argument("--plans", type=int, default=None, help="plans verified per configuration (default 1000; quick 100)")
    ap.add_argument("--requests", type=int, default=None, help="requests planned per configuration (default 100; quick 10)")
    ap.add_argument("--runs", type=int, default=3, help="runs of the I/O timings (median)")
    ap.add_argument("--no-write", action="store_true", help="print only, leave RESULTS.md alone")
    ap.add_argument("--baseline", type=Path, help="a checkout (e.g. /work/main) whose sampling, verification and lists are timed beside these")
    args = ap.parse_args()
    global BASELINE
    BASELINE = args.baseline
    n_plans = args.plans or (100 if args.quick else 1000)
    n_req = args.requests or (10 if args.quick else 100)
    t_start, load_start = time.time(), load()

    from conftest import free_port
    from dask_support import dask_cluster

    from planner.batch.executor import cpu_count

    tmp = Path(tempfile.mkdtemp(prefix="atugv-scale-"))
    door = tmp / "door.json"
    subprocess.run([ATUGV, "plan", "door", "-o", str(door), "--time-limit", "120"], cwd=ROOT, check=True, capture_output=True)
    lines = ["## Fleet scale (`bench/scale_bench.py`)", ""]
    lines += io_section(door, not args.quick, args.runs)
    print("\n".join(lines), flush=True)

    make_plans(tmp / "plans", door, n_plans)
    make_requests(tmp / "req", n_req)
    local_s, dask_s, start_s = overhead_per_task(door, min(n_plans, 200))
    rows = []
    base = base_cpu = 1.0
    with dask_cluster(free_port(), workers=2, log_dir=tmp) as address:
        jobs2 = {"verify": "2 processes forked from this one (`--jobs 2`)", "plan": "LocalCluster, 2 workers (`--jobs 2`)"}
        for what, argv, n in (("verify", ["verify", str(tmp / "plans")], n_plans), ("plan", ["plan", str(tmp / "req")], n_req)):
            configs = [("in this process (`--jobs 1`)", ["--jobs", "1"]), (jobs2[what], ["--jobs", "2"]),
                       ("scheduler + 2 `dask worker` processes (`--scheduler`)", ["--scheduler", address])]
            for label, extra in configs:
                out = ["-o", str(tmp / f"out_{len(rows)}")] if what == "plan" else []
                wall, cpu, rep = cli([*argv, *out, *extra], tmp / f"rep_{len(rows)}.json")
                s = rep["summary"]
                ok = s["passed"] if what == "verify" else s["planned"] + s["skipped"]
                if extra == ["--jobs", "1"]:
                    base, base_cpu = wall, cpu
                elif extra == ["--jobs", "2"]:
                    MEASURED[f"{what} jobs2 wall"] = base / wall
                    MEASURED[f"{what} jobs2 cpu"] = 2 * base_cpu / cpu
                    MEASURED[f"{what} jobs2 load"] = os.getloadavg()[0]
                # CPU-based: the wall time two idle cores would need for this CPU, split evenly
                by_cpu = "" if "--scheduler" in extra else f"x{base_cpu / (cpu / (1 if extra == ['--jobs', '1'] else 2)):.2f}"
                rows.append(f"| {what} {n} | {label} | {wall:.1f} | {n / wall:.1f} | x{base / wall:.2f} | {cpu:.1f} | {by_cpu or '-'} "
                            f"| {ok}/{n} | {load().split()[0]} |")
                print(rows[-1], flush=True)
    size = door.stat().st_size
    planned = json.loads((tmp / "rep_3.json").read_text())["requests"]
    plan_s = statistics.median([r["worker_s"] for r in planned if r["status"] == "planned"] or [0.5])
    lines += ["", *estimate(MEASURED["verify_cpu_s"], plan_s, size, dask_s - local_s)]
    lines += ["", *targets()]
    lines += ["", f"Batches through the command line (start-up included), {n_plans} door plans (hard links to one {size / 1e6:.2f} MB "
              f"file) and {n_req} generated requests (bench/scenario_family.py, default planner); {cpu_count()} CPUs.", "",
              "CPU s: the command's and its worker processes' (not those of `dask worker`s started beside it, hence no figure for "
              "`--scheduler`); CPU-based speed-up: this process's CPU s over half the CPU s of two workers (what two idle cores "
              "would give if the work split evenly); load: the 1-minute load average after the row.", "",
              "| batch | where | wall s | per second | speed-up vs this process | CPU s | CPU-based speed-up | ok | load |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|", *rows, "",
              f"Dask per task (verification of the door plan, {min(n_plans, 200)} tasks, start-up excluded): {1e3 * local_s:.1f} ms in "
              f"this process, {1e3 * dask_s:.1f} ms on a one-worker LocalCluster: {1e3 * (dask_s - local_s):.1f} ms of overhead per "
              f"task (scheduling, the report's way back); the cluster started in {start_s:.1f} s. Bytes per task on the network "
              f"with `--scheduler`: the plan file, {size / 1e6:.2f} MB out, its report (~4 kB) back; a planned door: the request "
              f"(~2 kB, ~190 kB with a map grid) out, the plan ({size / 1e6:.2f} MB) back.",
              "", f"Load average (1, 5, 15 min) at start {load_start}, at end {load()}; {time.strftime('%Y-%m-%d %H:%M')}; "
              f"benchmark wall time {(time.time() - t_start) / 60:.1f} min."]
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)
    md = "\n".join(lines)
    print(md)
    if not args.no_write:
        print(f"\nwrote section 'scale' of {update_section('scale', md)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
