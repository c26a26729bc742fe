"""Offline plan verification: ``verify_document``, ``verify_bytes`` and ``verify_file``.

An independent checker: it recomputes everything from the plan's sampled numbers and the
vehicle's reference geometry and shares no constraint code with the optimizer.
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path
from typing import Any, Mapping

from planner.verification import checks as ck
from planner.verification.affine import affine_of
from planner.verification.rates import fastest_cells
from planner.verification.read import NotJson, load_plan_bytes
from planner.verification.report import CheckResult, VerificationReport, VerificationStatus, skipped, unreadable
from planner.verification.samples import check_finite, read_samples
from planner.verification.spec import CheckSpec, Unreadable, spec_from_plan, spec_from_request

PLAN_SCHEMA = "atugv.plan/1"

# Every check, in report order.
CHECK_NAMES = (
    "shapes", "finite", "time_axis", "positions_match_q", "cell_distance", "strain", "corridor",
    "speed", "acceleration", "elbow_angle", "elbow_rate", "start", "goal", "rest_at_ends",
)
_RATE_CHECKS = ("speed", "acceleration", "elbow_rate", "rest_at_ends")


def _plan_id(doc: Mapping[str, Any]) -> str | None:
    pid = doc.get("id")
    return pid if isinstance(pid, str) else None


def run_checks(doc: Mapping[str, Any], spec: CheckSpec, tol: ck.Tolerances) -> list[CheckResult]:
    samples, shapes = read_samples(doc, spec)
    out = [shapes]
    if samples is None:
        return out + [skipped(n, "samples have the wrong shape") for n in CHECK_NAMES[1:]]
    fin = check_finite(samples)
    out.append(fin)
    if not fin.passed:
        return out + [skipped(n, "non-finite samples") for n in CHECK_NAMES[2:]]
    time_axis = ck.check_time_axis(samples, tol)
    increasing = bool((samples.t[1:] > samples.t[:-1]).all())
    out.append(time_axis)
    if not increasing:
        out.append(ck.check_positions_match_q(spec, samples, tol))
        return out + [skipped(n, "time does not increase") for n in CHECK_NAMES[4:]]
    # each shared intermediate is dropped once its checks are done (a smaller peak of memory)
    res: dict[str, CheckResult] = {}
    dense = ck.dense(samples)
    affine = affine_of(spec.reference, samples, dense.stencil)
    res["positions_match_q"] = ck.check_positions_match_q(spec, samples, tol, affine)
    res["cell_distance"] = ck.check_cell_distance(spec, dense, tol, affine=affine)
    res["strain"] = ck.check_strain(spec, samples, tol, dense.stencil, affine)
    del affine
    res["corridor"] = ck.check_corridor(spec, dense, tol)
    ratios = ck.link_ratios(spec, dense) if spec.link_names else None
    res["elbow_angle"] = ck.check_elbow_angle(spec, dense, tol, ratios)
    res["elbow_rate"] = ck.check_elbow_rate(spec, samples, tol, ratios)
    del dense, ratios
    fastest = fastest_cells(samples.cell_major(), samples.t)
    res["speed"] = ck.check_speed(spec, samples, tol, fastest)
    res["acceleration"] = ck.check_acceleration(spec, samples, tol, fastest)
    res["start"] = ck.check_start(spec, samples, tol)
    res["goal"] = ck.check_goal(spec, samples, tol)
    res["rest_at_ends"] = ck.check_rest_at_ends(spec, samples, tol)
    out += [res[n] for n in CHECK_NAMES[3:]]
    return out


def verify_document(
    doc: Mapping[str, Any],
    request: Any = None,
    *,
    path: str | None = None,
    tolerances: ck.Tolerances | None = None,
    spec: CheckSpec | None = None,
) -> VerificationReport:
    """Verify a plan document. ``request`` (a request table or ``PlanRequest``) overrides the
    plan's embedded vehicle, limits, corridor, start and goal; ``spec`` (from
    ``spec_from_request``) does the same without re-parsing the request for every plan.
    Never raises for a bad plan: an uninterpretable one gives an ``unreadable`` report.
    An invalid ``request`` raises ``planner.errors.BadInput`` (it is the caller's input)."""
    tol = tolerances or ck.Tolerances()
    if not isinstance(doc, Mapping):
        return unreadable(f"not a plan: a JSON {type(doc).__name__}, expected an object", path)
    pid = _plan_id(doc)
    if doc.get("schema") != PLAN_SCHEMA:
        return unreadable(f"schema: expected '{PLAN_SCHEMA}', got {doc.get('schema')!r}", path, pid)
    if spec is None and request is not None:
        spec = spec_from_request(request)
    try:
        spec = spec if spec is not None else spec_from_plan(doc)
        results = run_checks(doc, spec, tol)
    except Unreadable as exc:
        return unreadable(str(exc), path, pid)
    failed = any(r.failed for r in results)
    status = VerificationStatus.FAILED if failed else VerificationStatus.PASSED
    return VerificationReport(status=status, checks=tuple(results), path=path, plan_id=pid, tolerances=tol.to_dict())


MMAP_BYTES = 16 << 20  # files from this size up are memory-mapped, smaller ones read (faster for them)


def _read(path: Path) -> Any:
    """The file's bytes, memory-mapped when it is a regular file of at least ``MMAP_BYTES``
    (pages that are never read, e.g. the binary sibling's derived tables, are never loaded),
    else read."""
    if not (os.path.isfile(path) and os.path.getsize(path) >= MMAP_BYTES):
        return path.read_bytes()
    with open(path, "rb") as fh:
        try:
            return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):
            return fh.read()


def verify_file(
    path: str | Path,
    request: Any = None,
    *,
    tolerances: ck.Tolerances | None = None,
    spec: CheckSpec | None = None,
) -> VerificationReport:
    """Verify a plan file; unreadable files (missing, not JSON, not a plan) give an
    ``unreadable`` report naming the reason, never an exception."""
    name = str(path)
    try:
        data = _read(Path(path))
    except OSError as exc:
        return unreadable(f"cannot read: {exc.strerror or exc}", name)
    return verify_bytes(data, request, path=name, tolerances=tolerances, spec=spec)


def verify_bytes(
    data: bytes,
    request: Any = None,
    *,
    path: str | None = None,
    tolerances: ck.Tolerances | None = None,
    spec: CheckSpec | None = None,
) -> VerificationReport:
    """Verify a plan as it was sent or stored (JSON or its binary sibling), read by the
    verifier's own reader; never raises for a bad plan (see ``verify_document``)."""
    try:
        doc = load_plan_bytes(data)
    except NotJson as exc:
        return unreadable(str(exc), path)
    return verify_document(doc, request, path=path, tolerances=tolerances, spec=spec)
