"""Helpers for the verifier tests: base plans and consistent plan mutations (no tests here).

Mutations keep a plan self-consistent (cells = Q(q) a_i + d everywhere) except where a test
breaks one thing on purpose. They use the planner's own kinematics (an independent
implementation from the verifier's) to rebuild cells from coordinates.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from planner.api import Planner
from planner.model.kinematics import Mat2, cell_positions, coordinates_series, q_matrix
from planner.model.vehicle import load_vehicle
from planner.request.parse import load_request

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ("paper_experiment", "paper_simulation", "door", "corridor_turn")
LINEAR_SCENARIOS = ("paper_experiment", "paper_simulation")


def scenario_path(name: str) -> Path:
    return ROOT / "configs" / "scenarios" / f"{name}.toml"


def plan_scenario(name: str, method: str, duration: float | None = None) -> dict:
    result = Planner().plan(load_request(scenario_path(name)), method=method, duration=duration)
    assert result.plan is not None, f"{name}/{method}: {result.status} {result.message}"
    return result.plan


def vehicle_of(doc: dict):
    return load_vehicle(doc["request"]["vehicle"])


def channels_of(doc: dict) -> np.ndarray:
    """(T, 6) channels (Q11, Q12, Q21, Q22, d1, d2) from the plan's coordinates."""
    q = np.asarray(doc["samples"]["q"], dtype=float)
    m = q_matrix(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return np.stack([*m, q[:, 4], q[:, 5]], axis=1)


def _cubic(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of x (T, K) at times tq, slopes by central differences."""
    slope = np.gradient(x, t, axis=0, edge_order=2)
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[k + 1] - t[k]
    u = ((tq - t[k]) / h)[:, None]
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * x[k] + h10 * h[:, None] * slope[k] + h01 * x[k + 1] + h11 * h[:, None] * slope[k + 1]


def with_channels(doc: dict, t: np.ndarray, x: np.ndarray) -> dict:
    """A copy of ``doc`` whose samples are the channels ``x`` at times ``t`` (cells, q,
    velocities, elbows rebuilt consistently; derived arrays by finite differences)."""
    vehicle = vehicle_of(doc)
    out = copy.deepcopy(doc)
    m = Mat2(*x[:, :4].T)
    start = np.asarray(doc["samples"]["q"][0], dtype=float)
    q = coordinates_series(m, x[:, 4], x[:, 5], start=start)
    pos = cell_positions(m, x[:, 4], x[:, 5], vehicle.reference)
    vel = np.gradient(pos, t, axis=0, edge_order=2)
    acc = np.gradient(vel, t, axis=0, edge_order=2)
    index = {c.id: k for k, c in enumerate(vehicle.cells)}
    s = out["samples"]
    s["t"] = t.tolist()
    s["q"] = q.tolist()
    s["cells"] = {str(c.id): pos[:, k].tolist() for k, c in enumerate(vehicle.cells)}
    s["cell_velocity"] = {str(c.id): vel[:, k].tolist() for k, c in enumerate(vehicle.cells)}
    s["cell_acceleration"] = {str(c.id): acc[:, k].tolist() for k, c in enumerate(vehicle.cells)}
    elbows, rates = {}, {}
    for link in vehicle.links:
        dist = np.linalg.norm(pos[:, index[link.cell]] - pos[:, index[link.neighbor]], axis=-1)
        th = 2 * np.arcsin(np.clip(dist / (2 * link.reach(vehicle.cell_radius)), -1, 1))
        elbows[link.name] = th.tolist()
        rates[link.name] = np.gradient(th, t).tolist()
    s["elbows"], s["elbow_rates"] = elbows, rates
    out["duration"] = float(t[-1])
    return out


def retimed(doc: dict, warp, duration: float) -> dict:
    """The same path on a new uniform grid over ``duration``: sample k is the old plan at
    time ``warp(t_k)`` (cubic interpolation of the channels)."""
    rate = doc["samples"]["rate_hz"]
    n = int(round(duration * rate))
    t = np.arange(n + 1) / rate
    t[-1] = duration
    t_old = np.asarray(doc["samples"]["t"], dtype=float)
    tq = np.clip(warp(t), 0.0, t_old[-1])
    return with_channels(doc, t, _cubic(t_old, channels_of(doc), tq))


def slowed(doc: dict, factor: float) -> dict:
    """The plan slowed down by ``factor`` (speeds / factor, accelerations / factor^2)."""
    rate = doc["samples"]["rate_hz"]
    duration = round(doc["duration"] * factor * rate) / rate
    k = doc["duration"] / duration
    return retimed(doc, lambda t: t * k, duration)


def sped_up_segment(doc: dict, center: float, width: float, eps: float) -> dict:
    """Run the plan faster by (1 + eps) around ``center`` (s) and slower on both sides within
    ``width`` (s): s(t) = t + eps w phi((t - c) / w), phi' = (cos 2 pi u + cos 4 pi u) / 2, so s is
    C^2, the same path, the same start, goal and duration."""

    def warp(t: np.ndarray) -> np.ndarray:
        u = np.clip((t - center) / width, -0.5, 0.5)
        phi = (np.sin(2 * np.pi * u) / (2 * np.pi) + np.sin(4 * np.pi * u) / (4 * np.pi)) / 2
        return t + eps * width * phi

    return retimed(doc, warp, doc["duration"])


def squeezed(doc: dict, center: float, width: float, target: np.ndarray) -> dict:
    """Blend the stretch U of Q = R U toward U(target) (target = lambda1, lambda2, sigma_d)
    with a cos^2 bump of total ``width`` (s) around ``center``; R and d unchanged. Blending U,
    not the coordinates, stays continuous where the plan swaps lambda1/lambda2."""
    t = np.asarray(doc["samples"]["t"], dtype=float)
    x = channels_of(doc)
    q = x[:, :4].reshape(-1, 2, 2)
    ang = np.arctan2(q[:, 1, 0] - q[:, 0, 1], q[:, 0, 0] + q[:, 1, 1])
    c, s_ = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)
    u = np.swapaxes(rot, -1, -2) @ q
    ut = np.array(q_matrix(target[0], target[1], 0.0, target[2])).reshape(2, 2)
    b = np.cos(np.pi * np.clip((t - center) / width, -0.5, 0.5)) ** 2
    qn = rot @ ((1 - b)[:, None, None] * u + b[:, None, None] * ut)
    return with_channels(doc, t, np.concatenate([qn.reshape(-1, 4), x[:, 4:6]], axis=1))


def set_everywhere(doc: dict, key: str, value) -> None:
    """Set a top-level copy (limits, corridor, goal, ...) and the embedded request's copy."""
    doc[key] = copy.deepcopy(value)
    doc["request"][key] = copy.deepcopy(value)


def positions(doc: dict, cell_ids: list[str] | None = None) -> np.ndarray:
    cells = doc["samples"]["cells"]
    ids = cell_ids or list(cells)
    return np.stack([np.asarray(cells[c], dtype=float) for c in ids], axis=1)


def speeds(doc: dict) -> np.ndarray:
    """(T, N) speeds of the plan's own sampled velocities."""
    v = np.stack([np.asarray(x, dtype=float) for x in doc["samples"]["cell_velocity"].values()], axis=1)
    return np.linalg.norm(v, axis=-1)


def reference_vectors(vehicle) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Link names, link reference vectors (L, 2) and reaches (L,)."""
    ref = {c.id: np.array(c.reference) for c in vehicle.cells}
    names = [l.name for l in vehicle.links]
    vec = np.array([ref[l.cell] - ref[l.neighbor] for l in vehicle.links])
    reach = np.array([l.reach(vehicle.cell_radius) for l in vehicle.links])
    return names, vec, reach


def squeeze_target(vehicle, current: np.ndarray, lam_low: float) -> np.ndarray:
    """(lambda1, lambda2, sigma_d) with lambda2 = lam_low, as close as possible to the current
    coordinates ``current`` (a q row), keeping every link within its elbow limits and every
    pair of cells beyond 2r with a 1 % margin (search over sigma_d and lambda1)."""
    _, vec, reach = reference_vectors(vehicle)
    ref = vehicle.reference
    ii, jj = np.triu_indices(len(ref), 1)
    pairs = ref[ii] - ref[jj]
    lim = vehicle.limits
    lo, hi = 2 * reach * math.sin(lim.elbow_min / 2), 2 * reach * math.sin(lim.elbow_max / 2)
    two_r = 2 * vehicle.cell_radius
    best, arg = np.inf, None
    for lam1 in np.linspace(max(current[0], current[1]), 1.0, 6):
        for delta in np.linspace(-np.pi / 2, np.pi / 2, 181):
            sd = current[3] + delta
            m = q_matrix(lam1, lam_low, current[2], sd)
            ln = np.hypot(m.m11 * vec[:, 0] + m.m12 * vec[:, 1], m.m21 * vec[:, 0] + m.m22 * vec[:, 1])
            pd = np.hypot(m.m11 * pairs[:, 0] + m.m12 * pairs[:, 1], m.m21 * pairs[:, 0] + m.m22 * pairs[:, 1])
            margin = min(((ln - lo) / lo).min(), ((hi - ln) / hi).min(), ((pd - two_r) / two_r).min())
            cost = abs(delta) + abs(lam1 - current[0])
            if margin > 0.01 and cost < best:
                best, arg = cost, np.array([lam1, lam_low, sd])
    assert arg is not None, "no squeeze direction keeps elbows and pairs within limits"
    return arg
