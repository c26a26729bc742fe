"""The verifier's checks as they were before the pruning (kept verbatim as the straightforward reference
for tests/planner/test_verify_fast.py; not used by the product). Original docstring:

The physical checks, vectorized over all samples (no Python loop over samples).


Geometric checks (cell distances, strains, corridor, elbow angles) run on every sample and on
every interval midpoint (cubic interpolation of the sampled positions, see ``geometry``).
Rate checks use divided differences of the sampled positions, which are weighted averages of
the true derivative over their stencil, so a smooth plan within its limits never fails them:
speed |p_{k+1} - p_k| / dt (the mean velocity over each interval; a sample's central difference
is a convex combination of its two intervals), acceleration by the second divided difference at
every interior sample, elbow rate by (theta_{k+1} - theta_k) / dt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from planner.verification import geometry as geo
from planner.verification.report import CheckResult
from planner.verification.samples import SampledPlan
from planner.verification.spec import CheckSpec


@dataclass(frozen=True)
class Tolerances:
    """Numeric slack of the checks (see docs/verification.md)."""

    position_m: float = 1e-6  # cells vs Q(q) a_i + d
    time_s: float = 1e-6  # time axis: start, step, end
    limit_rel: float = 1e-6  # relative slack on every limit (distances, strains, rates, angles)
    pose_m: float = 1e-3  # start and goal matched on cell positions

    def to_dict(self) -> dict[str, float]:
        return {"position_m": self.position_m, "time_s": self.time_s, "limit_rel": self.limit_rel, "pose_m": self.pose_m}


@dataclass(frozen=True, eq=False)
class Dense:
    """Samples with interval midpoints: positions (M, N, 2) and times (M,), M = 2T - 1."""

    positions: np.ndarray
    times: np.ndarray
    stencil: tuple[np.ndarray, np.ndarray]  # midpoint interpolation (indices, weights)


def dense(s: SampledPlan) -> Dense:
    stencil = geo.midpoint_weights(s.t)
    p, t = geo.with_midpoints(s.positions, s.t, stencil)
    return Dense(p, t, stencil)


def _upper(name: str, values: np.ndarray, limit: float, tol: Tolerances, times: np.ndarray, labels, unit: str, what: str) -> CheckResult:
    """values (M, K) must be <= limit; report the largest."""
    if values.size == 0:
        return CheckResult(name, True, limit=limit, unit=unit, message=f"no {what}")
    k = int(np.argmax(values))
    m, j = np.unravel_index(k, values.shape)
    worst = float(values[m, j])
    ok = worst <= limit * (1 + tol.limit_rel)
    msg = f"{what} {worst:.6g} {unit} at t = {times[m]:.3f} s, {labels[j]} ({'<=' if ok else 'exceeds'} {limit:.6g} {unit})"
    return CheckResult(name, bool(ok), worst, limit, float(times[m]), labels[j], msg, unit)


def check_time_axis(s: SampledPlan, tol: Tolerances) -> CheckResult:
    """t starts at 0, steps by 1 / rate_hz, ends at duration."""
    h = 1.0 / s.rate_hz
    dev = np.abs(np.diff(s.t) - h)
    k = int(np.argmax(dev))
    cands = [
        (abs(s.t[0]), 0, "first time is not 0"),
        (float(dev[k]), k + 1, f"step before sample {k + 1} is {s.t[k + 1] - s.t[k]:.6g} s, not 1/rate_hz = {h:.6g} s"),
        (abs(s.t[-1] - s.duration), len(s.t) - 1, f"last time {s.t[-1]:.6g} s is not the duration {s.duration:.6g} s"),
    ]
    worst, idx, msg = max(cands, key=lambda c: c[0])
    ok = worst <= tol.time_s
    return CheckResult("time_axis", bool(ok), worst, tol.time_s, float(s.t[idx]), f"sample {idx}",
                       "uniform at rate_hz from 0 to duration" if ok else f"{msg} (at t = {s.t[idx]:.3f} s)", "s")


def check_positions_match_q(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    q = geo.q_from_coordinates(s.q[:, 0], s.q[:, 1], s.q[:, 2], s.q[:, 3])
    err = _norm2(s.positions - geo.apply(q, s.q[:, 4:6], spec.reference))
    k, c = np.unravel_index(int(np.argmax(err)), err.shape)
    worst = float(err[k, c])
    ok = worst <= tol.position_m
    where = f"cell {spec.cell_ids[c]}"
    return CheckResult("positions_match_q", bool(ok), worst, tol.position_m, float(s.t[k]), where,
                       f"largest |p_i - (Q(q) a_i + d)| = {worst:.3g} m at t = {s.t[k]:.3f} s, {where} "
                       f"({'<=' if ok else 'exceeds'} {tol.position_m:.3g} m)", "m")


def check_cell_distance(spec: CheckSpec, d: Dense, tol: Tolerances, chunk: int = 1 << 20, block: int = 64) -> CheckResult:
    """All pairs of cells at least 2 r apart (measured), on samples and midpoints. Many pairs
    over many samples (more than ``chunk`` distances) are pruned exactly first (``_closest_pair``)."""
    n = len(spec.cell_ids)
    ii, jj = np.triu_indices(n, 1)
    limit = 2 * spec.cell_radius
    if len(ii) == 0:
        return CheckResult("cell_distance", True, limit=limit, unit="m", message="a single cell")
    if len(ii) * len(d.times) > chunk and len(d.times) > 2 * block:
        worst, m, k = _closest_pair(d.positions, ii, jj, block, chunk)
    else:
        worst, m, k = _closest_pair_all(d.positions, ii, jj, chunk)
    ok = worst >= limit * (1 - tol.limit_rel)
    where = f"cells {spec.cell_ids[ii[k]]}-{spec.cell_ids[jj[k]]}"
    return CheckResult("cell_distance", bool(ok), worst, limit, float(d.times[m]), where,
                       f"closest pair {where}: {worst:.6g} m at t = {d.times[m]:.3f} s ({'>=' if ok else '<'} 2r = {limit:.6g} m)", "m")


def _pair_d2(p: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """Squared distances (M, K) of the pairs (ii, jj) of positions p (M, N, 2)."""
    dx, dy = p[:, ii, 0] - p[:, jj, 0], p[:, ii, 1] - p[:, jj, 1]
    return dx * dx + dy * dy


def _closest_pair_all(p: np.ndarray, ii: np.ndarray, jj: np.ndarray, chunk: int, offset: int = 0) -> tuple[float, int, int]:
    """(distance, sample, pair) of the closest pair over every sample: the first in (sample,
    pair) order among equals; chunks of samples bound the memory."""
    step = max(1, chunk // len(ii))
    best: tuple[float, int, int] = (math.inf, 0, 0)
    for start in range(0, len(p), step):
        d2 = _pair_d2(p[start:start + step], ii, jj)
        im, ik = np.unravel_index(int(np.argmin(d2)), d2.shape)
        if math.sqrt(d2[im, ik]) < best[0]:
            best = (math.sqrt(d2[im, ik]), offset + start + int(im), int(ik))
    return best


def _closest_pair(p: np.ndarray, ii: np.ndarray, jj: np.ndarray, block: int, chunk: int) -> tuple[float, int, int]:
    """``_closest_pair_all``'s answer with most of the work skipped, exactly: samples in blocks
    of ``block``; within a block every cell stays within r_i of where it was at the block's
    first sample, so a pair's distance there is at least its distance at that sample less
    r_i + r_j (triangle inequality). The smallest distance at the blocks' first samples, U,
    bounds the answer from above; only the (block, pair)s whose lower bound is not above U
    are measured on every sample (for a vehicle of 124 cells, a few % of them)."""
    m_all = len(p)
    anchors = np.arange(0, m_all, block)
    pa = p[anchors]
    r = np.maximum.reduceat(np.linalg.norm(p - np.repeat(pa, block, axis=0)[:m_all], axis=-1), anchors, axis=0)  # (A, N)
    pair_step = max(1, chunk // len(anchors))
    da = [np.sqrt(_pair_d2(pa, ii[k:k + pair_step], jj[k:k + pair_step])) for k in range(0, len(ii), pair_step)]
    u = min(float(x.min()) for x in da)
    slack = 1e-9 * (1.0 + u)  # round-off of the bound's three terms, far above it
    cand = np.concatenate([x - r[:, ii[k:k + pair_step]] - r[:, jj[k:k + pair_step]] <= u + slack
                           for x, k in zip(da, range(0, len(ii), pair_step), strict=True)], axis=1)  # (A, K)
    best: tuple[float, int, int] = (math.inf, 0, 0)
    for b in np.flatnonzero(cand.any(axis=1)):
        ks = np.flatnonzero(cand[b])
        start = int(anchors[b])
        dist, m, c = _closest_pair_all(p[start:start + block], ii[ks], jj[ks], chunk, start)
        if dist < best[0]:
            best = (dist, m, int(ks[c]))
    return best


def check_strain(spec: CheckSpec, s: SampledPlan, tol: Tolerances, stencil=None) -> CheckResult:
    """Both singular values of Q (from q, on samples and midpoints) in [lambda_min, lambda_max];
    a reflection (det Q <= 0) counts as a strain below lambda_min."""
    q = geo.q_from_coordinates(s.q[:, 0], s.q[:, 1], s.q[:, 2], s.q[:, 3]).reshape(-1, 4)
    qd, times = geo.with_midpoints(q, s.t, stencil)
    s1, s2, det = geo.singular_values(qd.reshape(-1, 2, 2))
    s2 = np.where(det > 0, s2, -s2)
    lo, hi = spec.lambda_min, spec.lambda_max
    k_lo, k_hi = int(np.argmin(s2)), int(np.argmax(s1))
    v_lo, v_hi = (lo - s2[k_lo]) / lo, (s1[k_hi] - hi) / hi
    if v_lo >= v_hi:
        worst, limit, k, where = float(s2[k_lo]), lo, k_lo, "smaller strain"
        ok = worst >= lo * (1 - tol.limit_rel)
    else:
        worst, limit, k, where = float(s1[k_hi]), hi, k_hi, "larger strain"
        ok = worst <= hi * (1 + tol.limit_rel)
    msg = (f"strains in [{float(s2[k_lo]):.6g}, {float(s1[k_hi]):.6g}], bounds [lambda_min = {lo:.6g}, lambda_max = {hi:.6g}]; "
           f"{where} {worst:.6g} at t = {times[k]:.3f} s")
    if det.min() <= 0:
        msg += f"; det Q <= 0 (reflection) at t = {times[int(np.argmin(det))]:.3f} s"
    return CheckResult("strain", bool(ok), worst, limit, float(times[k]), where, msg)


def check_corridor(spec: CheckSpec, d: Dense, tol: Tolerances) -> CheckResult:
    """Every cell's disk inside the union of the corridor regions: the distance from each cell
    centre's path (polyline through samples and midpoints) to the free-space boundary, exact
    (GEOS), at least r + clearance (the clearance the plan was made with). Centres outside the
    union get a negative clearance (minus the depth)."""
    polys = np.array([shapely.Polygon(v) for v in spec.corridor], dtype=object)
    invalid = np.flatnonzero(~shapely.is_valid(polys))
    if len(invalid):
        k = int(invalid[0])
        return CheckResult("corridor", False, where=f"corridor[{k}]", message=f"corridor[{k}]: not a valid polygon ({shapely.is_valid_reason(polys[k])})")
    free = shapely.union_all(polys)
    boundary = free.boundary
    shapely.prepare(free)
    r = spec.cell_radius + spec.clearance
    paths = np.ascontiguousarray(np.swapaxes(d.positions, 0, 1))  # (N, M, 2)
    lines = shapely.linestrings(paths)
    clear = shapely.distance(boundary, lines)  # (N,) min over each centre's path
    first_in = shapely.contains_xy(free, paths[:, 0, 0], paths[:, 0, 1])
    worst, cell, m = np.inf, 0, 0
    for c in range(len(lines)):  # over cells, not samples
        if clear[c] > 0 and first_in[c]:
            if clear[c] < worst:
                near = shapely.get_coordinates(shapely.shortest_line(lines[c], boundary))[0]
                worst, cell, m = float(clear[c]), c, int(np.argmin(np.linalg.norm(paths[c] - near, axis=1)))
            continue
        # the path touches or crosses the boundary: signed clearance point by point
        inside = shapely.contains_xy(free, paths[c, :, 0], paths[c, :, 1])
        dist = shapely.distance(boundary, shapely.points(paths[c]))
        signed = np.where(inside, dist, -dist)
        k = int(np.argmin(signed))
        if signed[k] < worst:
            worst, cell, m = float(signed[k]), c, k
    ok = worst >= r * (1 - tol.limit_rel)
    where = f"cell {spec.cell_ids[cell]}"
    state = "inside the corridor" if worst >= 0 else "outside the corridor"
    return CheckResult("corridor", bool(ok), worst, r, float(d.times[m]), where,
                       f"smallest clearance of a cell centre: {worst:.6g} m ({where}, {state}) at t = {d.times[m]:.3f} s; need >= r + clearance = {r:.6g} m", "m")


def _cell_labels(spec: CheckSpec) -> list[str]:
    return [f"cell {c}" for c in spec.cell_ids]


def check_speed(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    dt = np.diff(s.t)
    v = np.diff(s.positions, axis=0) / dt[:, None, None]
    speed = _norm2(v)
    return _upper("speed", speed, spec.v_max, tol, (s.t[:-1] + s.t[1:]) / 2, _cell_labels(spec), "m/s", "largest speed")


def check_acceleration(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    if len(s.t) < 3:
        return CheckResult("acceleration", True, limit=spec.a_max, unit="m/s^2", message="fewer than 3 samples")
    dt = np.diff(s.t)
    v = np.diff(s.positions, axis=0) / dt[:, None, None]
    acc = 2 * np.diff(v, axis=0) / (s.t[2:] - s.t[:-2])[:, None, None]
    return _upper("acceleration", _norm2(acc), spec.a_max, tol, s.t[1:-1], _cell_labels(spec), "m/s^2", "largest acceleration")


def _link_lengths(spec: CheckSpec, p: np.ndarray) -> np.ndarray:
    """(L, M) link lengths (m) of positions p (M, N, 2), links by rows. The cells' coordinates
    are copied to (N, M) rows first: gathering whole rows is several times faster than
    gathering strided columns of (M, N, 2)."""
    x, y = np.ascontiguousarray(p[..., 0].T), np.ascontiguousarray(p[..., 1].T)
    dx, dy = x[spec.link_i] - x[spec.link_j], y[spec.link_i] - y[spec.link_j]
    return np.sqrt(dx * dx + dy * dy)


def _norm2(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis of size 2."""
    return np.hypot(v[..., 0], v[..., 1])


def check_elbow_angle(spec: CheckSpec, d: Dense, tol: Tolerances) -> CheckResult:
    """theta = 2 asin(d_ij / (2 (L + r))) in [elbow_min, elbow_max] on samples and midpoints;
    compared as link lengths (exact for an overstretched link, d_ij > 2 (L + r))."""
    name, unit = "elbow_angle", "deg"
    if not spec.link_names:
        return CheckResult(name, True, unit=unit, message="no links")
    ratio = _link_lengths(spec, d.positions)
    ratio *= (0.5 / np.asarray(spec.link_reach, dtype=float))[:, None]  # (L, M) sin(theta / 2), > 1 overstretched
    lo, hi = math.sin(spec.elbow_min / 2), math.sin(spec.elbow_max / 2)
    k_lo, k_hi = int(np.argmin(ratio)), int(np.argmax(ratio))
    r_lo, r_hi = ratio.flat[k_lo], ratio.flat[k_hi]
    if (lo - r_lo) / lo >= (r_hi - hi) / hi:
        k, limit, ok = k_lo, spec.elbow_min, r_lo >= lo * (1 - tol.limit_rel)
    else:
        k, limit, ok = k_hi, spec.elbow_max, r_hi <= hi * (1 + tol.limit_rel)
    j, m = np.unravel_index(k, ratio.shape)
    worst = math.degrees(2 * math.asin(min(1.0, float(ratio[j, m]))))
    where = f"link {spec.link_names[j]}"
    msg = (f"elbow angles in [{math.degrees(2 * math.asin(min(1.0, r_lo))):.4f}, {math.degrees(2 * math.asin(min(1.0, r_hi))):.4f}] deg, "
           f"limits [{math.degrees(spec.elbow_min):.4f}, {math.degrees(spec.elbow_max):.4f}] deg; worst {where} at t = {d.times[m]:.3f} s")
    if r_hi > 1:
        msg += f"; link {spec.link_names[np.unravel_index(k_hi, ratio.shape)[0]]} overstretched (d_ij > 2 (L + r))"
    return CheckResult(name, bool(ok), worst, math.degrees(limit), float(d.times[m]), where, msg, unit)


def check_elbow_rate(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    if not spec.link_names:
        return CheckResult("elbow_rate", True, limit=spec.elbow_rate_max, unit="rad/s", message="no links")
    ratio = _link_lengths(spec, s.positions)
    ratio *= (0.5 / np.asarray(spec.link_reach, dtype=float))[:, None]
    theta = 2 * np.arcsin(np.clip(ratio, 0.0, 1.0, out=ratio))  # (L, T)
    rate = np.ascontiguousarray((np.abs(np.diff(theta, axis=1)) / np.diff(s.t)).T)
    labels = [f"link {n}" for n in spec.link_names]
    return _upper("elbow_rate", rate, spec.elbow_rate_max, tol, (s.t[:-1] + s.t[1:]) / 2, labels, "rad/s", "largest elbow rate")


def pose_positions(pose, reference: np.ndarray) -> np.ndarray:
    q = geo.q_from_coordinates(pose["lambda1"], pose["lambda2"], pose["sigma_r"], pose["sigma_d"])
    return reference @ q.T + np.asarray(pose["d"])


def goal_positions(goal, final: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Cell positions the goal asks for; free coordinates take the plan's final values.

    Compared as matrices: R from sigma_r, U from (lambda1, lambda2, sigma_d), so swapped
    lambdas with sigma_d turned by pi/2 are the same goal. Without sigma_d the goal's strains
    are matched to the plan's final principal axes (larger with larger)."""
    q_p, d_p = geo.fit_affine(final, reference)
    r_p, u_p = geo.polar(q_p)
    r_g = geo.rotation(goal["sigma_r"]) if "sigma_r" in goal else r_p
    if "lambda1" not in goal:
        u_g = u_p
    elif "sigma_d" in goal:
        rd = geo.rotation(goal["sigma_d"])
        u_g = rd @ np.diag([goal["lambda1"], goal["lambda2"]]) @ rd.T
    else:
        w, vecs = np.linalg.eigh((u_p + u_p.T) / 2)  # ascending eigenvalues
        lam = np.sort([goal["lambda1"], goal["lambda2"]])
        u_g = vecs @ np.diag(lam) @ vecs.T
    d_g = np.asarray(goal["d"]) if "d" in goal else d_p
    return reference @ (r_g @ u_g).T + d_g


def _pose_check(name: str, spec: CheckSpec, actual: np.ndarray, wanted: np.ndarray, t: float, tol: Tolerances) -> CheckResult:
    err = np.linalg.norm(actual - wanted, axis=-1)
    c = int(np.argmax(err))
    worst = float(err[c])
    ok = worst <= tol.pose_m
    where = f"cell {spec.cell_ids[c]}"
    return CheckResult(name, bool(ok), worst, tol.pose_m, t, where,
                       f"largest cell offset from the {name} pose {worst:.3g} m at t = {t:.3f} s, {where} "
                       f"({'<=' if ok else 'exceeds'} {tol.pose_m:.3g} m)", "m")


def check_start(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    return _pose_check("start", spec, s.positions[0], pose_positions(spec.start, spec.reference), float(s.t[0]), tol)


def check_goal(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    wanted = goal_positions(spec.goal, s.positions[-1], spec.reference)
    return _pose_check("goal", spec, s.positions[-1], wanted, float(s.t[-1]), tol)


def check_rest_at_ends(spec: CheckSpec, s: SampledPlan, tol: Tolerances) -> CheckResult:
    """The end at rest and the start at rest (or at the request's start velocity), from
    positions: with |a| <= a_max, a cell's mean velocity over the first (last) interval differs
    from its velocity at the end by at most a_max dt / 2 (5 mm/s at 50 Hz for a_max = 0.5 m/s^2)."""
    out = []
    v_start = spec.start_velocity if spec.start_velocity is not None else np.zeros_like(s.positions[0])
    for k0, k1, t_end, v_end in ((0, 1, s.t[0], v_start), (-1, -2, s.t[-1], np.zeros_like(v_start))):
        dt = abs(s.t[k1] - s.t[k0])
        sign = 1.0 if k1 > k0 else -1.0
        mean = np.linalg.norm(sign * (s.positions[k1] - s.positions[k0]) / dt - v_end, axis=-1)
        c = int(np.argmax(mean))
        out.append((float(mean[c]), spec.a_max * dt / 2, float(t_end), c))
    worst, limit, t, c = max(out, key=lambda o: o[0] / o[1])
    ok = worst <= limit * (1 + tol.limit_rel) + 1e-12
    where = f"cell {spec.cell_ids[c]}"
    first = t == s.t[0]
    wanted = "its start velocity" if first and spec.start_velocity is not None else "at rest"
    return CheckResult("rest_at_ends", bool(ok), worst, limit, t, where,
                       f"mean velocity over the {'first' if first else 'last'} interval differs by {worst:.3g} m/s ({where}) "
                       f"from {wanted}; with |a| <= a_max it is <= a_max dt / 2 = {limit:.3g} m/s", "m/s")
