"""``atugv verify PATH... [--request SPEC] [--jobs N] [--report REPORT.json] [--format table|json]``

Batch offline verification of plan files (see docs/verification.md). Exit codes: 0 every plan
passed, 1 some plan failed or was unreadable, 2 bad arguments (no file matched a path, bad
--request, --jobs < 1). Heavy modules are imported only when the command runs (no casadi).
"""

from __future__ import annotations

import argparse
import glob
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator

BATCH_SCHEMA = "atugv.verify-batch/1"
_GLOB_CHARS = set("*?[")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "verify",
        help="verify plan files offline (independent checker)",
        description="Check plan files against their vehicle, limits, corridor, start and goal "
        "(or those of --request). Exit 0 all passed, 1 any failed or unreadable, 2 bad arguments.",
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="plan files, directories (searched recursively for *.json and *.msgpack) or globs")
    p.add_argument("--request", metavar="SPEC", help="request file (TOML/JSON) or shipped scenario name; overrides the plans' embedded copies")
    p.add_argument("--report", metavar="REPORT.json", help="write the full JSON report here (atomically)")
    p.add_argument("--format", choices=("table", "json"), default="table", help="stdout format (default table)")
    from planner.batch.cli_args import add_cluster_args
    from planner.settings import BatchSettings

    add_cluster_args(p, f"fewer than {BatchSettings().verify_min_tasks} plans")
    p.set_defaults(handler=run)


def _plan_files(folder: Path) -> list[Path]:
    """The plan files under ``folder``: JSON and the binary sibling, sorted."""
    return sorted(p for p in folder.rglob("*") if p.suffix in (".json", ".msgpack") and p.is_file())


def expand_paths(args: Iterable[str], exclude: Iterable[str | Path] = ()) -> list[Path]:
    """Files, directories (recursive ``*.json`` and ``*.msgpack``, the binary sibling) and globs, in order, without duplicates.
    Files found in a directory or by a glob that are atugv documents other than plans (a
    report of this command: ``atugv.verify-batch/1``) and the paths in ``exclude`` (this run's
    ``--report``) are skipped, with a note on stderr; a file named as such is always checked.
    Raises BadInput naming an argument that matches no file."""
    from planner.errors import BadInput

    out: list[Path] = []
    seen: set[Path] = set()
    excluded = {Path(p).resolve() for p in exclude}
    for arg in args:
        path = Path(arg)
        named = False
        if path.is_dir():
            found = _plan_files(path)
        elif path.is_file():
            found, named = [path], True
        elif _GLOB_CHARS & set(arg):
            found = []
            for match in sorted(glob.glob(arg, recursive=True)):
                m = Path(match)
                found += _plan_files(m) if m.is_dir() else [m]
        else:
            raise BadInput(f"path '{arg}': no such file or directory")
        kept = skipped = 0
        for p in found:
            key = p.resolve()
            other = "--report output" if key in excluded else None if named else _other_schema(p)
            if other is not None:
                print(f"skipped {p}: {other}, not a plan", file=sys.stderr)
                skipped += 1
                continue
            kept += 1
            if key not in seen:
                seen.add(key)
                out.append(p)
        if not kept:
            raise BadInput(f"path '{arg}': no plan files (*.json, *.msgpack) matched" + (f" ({skipped} skipped)" if skipped else ""))
    return out


def _other_schema(path: Path) -> str | None:
    """The schema of an atugv document other than a plan (read from the file's first bytes,
    where atugv writes it), or None (a plan, or a file that is not an atugv document)."""
    import re

    from planner.documents.plan_document import SCHEMA

    try:
        with open(path, "rb") as fh:
            head = fh.read(256)
    except OSError:
        return None  # reported as unreadable by the verifier, with the reason
    m = re.match(rb'\s*\{\s*"schema"\s*:\s*"(atugv\.[A-Za-z0-9_.-]+/[0-9]+)"', head)
    if m is None or m.group(1).decode().split("/")[0] == SCHEMA.split("/")[0]:
        return None  # a plan (of this or another version: the verifier names its schema)
    return f"an {m.group(1).decode()} document"


def load_request_spec(spec: str):
    """A request file, or the name of a shipped scenario; BadInput if invalid."""
    from planner.configs import scenario_path
    from planner.request.parse import load_request

    return load_request(scenario_path(spec, "--request"))


def _reports(paths: list[Path], spec: Any, executor: Any) -> Iterator[Any]:
    """Reports in completion order, a few plans per task (``BatchSettings.verify_chunk``); a
    plan travels as bytes to workers that do not share this machine's files. A task the
    cluster gave up on makes each of its plans unreadable, naming why."""
    from planner.batch.executor import TaskError
    from planner.batch.tasks import VerifyJob, verify_chunk_task
    from planner.settings import BatchSettings
    from planner.verification.report import unreadable

    settings = BatchSettings()
    size = max(1, min(settings.verify_chunk, len(paths) // (4 * max(1, executor.workers))))
    chunks: list[list[int]] = []

    def jobs() -> Iterator[list[VerifyJob]]:
        chunk: list[VerifyJob] = []
        members: list[int] = []
        carried = 0
        for k, p in enumerate(paths):
            data = None
            if not executor.shares_files:
                try:
                    data = p.read_bytes()
                except OSError:
                    pass  # the worker reports it unreadable, with the reason, from the path
            chunk.append(VerifyJob(str(p), data, spec))
            members.append(k)
            carried += len(data or b"")
            if len(chunk) >= size or carried >= settings.chunk_bytes:
                chunks.append(members)
                yield chunk
                chunk, members, carried = [], [], 0
        if chunk:
            chunks.append(members)
            yield chunk

    for c, reps in executor.run(verify_chunk_task, jobs()):
        if isinstance(reps, TaskError):
            yield from (unreadable(f"verification task failed: {reps.kind.value}: {reps.message}", str(paths[k])) for k in chunks[c])
        else:
            yield from reps


def _progress(reports: Iterator[Any], total: int, stream) -> Iterator[Any]:
    if stream.isatty():
        from tqdm import tqdm

        with tqdm(total=total, unit="plan", file=stream, desc="verify") as bar:
            for rep in reports:
                bar.update(1)
                yield rep
        return
    for k, rep in enumerate(reports, 1):
        print(f"[{k}/{total}] {rep.path}: {_verdict(rep)}", file=stream, flush=True)
        yield rep


def _verdict(rep: Any) -> str:
    if rep.status.value == "unreadable":
        return f"UNREADABLE ({rep.reason})"
    if rep.passed:
        return "passed"
    return f"FAILED ({', '.join(rep.failed_checks)})"


def summarize(reports: list[Any]) -> dict[str, Any]:
    by_check: Counter[str] = Counter()
    for rep in reports:
        by_check.update(rep.failed_checks)
    status = Counter(rep.status.value for rep in reports)
    return {
        "plans": len(reports),
        "passed": status.get("passed", 0),
        "failed": status.get("failed", 0),
        "unreadable": status.get("unreadable", 0),
        "failed_by_check": dict(sorted(by_check.items())),
    }


def _table(reports: list[Any], summary: dict[str, Any]) -> str:
    lines = []
    bad = [r for r in reports if not r.passed]
    if bad:
        lines.append("Plans that did not pass:")
        for rep in bad:
            lines.append(f"  {rep.path}: {_verdict(rep)}")
            for c in rep.checks:
                if c.failed:
                    lines.append(f"      {c.name}: {c.message}")
        lines.append("")
    rows = [("plans checked", summary["plans"]), ("passed", summary["passed"]), ("failed", summary["failed"])]
    rows += [(f"  failed {name}", n) for name, n in summary["failed_by_check"].items()]
    rows.append(("unreadable", summary["unreadable"]))
    width = max(len(r[0]) for r in rows)
    lines.append(f"{'summary':<{width}}  count")
    lines.append(f"{'-' * width}  -----")
    lines += [f"{name:<{width}}  {n:>5}" for name, n in rows]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    from planner.batch.cli_args import executor_for
    from planner.settings import BatchSettings

    paths = expand_paths(args.paths, exclude=[args.report] if args.report else [])
    spec = None
    if args.request:
        from planner.verification.spec import spec_from_request

        spec = spec_from_request(load_request_spec(args.request))
    if args.report:
        from planner.atomic import check_writable

        check_writable(args.report)
    # a verification cannot crash this process: it runs the first plans while the cluster starts
    import time

    t0 = time.perf_counter()
    with executor_for(args, len(paths), BatchSettings().verify_min_tasks, short_tasks=True) as executor:
        done = list(_progress(_reports(paths, spec, executor), len(paths), sys.stderr))
    run_info = {"where": executor.where, "wall_s": round(time.perf_counter() - t0, 3)}
    order = {str(p): k for k, p in enumerate(paths)}
    reports = sorted(done, key=lambda r: order.get(str(r.path), len(order)))  # as given, whatever finished first
    summary = summarize(reports)
    doc = {"schema": BATCH_SCHEMA, "summary": summary, "run": run_info, "plans": [r.to_dict() for r in reports]}
    if args.report:
        from planner.atomic import write_json_atomic

        write_json_atomic(args.report, doc)
    if args.format == "json":
        print(json.dumps(doc, indent=1))
    else:
        print(_table(reports, summary))
    return 0 if summary["passed"] == summary["plans"] else 1
