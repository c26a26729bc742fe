"""The vehicle's measured state: the latest motion-capture poses, and the pose fitted to them.

``MocapCache`` subscribes to every cell's motion capture (``keys.mocap_pose_key``) and keeps,
per cell, the poses of the last ``window_s`` seconds (stamped with their receive time).
``measure_start`` checks that every cell of the vehicle has a fresh pose, estimates each
cell's velocity, mean position and noise over the rest window (``runtime.vehicle.rest_window``: the
thresholds follow from the measured noise), refuses a cell that moves, and fits the six
coordinates to the window means (``planner.model.affine_fit``: the residual limit grows by each
cell's noise allowance; strains beyond the vehicle's bounds by no more than that are
clipped); ``resolve_current_start`` turns a request table with ``start = "current"`` into one
with the fitted start. Units: m, s.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from planner.errors import BadInput
from planner.model.affine_fit import DEFAULT_MAX_RESIDUAL_M, AffineFit, NotAffine, fit_pose
from planner.model.pose import Pose
from planner.model.vehicle import Vehicle
from planner.request.parse import request_from_table, wants_current_start, with_start
from runtime import keys
from runtime.vehicle.rest_window import MIN_SAMPLES, CellWindow, cell_window, rest_problem
from runtime.wire import MocapPose, WireError

CACHE_WINDOW_S = 5.0  # the poses a MocapCache keeps (s): a rest window, or more when the poses come slowly


class NoMeasuredState(BadInput):
    """The motion capture of a cell is missing or stale, or the vehicle moves (exit code 2)."""


class VehicleMoving(NoMeasuredState):
    """A cell moved more than the rest tolerance over the rest window (exit code 2)."""


class TooFewPoses(NoMeasuredState):
    """Not enough poses of a cell yet to tell whether it is at rest (exit code 2; worth waiting for)."""


@dataclass(frozen=True)
class MeasureSettings:
    """``max_age_s``: the newest pose of each cell must be younger than this (s, receive time);
    ``rest_window_s``: the window (s, capture time) over which each cell's velocity, mean
    position and noise are estimated; ``rest_speed_m_s``: slower than this a cell counts as at
    rest; ``z``: how many standard errors an estimate may be off before a test fails
    (``runtime.vehicle.rest_window``: exp(-z^2/2) = 3.7e-6 for 5); ``noise_floor_m``: the motion
    capture's own noise (m, 1 sigma per axis), the least noise assumed; ``max_noise_m``: a cell
    scattering more is moving or shaking; ``max_residual_m``: largest distance of a cell from
    the affine fit of the window means, plus ``z`` standard errors of its mean; ``wait_s``: how
    long ``measure_start`` waits for fresh poses of every cell."""

    max_age_s: float = 0.5
    rest_window_s: float = 2.0
    rest_speed_m_s: float = 0.005
    z: float = 5.0
    noise_floor_m: float = 0.001
    max_noise_m: float = 0.03
    max_residual_m: float = DEFAULT_MAX_RESIDUAL_M
    wait_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("max_age_s", "rest_window_s", "rest_speed_m_s", "z", "noise_floor_m", "max_noise_m", "max_residual_m",
                     "wait_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                raise BadInput(f"measured state: {name} must be a finite number > 0, got {v!r}")
        if self.rest_window_s > CACHE_WINDOW_S:
            raise BadInput(f"measured state: rest_window_s must be <= {CACHE_WINDOW_S:g} s (the cache's window), "
                           f"got {self.rest_window_s!r}")


class MocapCache:
    """The last ``window_s`` s of motion-capture poses of every cell seen (thread-safe)."""

    def __init__(self, session: Any, window_s: float = CACHE_WINDOW_S, clock=time.monotonic) -> None:
        self._clock = clock
        self._window = window_s
        self._cond = threading.Condition()
        self._poses: dict[int, deque[tuple[float, MocapPose]]] = {}
        prefix = keys.mocap_pose_key(0).rsplit("/", 1)[0]
        self._sub = session.declare_subscriber(f"{prefix}/*", self._on_sample)

    def close(self) -> None:
        self._sub.undeclare()

    undeclare = close  # declared with a session like its other entities

    def __enter__(self) -> MocapCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_sample(self, sample: Any) -> None:
        try:
            cell = int(str(sample.key_expr).rsplit("/", 1)[1])
            pose = MocapPose.from_bytes(sample.payload.to_bytes())
        except (ValueError, WireError):
            return  # a malformed pose is not a pose; the agents count those
        now = self._clock()
        with self._cond:
            q = self._poses.setdefault(cell, deque())
            q.append((now, pose))
            while q and now - q[0][0] > self._window:
                q.popleft()
            self._cond.notify_all()

    def now(self) -> float:
        """The cache's clock (s): receive times are on it."""
        return self._clock()

    def latest(self) -> dict[int, tuple[float, MocapPose]]:
        """{cell: (receive time on ``clock``, pose)} of the newest pose of each cell seen."""
        with self._cond:
            return {c: q[-1] for c, q in self._poses.items() if q}

    def history(self, cell: int) -> list[tuple[float, MocapPose]]:
        with self._cond:
            return list(self._poses.get(cell, ()))

    def wait(self, predicate: Any, timeout_s: float) -> bool:
        """Wait until ``predicate()`` holds (checked at every pose received; it may read the
        cache); whether it did within ``timeout_s``."""
        with self._cond:
            return self._cond.wait_for(predicate, timeout_s)

    def wait_fresh(self, cells: tuple[int, ...], max_age_s: float, timeout_s: float, span_s: float = 0.0,
                   since: float | None = None) -> bool:
        """Wait until every cell of ``cells`` has a pose younger than ``max_age_s`` and poses
        received over at least the last ``span_s`` (enough history to tell whether it moves),
        counting only poses received at or after ``since`` (on ``clock``; e.g. after homing)."""
        def fresh() -> bool:
            now = self._clock()
            for c in cells:
                q = [rx for rx, _ in self._poses.get(c, ()) if since is None or rx >= since]
                if not q or now - q[-1] > max_age_s or now - q[0] < span_s:
                    return False
            return True

        with self._cond:
            return self._cond.wait_for(fresh, timeout_s)


def measure_start(cache: MocapCache, vehicle: Vehicle, settings: MeasureSettings = MeasureSettings(), *,
                  near: Pose | None = None, cells: tuple[int, ...] | None = None, clip_strains: bool = True,
                  since: float | None = None) -> AffineFit:
    """The vehicle's pose fitted to the window means of its fresh motion capture, at rest;
    ``NoMeasuredState`` naming the cell without a fresh pose or enough of them,
    ``VehicleMoving`` the one that moves, ``NotAffine`` the worst cell or the strain beyond
    the bounds. ``cells``: only these (e.g. the powered ones; default every cell); ``since``:
    only poses received from then on (the cache's clock), e.g. after the elbows moved."""
    windows = rest_windows(cache, cells or vehicle.ids, settings, since)
    return fit_pose(vehicle, {c: w.mean for c, w in windows.items()}, max_residual_m=settings.max_residual_m, near=near,
                    noise_m={c: settings.z * w.se_mean for c, w in windows.items()}, clip_strains=clip_strains)


def rest_windows(cache: MocapCache, cells: tuple[int, ...], settings: MeasureSettings,
                 since: float | None = None) -> dict[int, CellWindow]:
    """Every cell's estimates over the rest window (poses received from ``since`` on), after
    checking that each has a fresh pose and that none moves (``NoMeasuredState`` /
    ``VehicleMoving`` naming the cell)."""
    w_s = settings.rest_window_s
    # a fresh cache (or one just after ``since``) needs a window of history first: wait for what
    # is missing of it on top of ``wait_s`` (nothing more for a cell never heard beside others)
    wait = settings.wait_s + max(0.0, w_s - _heard_s(cache, cells, since))
    cache.wait_fresh(cells, settings.max_age_s, wait, span_s=w_s, since=since)
    latest = cache.latest()
    now = cache.now()
    for c in cells:
        if c not in latest:
            raise NoMeasuredState(f"cell {c}: no motion capture on {keys.mocap_pose_key(c)} within {wait:.1f} s")
        age = now - latest[c][0]
        if age > settings.max_age_s:
            raise NoMeasuredState(f"cell {c}: newest motion capture is {age:.2f} s old (limit {settings.max_age_s:g} s)")
    out = {}
    for c in cells:
        history = [(rx, p) for rx, p in cache.history(c) if since is None or rx >= since]
        if not history or now - history[0][0] < w_s:
            heard = now - history[0][0] if history else 0.0
            raise NoMeasuredState(f"cell {c}: motion capture heard for {heard:.2f} s only, "
                                  f"{w_s:g} s are needed to tell whether the vehicle is at rest")
        w = cell_window(c, [(p.t, p.p[0], p.p[1]) for _, p in history], w_s, settings.noise_floor_m, CACHE_WINDOW_S)
        if w is None:
            n = sum(1 for _, p in history if p.t >= history[-1][1].t - CACHE_WINDOW_S)
            raise TooFewPoses(f"cell {c}: {n} motion-capture poses in the last {CACHE_WINDOW_S:g} s, {MIN_SAMPLES} are needed "
                              f"to tell whether the vehicle is at rest")
        problem = rest_problem(w, settings.rest_speed_m_s, settings.z, settings.max_noise_m)
        if problem:
            raise VehicleMoving(f"cell {c}: {problem}; planning from the current state needs the vehicle stopped")
        out[c] = w
    return out


def _heard_s(cache: MocapCache, cells: tuple[int, ...], since: float | None) -> float:
    """How long (s) the longest-heard of ``cells`` has been heard (poses received from ``since``)."""
    now, out = cache.now(), 0.0
    for c in cells:
        rx = [t for t, _ in cache.history(c) if since is None or t >= since]
        if rx:
            out = max(out, now - rx[0])
    return out


def resolve_current_start(table: Mapping[str, Any], cache: MocapCache, settings: MeasureSettings = MeasureSettings(), *,
                          allow_paths: bool = False, since: float | None = None) -> tuple[dict[str, Any], AffineFit | None]:
    """``table`` with ``start = "current"`` replaced by the fitted pose, and the fit (None when
    the table gives its start). The vehicle and goal are read from the table itself;
    ``since``: as ``measure_start``'s."""
    if not wants_current_start(table):
        return dict(table), None
    probe = request_from_table({k: v for k, v in table.items() if k != "start"}, allow_paths=allow_paths)
    try:
        fit = measure_start(cache, probe.vehicle, settings, near=probe.goal, since=since)
    except (NoMeasuredState, NotAffine) as exc:
        raise type(exc)(f'start = "current": {exc}') from None
    return with_start(table, fit.pose), fit


__all__ = ["CACHE_WINDOW_S", "MeasureSettings", "MocapCache", "NoMeasuredState", "TooFewPoses", "VehicleMoving", "measure_start", "resolve_current_start",
           "rest_windows"]
