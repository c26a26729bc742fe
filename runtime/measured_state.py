"""The vehicle's measured state: the latest motion-capture poses, and the pose fitted to them.

``MocapCache`` subscribes to every cell's motion capture (``keys.mocap_pose_key``) and keeps,
per cell, the poses of the last ``window_s`` seconds (stamped with their receive time).
``measure_start`` fits the six coordinates to the fresh poses (``planner.affine_fit``) after
checking that every cell of the vehicle has one and that the vehicle is at rest;
``resolve_current_start`` turns a request table with ``start = "current"`` into one with the
fitted start. Units: m, s.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from planner.affine_fit import DEFAULT_MAX_RESIDUAL_M, AffineFit, NotAffine, fit_pose
from planner.errors import BadInput
from planner.request import Pose, request_from_table, wants_current_start, with_start
from planner.vehicle import Vehicle
from runtime import keys
from runtime.wire import MocapPose, WireError


class NoMeasuredState(BadInput):
    """The motion capture of a cell is missing or stale, or the vehicle moves (exit code 2)."""


class VehicleMoving(NoMeasuredState):
    """A cell moved more than the rest tolerance over the rest window (exit code 2)."""


@dataclass(frozen=True)
class MeasureSettings:
    """``max_age_s``: the newest pose of each cell must be younger than this (s, receive time);
    ``rest_window_s`` / ``rest_tolerance_m``: at rest when no cell moved more than the tolerance
    over the window; ``max_residual_m``: largest distance of a cell from the affine fit;
    ``wait_s``: how long ``measure_start`` waits for fresh poses of every cell."""

    max_age_s: float = 0.5
    rest_window_s: float = 0.3
    rest_tolerance_m: float = 0.01
    max_residual_m: float = DEFAULT_MAX_RESIDUAL_M
    wait_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("max_age_s", "rest_window_s", "rest_tolerance_m", "max_residual_m", "wait_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
                raise BadInput(f"measured state: {name} must be a finite number > 0, got {v!r}")


class MocapCache:
    """The last ``window_s`` s of motion-capture poses of every cell seen (thread-safe)."""

    def __init__(self, session: Any, window_s: float = 1.0, clock=time.monotonic) -> None:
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

    def wait_fresh(self, cells: tuple[int, ...], max_age_s: float, timeout_s: float, span_s: float = 0.0) -> bool:
        """Wait until every cell of ``cells`` has a pose younger than ``max_age_s`` and poses
        received over at least the last ``span_s`` (enough history to tell whether it moves)."""
        def fresh() -> bool:
            now = self._clock()
            return all(self._poses.get(c) and now - self._poses[c][-1][0] <= max_age_s
                       and now - self._poses[c][0][0] >= span_s for c in cells)

        with self._cond:
            return self._cond.wait_for(fresh, timeout_s)


def measure_start(cache: MocapCache, vehicle: Vehicle, settings: MeasureSettings = MeasureSettings(), *,
                  near: Pose | None = None) -> AffineFit:
    """The vehicle's pose fitted to its fresh motion capture, at rest; ``NoMeasuredState`` naming
    the cell without a fresh pose or the one that moves, ``NotAffine`` naming the worst cell."""
    cells = vehicle.ids
    cache.wait_fresh(cells, settings.max_age_s, settings.wait_s, span_s=settings.rest_window_s)
    latest = cache.latest()
    now = cache.now()
    for c in cells:
        if c not in latest:
            raise NoMeasuredState(f"cell {c}: no motion capture on {keys.mocap_pose_key(c)} within {settings.wait_s:g} s")
        age = now - latest[c][0]
        if age > settings.max_age_s:
            raise NoMeasuredState(f"cell {c}: newest motion capture is {age:.2f} s old (limit {settings.max_age_s:g} s)")
    for c in cells:
        history = cache.history(c)
        if now - history[0][0] < settings.rest_window_s:
            raise NoMeasuredState(f"cell {c}: motion capture heard for {now - history[0][0]:.2f} s only, "
                                  f"{settings.rest_window_s:g} s are needed to tell whether the vehicle is at rest")
        recent = [p.p for t, p in history if now - t <= settings.rest_window_s]
        last = recent[-1]
        moved = max(((x - last[0]) ** 2 + (y - last[1]) ** 2) ** 0.5 for x, y in recent)
        if moved > settings.rest_tolerance_m:
            raise VehicleMoving(f"cell {c}: moved {moved:.3f} m in the last {settings.rest_window_s:g} s "
                                  f"(at rest: <= {settings.rest_tolerance_m:g} m); planning from the current state needs "
                                  f"the vehicle stopped")
    return fit_pose(vehicle, {c: latest[c][1].p for c in cells}, max_residual_m=settings.max_residual_m, near=near)


def resolve_current_start(table: Mapping[str, Any], cache: MocapCache, settings: MeasureSettings = MeasureSettings(), *,
                          allow_paths: bool = False) -> tuple[dict[str, Any], AffineFit | None]:
    """``table`` with ``start = "current"`` replaced by the fitted pose, and the fit (None when
    the table gives its start). The vehicle and goal are read from the table itself."""
    if not wants_current_start(table):
        return dict(table), None
    probe = request_from_table({k: v for k, v in table.items() if k != "start"}, allow_paths=allow_paths)
    try:
        fit = measure_start(cache, probe.vehicle, settings, near=probe.goal)
    except (NoMeasuredState, NotAffine) as exc:
        raise type(exc)(f'start = "current": {exc}') from None
    return with_start(table, fit.pose), fit


__all__ = ["MeasureSettings", "MocapCache", "NoMeasuredState", "VehicleMoving", "measure_start", "resolve_current_start"]
