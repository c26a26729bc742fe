"""A generated family of planning scenarios for the planner benchmark (seeded, reproducible).

Per vehicle (four_cell, seven_cell, the 16-cell subdivided vehicle), with every length in
units of the vehicle (its side ``L``, circumradius ``rho``, narrowest admissible width
``w_min = lambda_min h + 2 (r + clearance)``):

- ``door``: a wall with a door 0 to 1 m wider than ``w_min`` (one exactly ``w_min``: the
  pre-check must call it infeasible), the
  whole scene turned by 0-90 degrees against the vehicle's start orientation;
- ``slot``: a long diagonal passage (a thick wall at 30-60 degrees), narrower than the
  unsqueezed vehicle: squeeze and rotation;
- ``lturn`` / ``sbend``: rooms joined by one or three corridor legs at right angles;
- ``open``: one room and a Table-I-like goal (strains, rotation, strain axis, translation);
- ``elbow``: one room, slow elbows (0.2-0.5 rad/s) and a strong reshape with a large rotation:
  the elbow rate, the elbow minimum and the smaller strain bind.

``python bench/scenario_family.py [--seed S]`` prints the list; ``family(seed)`` returns
``[(name, request table)]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from itertools import pairwise
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from planner.constraints import narrowest_width  # noqa: E402
from planner.model.vehicle import Vehicle, load_vehicle, subdivided_vehicle  # noqa: E402

DEFAULT_SEED = 20261215
CLEARANCE = 0.05


def _vehicles() -> list[Vehicle]:
    return [load_vehicle("four_cell"), load_vehicle("seven_cell"), subdivided_vehicle(3)]


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _box(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _turned(regions: list[list[list[float]]], theta: float) -> list[dict]:
    R = _rot(theta)
    return [{"vertices": [[float(v) for v in R @ np.array(p)] for p in reg]} for reg in regions]


def _sizes(v: Vehicle) -> tuple[float, float, float, float]:
    refs = v.boundary_reference
    side = float(np.linalg.norm(refs[1] - refs[0]))
    rho = float(np.linalg.norm(refs, axis=1).max()) + v.cell_radius
    w_min = narrowest_width(v, CLEARANCE)  # the planner's own bound: with elbow limits when they bind
    w_ref = v.min_altitude + 2 * (v.cell_radius + CLEARANCE)
    return side, rho, w_min, w_ref


def _base(v: Vehicle) -> dict:
    return {"vehicle": v.to_table(), "limits": {"clearance": CLEARANCE}}


def door(v: Vehicle, slack: float, theta: float, wall: float = 0.3) -> dict:
    """Rooms either side of a wall with a door ``slack`` wider than w_min, turned by theta."""
    side, rho, w_min, _ = _sizes(v)
    w = w_min + slack
    R = 2 * rho + 1.0  # room half-size
    Y = 2 * rho + 0.5  # the door region reaches this far into each room
    regions = [
        _box(-R, -wall / 2 - 2 * R, R, -wall / 2),
        _box(-w / 2, -wall / 2 - Y, w / 2, wall / 2 + Y),
        _box(-R, wall / 2, R, wall / 2 + 2 * R),
    ]
    start = _rot(theta) @ np.array([0.0, -wall / 2 - 1.2 * rho - 0.3])
    goal = _rot(theta) @ np.array([0.0, wall / 2 + 1.2 * rho + 0.3])
    return {**_base(v), "start": {"d": start.tolist()}, "goal": {"lambda1": 1.0, "lambda2": 1.0, "d": goal.tolist()},
            "corridor": _turned(regions, theta)}


def slot(v: Vehicle, fraction: float, theta: float) -> dict:
    """A passage ``L`` long at angle theta, its width a ``fraction`` of the way from w_min to
    the unsqueezed width: the vehicle squeezes and turns to pass."""
    side, rho, w_min, w_ref = _sizes(v)
    w = w_min + fraction * (w_ref - w_min)
    return {**door(v, w - w_min, theta, wall=side), "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0,
                                                              "d": (_rot(theta) @ np.array([0.0, side / 2 + 1.2 * rho + 0.3])).tolist()}}


def legs(v: Vehicle, width_fraction: float, turns: int, goal_rotation: float | None) -> dict:
    """``turns`` + 1 corridor legs at right angles (alternating +x, +y), each ``3 rho`` long,
    as wide as the unsqueezed vehicle plus up to 0.5 m: the vehicle squeezes at each corner,
    where consecutive legs overlap in a square. Start at the first leg's end in the
    reference shape; goal at the last leg's end, unsqueezed, rotated by ``goal_rotation``
    (rad) or free."""
    side, rho, w_min, w_ref = _sizes(v)
    w = w_ref + 0.005 + width_fraction * 0.5
    leg = 3 * rho
    pts = [np.zeros(2)]
    for k in range(turns + 1):
        pts.append(pts[-1] + (np.array([leg, 0.0]) if k % 2 == 0 else np.array([0.0, leg])))
    end = rho + CLEARANCE + 0.1
    regions = []
    for k, (a, b) in enumerate(pairwise(pts)):
        along = (b - a) / leg
        across = np.array([-along[1], along[0]])
        pad_a = end if k == 0 else w / 2
        pad_b = end if k == turns else w / 2
        corners = [a - pad_a * along - w / 2 * across, b + pad_b * along + w / 2 * across]
        lo, hi = np.minimum(*corners), np.maximum(*corners)
        regions.append(_box(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))
    refs = v.boundary_reference
    centre = (refs.min(axis=0) + refs.max(axis=0)) / 2  # the start's bounding box centred in the first leg
    # the goal's bounding box centred in the last leg, for the rotation that lines the vehicle
    # up with it (a quarter turn per leg), also when the goal leaves the rotation free
    turn = goal_rotation if goal_rotation is not None else math.pi / 2  # the last leg runs along +y
    turned = refs @ _rot(turn).T
    goal = {"lambda1": 1.0, "lambda2": 1.0, "d": (pts[-1] - (turned.min(axis=0) + turned.max(axis=0)) / 2).tolist()}
    if goal_rotation is not None:
        goal["sigma_r"] = goal_rotation
    return {**_base(v), "start": {"d": (-centre).tolist()}, "goal": goal, "corridor": [{"vertices": r} for r in regions]}


def open_field(v: Vehicle, rng: np.random.Generator) -> dict:
    """One room, a goal with every coordinate given (the paper's Table I kind)."""
    side, rho, _, _ = _sizes(v)
    lo = v.lambda_min + 0.05
    l1, l2 = (float(x) for x in rng.uniform(lo, 1.0, 2))
    d = rng.uniform(-1.0, 1.0, 2) * side
    half = float(np.abs(d).max()) + rho + 1.0
    return {**_base(v), "goal": {"lambda1": l1, "lambda2": l2, "sigma_r": float(rng.uniform(-1.0, 1.0)),
                                 "sigma_d": float(rng.uniform(0.0, math.pi)), "d": d.tolist()},
            "corridor": [{"vertices": _box(-half, -half, half, half)}]}


def slow_elbows(v: Vehicle, rng: np.random.Generator, rate: float) -> dict:
    """One room, elbows limited to ``rate`` (rad/s), a strong reshape (one strain near
    lambda_min) with a large rotation: the elbow rate binds, and the elbow minimum or the
    smaller strain with it."""
    side, rho, _, _ = _sizes(v)
    lo = v.lambda_min
    while True:  # a goal shape whose elbows are inside their limits (by 0.5 deg)
        l1 = float(rng.uniform(lo + 0.005, lo + 0.08))
        l2 = float(rng.choice([l1, float(rng.uniform(l1, 1.0))]))
        sd = float(rng.uniform(0.0, math.pi))
        if _elbows_inside(v, l1, l2, sd, math.radians(0.5)):
            break
    d = rng.uniform(-0.5, 0.5, 2) * side
    half = float(np.abs(d).max()) + rho + 1.0
    return {**_base(v), "limits": {"clearance": CLEARANCE, "elbow_rate_max": rate},
            "goal": {"lambda1": l1, "lambda2": l2, "sigma_r": float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 2.5)),
                     "sigma_d": sd, "d": d.tolist()},
            "corridor": [{"vertices": _box(-half, -half, half, half)}]}


def _elbows_inside(v: Vehicle, l1: float, l2: float, sd: float, margin: float) -> bool:
    """Every elbow of the shape ``U(l1, l2, sd)`` within its limits less ``margin`` (rad)."""
    q = _rot(sd) @ np.diag([l1, l2]) @ _rot(-sd)
    ref = {c.id: np.array(c.reference) for c in v.cells}
    lim = v.limits
    for link in v.links:
        reach = link.reach(v.cell_radius)
        angle = 2 * math.asin(min(1.0, float(np.linalg.norm(q @ (ref[link.cell] - ref[link.neighbor]))) / (2 * reach)))
        if not lim.elbow_min + margin <= angle <= lim.elbow_max - margin:
            return False
    return True


def elbow_family(seed: int = DEFAULT_SEED) -> list[tuple[str, dict]]:
    """The members where elbow rates, elbow minima and the smaller strain bind (their own
    random stream: the other members do not change)."""
    rng = np.random.default_rng(seed + 23)
    out = []
    for v in _vehicles()[:2]:
        tag = f"{len(v.cells)}c"
        for k, rate in enumerate((0.2, 0.3, 0.5, 0.5)):
            out.append((f"elbow-{tag}-{k}", slow_elbows(v, rng, rate)))
    return out


def family(seed: int = DEFAULT_SEED) -> list[tuple[str, dict]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[str, dict]] = []
    for v in _vehicles():
        tag = f"{len(v.cells)}c"
        slacks = [0.0] + list(rng.uniform(0.002, 1.0, 7))
        for k, slack in enumerate(slacks):
            theta = float(rng.uniform(0.0, math.pi / 2))
            out.append((f"door-{tag}-{k}", door(v, float(slack), theta)))
        for k in range(4):
            out.append((f"slot-{tag}-{k}", slot(v, float(rng.uniform(0.15, 0.7)), float(rng.uniform(math.pi / 6, math.pi / 3)))))
        for k in range(2):
            out.append((f"lturn-{tag}-{k}", legs(v, float(rng.uniform(0.0, 1.0)), 1, math.pi / 2 if k else None)))
            out.append((f"sbend-{tag}-{k}", legs(v, float(rng.uniform(0.0, 1.0)), 3, math.pi / 2 if k else None)))
        for k in range(5):
            out.append((f"open-{tag}-{k}", open_field(v, rng)))
    return out + elbow_family(seed)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = ap.parse_args()
    for name, table in family(args.seed):
        print(name, len(table["corridor"]), "regions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
