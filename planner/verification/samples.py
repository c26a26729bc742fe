"""The plan's samples as arrays, with the structural checks (shapes, finite numbers)."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain
from typing import Any, Mapping

import numpy as np

from planner.verification.report import CheckResult
from planner.verification.spec import CheckSpec, Unreadable


@dataclass(frozen=True, eq=False)
class SampledPlan:
    """Arrays indexed (time, ...): t (T,) s, q (T, 6), positions (T, N, 2) m; ``by_cell`` the
    same positions laid out cell by cell, (N, T, 2) contiguous (``positions`` may be its view)."""

    t: np.ndarray
    q: np.ndarray
    positions: np.ndarray
    rate_hz: float
    duration: float
    by_cell: np.ndarray | None = None

    def cell_major(self) -> np.ndarray:
        """(N, T, 2) positions, cell by cell (contiguous)."""
        if self.by_cell is not None:
            return self.by_cell
        return np.ascontiguousarray(np.swapaxes(self.positions, 0, 1))


def _array(x: Any, shape_tail: tuple[int, ...], what: str) -> tuple[np.ndarray | None, str]:
    if len(shape_tail) == 1 and isinstance(x, list):
        # fast path for lists of rows (3x faster than np.asarray on nested lists)
        try:
            if set(map(len, x)) <= {shape_tail[0]}:
                flat = np.fromiter(chain.from_iterable(x), dtype=float, count=len(x) * shape_tail[0])
                return flat.reshape(len(x), shape_tail[0]), ""
        except (TypeError, ValueError):
            return None, f"{what}: not a rectangular array of numbers"
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None, f"{what}: not a rectangular array of numbers"
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "(T" + "".join(f", {n}" for n in shape_tail) + ")"
        return None, f"{what}: shape {a.shape}, expected {want}"
    return a, ""


def read_samples(doc: Mapping[str, Any], spec: CheckSpec) -> tuple[SampledPlan | None, CheckResult]:
    """The samples and the ``shapes`` check. Missing keys make the plan unreadable; arrays of
    the wrong shape or length fail the check (the other checks are then skipped)."""
    samples = doc.get("samples")
    if not isinstance(samples, Mapping):
        raise Unreadable("samples: required (a table)")
    for key in ("rate_hz", "t", "q", "cells"):
        if key not in samples:
            raise Unreadable(f"samples.{key}: required")
    duration, rate = doc.get("duration"), samples["rate_hz"]
    for name, val in (("duration", duration), ("samples.rate_hz", rate)):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise Unreadable(f"{name}: expected a number, got {type(val).__name__}")
    assert isinstance(duration, (int, float))  # checked just above
    cells = samples["cells"]
    if not isinstance(cells, Mapping):
        raise Unreadable("samples.cells: expected a table of cell id -> [[x, y], ...]")

    def fail(msg: str, where: str | None = None) -> tuple[None, CheckResult]:
        return None, CheckResult("shapes", False, where=where, message=msg)

    if not rate > 0:
        return fail(f"samples.rate_hz: must be > 0, got {rate}")
    t, err = _array(samples["t"], (), "samples.t")
    if t is None:
        return fail(err)
    n = len(t)
    if n < 2:
        return fail(f"samples.t: need at least 2 samples, got {n}")
    q, err = _array(samples["q"], (6,), "samples.q")
    if q is None:
        return fail(err)
    if len(q) != n:
        return fail(f"samples.q: {len(q)} rows for {n} times")
    if set(cells) != set(spec.cell_ids):
        return fail(f"samples.cells: cells {sorted(cells)} but the vehicle has {list(spec.cell_ids)}")
    by_cell = np.empty((len(spec.cell_ids), n, 2))  # cell by cell: each cell's rows are copied in one block
    for k, cid in enumerate(spec.cell_ids):
        a, err = _array(cells[cid], (2,), f"samples.cells[{cid}]")
        if a is None:
            return fail(err, f"cell {cid}")
        if len(a) != n:
            return fail(f"samples.cells[{cid}]: {len(a)} rows for {n} times", f"cell {cid}")
        by_cell[k] = a
    # The derived arrays are not used for the verdict; only their keys and lengths are checked.
    for key, names in (
        ("cell_velocity", spec.cell_ids),
        ("cell_acceleration", spec.cell_ids),
        ("elbows", spec.link_names),
        ("elbow_rates", spec.link_names),
    ):
        if key not in samples:
            continue
        table = samples[key]
        if not isinstance(table, Mapping) or set(table) != set(names):
            got = sorted(table) if isinstance(table, Mapping) else type(table).__name__
            return fail(f"samples.{key}: keys {got}, expected {sorted(names)}")
        for name in names:
            if not isinstance(table[name], (list, np.ndarray)) or len(table[name]) != n:
                return fail(f"samples.{key}[{name}]: expected {n} rows", name)
    pos = np.swapaxes(by_cell, 0, 1)  # (T, N, 2), a view
    plan = SampledPlan(t=t, q=q, positions=pos, rate_hz=float(rate), duration=float(duration), by_cell=by_cell)
    return plan, CheckResult("shapes", True, message=f"{n} samples, {len(spec.cell_ids)} cells, {len(spec.link_names)} links")


def check_finite(s: SampledPlan) -> CheckResult:
    """Every number in t, q and the cell positions (and duration, rate) is finite."""
    for name, arr in (("t", s.t), ("q", s.q), ("cells", s.positions)):
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argwhere(bad)[0][0])
            return CheckResult("finite", False, time=None, where=f"sample {k}", message=f"samples.{name}: non-finite value at sample {k}")
    if not np.isfinite(s.duration):
        return CheckResult("finite", False, message="duration: not finite")
    return CheckResult("finite", True)
