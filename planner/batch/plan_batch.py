"""``atugv plan REQUEST... -o DIR``: many requests planned, each plan written as it finishes.

Requests are files, folders (their ``*.toml`` and ``*.json`` requests, recursively) and globs,
or shipped scenario names; each gives ``DIR/<name>.json``. A request whose verified plan is
already there is skipped: the file reads as a plan, its id is the hash of its own request and
samples (not edited since), its request and sample rate are the ones asked, and the
independent verifier passes it now. A bad request is reported and the others go on. Only this
process writes (atomically); the workers return the plans' bytes.
"""

from __future__ import annotations

import glob
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator

from planner.batch.tasks import PlanJob, PlanOutcome, PlanStatusKind, plan_task
from planner.errors import AtugvError, BadInput, one_line

BATCH_SCHEMA = "atugv.plan-batch/1"
_GLOB_CHARS = set("*?[")
_REQUEST_SUFFIXES = (".toml", ".json")


@dataclass(frozen=True)
class Entry:
    """One request of the batch: where it came from and the plan file it gives."""

    name: str
    source: str
    output: Path


def expand_requests(args: list[str]) -> list[tuple[str, Path | None]]:
    """(argument as given, file) per request, in order, without duplicates; a name that is no
    file is a shipped scenario (file None here, resolved by ``load_request``'s caller). JSON
    files in a folder that are atugv documents (plans, reports: a ``schema`` key) are skipped."""
    out: list[tuple[str, Path | None]] = []
    seen: set[Path] = set()
    for arg in args:
        path = Path(arg)
        if path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.suffix in _REQUEST_SUFFIXES and p.is_file() and not _is_document(p))
            if not found:
                raise BadInput(f"request folder '{arg}': no requests (*.toml, *.json) in it")
        elif path.is_file():
            found = [path]
        elif _GLOB_CHARS & set(arg):
            found = sorted(Path(m) for m in glob.glob(arg, recursive=True) if Path(m).is_file())
            if not found:
                raise BadInput(f"request '{arg}': no file matched")
        else:
            out.append((arg, None))  # a shipped scenario's name, or a missing file: said when it is read
            continue
        for p in found:
            if p.resolve() not in seen:
                seen.add(p.resolve())
                out.append((str(p), p))
    return out


def _is_document(path: Path) -> bool:
    if path.suffix != ".json":
        return False
    try:
        with open(path, "rb") as fh:
            head = fh.read(256)
    except OSError:
        return False
    return head.lstrip().startswith(b'{"schema"')


def entries(requests: list[tuple[str, Path | None]], out_dir: Path) -> list[Entry]:
    """One output file per request, ``DIR/<stem>.json``; two requests with the same name are a
    bad argument naming both (before anything is planned)."""
    taken: dict[str, str] = {}
    out = []
    for source, path in requests:
        name = path.stem if path is not None else Path(source).stem
        if name in taken:
            raise BadInput(f"requests '{taken[name]}' and '{source}' would both be written to {out_dir / (name + '.json')}; "
                           "rename one or plan them into different folders")
        taken[name] = source
        out.append(Entry(name, source, out_dir / f"{name}.json"))
    return out


def already_planned(entry: Entry, request: Any, rate_hz: float, method: str) -> str | None:
    """Why ``entry.output`` holds this request's verified plan (a note), or None."""
    from planner.documents.plan_document import read_plan
    from planner.documents.plan_file import plan_id
    from planner.verification import verify_file

    if not entry.output.is_file():
        return None
    try:
        doc = read_plan(entry.output)
    except BadInput:
        return None
    if not doc.optimal or plan_id(doc) != doc.id:
        return None
    if json.dumps(doc.request, sort_keys=True) != json.dumps(json.loads(json.dumps(request.to_dict())), sort_keys=True):
        return None
    if doc.samples.rate_hz != rate_hz or (method != "ocp" and doc.method != method):
        return None
    if not verify_file(entry.output).passed:
        return None
    return f"plan {doc.id} already in {entry.output}, verified"


def prepare(entries_: list[Entry], template: PlanJob) -> tuple[list[PlanJob], list[PlanOutcome]]:
    """The jobs to run, and the outcomes known without planning (bad requests, skipped)."""
    from planner.configs import scenario_path
    from planner.request.parse import load_request

    jobs, known = [], []
    for e in entries_:
        try:
            request = load_request(scenario_path(e.source, "request"))
        except AtugvError as exc:
            known.append(PlanOutcome(e.name, PlanStatusKind.BAD_REQUEST, one_line(str(exc))))
            continue
        note = already_planned(e, request, template.rate_hz, template.method)
        if note is not None:
            known.append(PlanOutcome(e.name, PlanStatusKind.SKIPPED, note))
            continue
        jobs.append(replace(template, name=e.name, request=request))
    return jobs, known


def run_batch(entries_: list[Entry], jobs: list[PlanJob], known: list[PlanOutcome], executor: Any,
              stream: Any = None) -> list[PlanOutcome]:
    """Plan ``jobs`` (from ``prepare``), writing each verified plan (or, with ``force``, each
    plan) as it comes back; the outcomes in the order of ``entries_``."""
    from planner.atomic import write_bytes_atomic
    from planner.batch.executor import TaskError

    stream = stream or sys.stderr
    by_name = {e.name: e for e in entries_}
    outcomes: dict[str, PlanOutcome] = {}
    for o in known:
        outcomes[o.name] = o
        _report_line(stream, o, len(outcomes), len(entries_))
    for k, result in _progress(executor.run(plan_task, jobs), len(jobs), stream):
        job = jobs[k]
        if isinstance(result, TaskError):
            result = PlanOutcome(job.name, PlanStatusKind.FAILED, f"{result.kind.value}: {result.message}")
        if result.plan is not None:
            try:
                write_bytes_atomic(by_name[job.name].output, result.plan)
            except BadInput as exc:
                result = replace(result, status=PlanStatusKind.FAILED, message=f"not written: {exc}")
        outcomes[job.name] = replace(result, plan=None)  # written: not kept in memory
        _report_line(stream, outcomes[job.name], len(outcomes), len(entries_))
    return [outcomes[e.name] for e in entries_]


def _progress(results: Iterator[tuple[int, Any]], total: int, stream: Any) -> Iterator[tuple[int, Any]]:
    if total and getattr(stream, "isatty", lambda: False)():
        from tqdm import tqdm

        with tqdm(total=total, unit="plan", file=stream, desc="plan") as bar:
            for item in results:
                bar.update(1)
                yield item
        return
    yield from results


def _report_line(stream: Any, o: PlanOutcome, k: int, total: int) -> None:
    if getattr(stream, "isatty", lambda: False)():
        return  # the bar says it
    what = f"{o.status.value}" + (f" {o.plan_id} {o.duration_s:.2f} s" if o.plan_id and o.duration_s is not None else "")
    print(f"[{k}/{total}] {o.name}: {what}" + (f" ({o.message})" if o.message and o.status is not PlanStatusKind.PLANNED else ""),
          file=stream, flush=True)


def summarize(outcomes: list[PlanOutcome]) -> dict[str, Any]:
    counts = {s.value: 0 for s in PlanStatusKind}
    for o in outcomes:
        counts[o.status.value] += 1
    return {"requests": len(outcomes), **counts}


def table(outcomes: list[PlanOutcome], entries_: list[Entry], where: str, wall_s: float) -> str:
    rows = [("request", "status", "duration s", "plan id", "worker s", "note")]
    for o, e in zip(outcomes, entries_, strict=True):
        note = o.message if o.status is not PlanStatusKind.PLANNED else str(e.output)
        note = note.removeprefix(f"{e.source}: ")  # the row names the request: the note's 100 characters say what happened
        rows.append((o.name, o.status.value, f"{o.duration_s:.2f}" if o.duration_s is not None else "-", o.plan_id or "-",
                     f"{o.wall_s:.2f}" if o.wall_s else "-", note[:100]))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:5], widths, strict=True)) + "  " + r[5] for r in rows]
    s = summarize(outcomes)
    lines.append("")
    lines.append(f"{s['requests']} requests: {s['planned']} planned, {s['skipped']} already planned, {s['infeasible']} infeasible, "
                 f"{s['failed']} failed, {s['bad_request']} bad; {wall_s:.1f} s on {where}")
    return "\n".join(lines)


def report_doc(outcomes: list[PlanOutcome], entries_: list[Entry], where: str, wall_s: float) -> dict[str, Any]:
    return {"schema": BATCH_SCHEMA, "summary": {**summarize(outcomes), "where": where, "wall_s": round(wall_s, 3)},
            "requests": [{"name": o.name, "request": e.source, "status": o.status.value, "message": o.message,
                          "plan": str(e.output) if o.status in (PlanStatusKind.PLANNED, PlanStatusKind.SKIPPED) else None,
                          "plan_id": o.plan_id, "duration_s": o.duration_s, "samples": o.samples, "verification": o.verification,
                          "worker_s": round(o.wall_s, 3)} for o, e in zip(outcomes, entries_, strict=True)]}


def run_plan_batch(args: Any) -> int:
    """The batch form of ``atugv plan``: exit 0 when every request has its verified plan in
    ``-o DIR`` (planned now or before), 1 when some has not (the summary says which and why),
    2 for bad arguments."""
    from planner.atomic import check_writable, write_json_atomic
    from planner.batch.cli_args import executor_for
    from planner.settings import BatchSettings

    if args.output is None:
        raise BadInput("-o: several requests are planned into a folder: give -o DIR")
    if args.plot or args.warm_start:
        raise BadInput("--plot/--warm-start: only for a single request")
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise BadInput(f"-o: '{out_dir}' is a file; a batch writes its plans into a folder")
    if not out_dir.exists() and out_dir.suffix == ".json":
        raise BadInput(f"-o: a batch (several requests, --jobs, --scheduler or --report) writes into a folder, and '{out_dir}' "
                       "names a file; give a folder")
    check_writable(out_dir / ".probe")
    if args.report:
        check_writable(args.report)
    entries_ = entries(expand_requests([str(s) for s in args.spec]), out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    template = PlanJob("", None, method=args.method, rate_hz=args.rate, duration=args.duration, time_limit_s=args.time_limit,
                       polish=args.polish or None, quality=args.quality, force=args.force)
    t0 = time.perf_counter()
    jobs, known = prepare(entries_, template)
    with executor_for(args, len(jobs), BatchSettings().plan_min_tasks) as executor:
        outcomes = run_batch(entries_, jobs, known, executor)
        where = executor.where
    wall = time.perf_counter() - t0
    print(table(outcomes, entries_, where, wall))
    if args.report:
        write_json_atomic(args.report, report_doc(outcomes, entries_, where, wall))
    good = sum(o.status in (PlanStatusKind.PLANNED, PlanStatusKind.SKIPPED) for o in outcomes)
    return 0 if good == len(outcomes) else 1


__all__ = ["BATCH_SCHEMA", "Entry", "already_planned", "entries", "expand_requests", "run_batch", "run_plan_batch", "summarize"]
