"""Elbow homing: bring the servo elbows to given angles with the robots held still.

The unpowered cells are placed by their elbows, and a servo gateway that has just started
holds its servos wherever they are (the emulator's at 90 deg), so the vehicle is not in an
affine shape until the elbows are moved. ``home_elbows`` arms a "home" plan id (the agents,
which get no setpoints for it, keep their robots at rest) and streams one target of elbow
angles until the gateway measures every angle within ``tolerance_rad``. Used by ``atugv goto``
(angles of the shape fitted to the powered cells) and by ``atugv demo`` (the plan's first
angles). Units: rad, s.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from planner.errors import SolverFailure
from runtime import keys
from runtime.termination import sleep_unless
from runtime.wire import Arm, ElbowSetpoints, ElbowState, WireError

HOME_PERIOD_S = 0.02  # the home stream's period (the gateway's setpoint period)
HOME_LEAD_S = 0.1  # each home setpoint is due this long after it is sent: the gateway drops one applied more
# than a period after it is due, so a lead of one period left 40 ms for delivery on a loaded machine
ARM_REPEAT_TICKS = 5  # the Arm is put again every 5 periods (0.1 s) while homing: one put can miss a party (runtime.arming)


class HomingFailed(SolverFailure):
    """The elbows did not reach their targets in time (exit code 4)."""


class ElbowWatch:
    """The gateway's latest measured elbow angles (``keys.ELBOW_STATE``, ``ok`` only)."""

    def __init__(self, session: Any) -> None:
        self._cond = threading.Condition()
        self.angles: dict[str, float] = {}
        self._sub = session.declare_subscriber(keys.ELBOW_STATE, self._on)

    def _on(self, sample: Any) -> None:
        try:
            m = ElbowState.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        if m.ok:
            with self._cond:
                self.angles.update(m.angles)
                self._cond.notify_all()

    def latest(self) -> dict[str, float]:
        with self._cond:
            return dict(self.angles)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> ElbowWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def at_targets(measured: Mapping[str, float], target: Mapping[str, float], tolerance_rad: float) -> bool:
    return bool(measured) and all(abs(measured.get(k, 1e9) - v) <= tolerance_rad for k, v in target.items())


def home_elbows(session: Any, target: Mapping[str, float], measured: Callable[[], Mapping[str, float]], *,
                label: str, stop: threading.Event | None = None, timeout_s: float = 10.0, tolerance_rad: float = 0.02,
                check: Callable[[], None] = lambda: None, on_arm: Callable[[str], None] = lambda plan_id: None) -> bool:
    """Arm ``home-<label>`` and stream ``target`` until ``measured()`` is within ``tolerance_rad``
    of it; True when reached, False when ``stop`` was set; ``HomingFailed`` after ``timeout_s``.
    ``check`` runs every period (e.g. to notice a dead child process); ``on_arm(plan_id)`` is
    called just before the arm is published (nothing is armed when the elbows are already
    there), so that a caller that fails later knows it has something to disarm."""
    stop = stop or threading.Event()
    if at_targets(measured(), target, tolerance_rad):
        return True
    home_id = f"home-{label}"
    on_arm(home_id)
    now = time.time()
    arm = Arm(home_id, now, t=now).to_bytes()
    session.put(keys.CONTROL_ARM, arm)
    pub = session.declare_publisher(keys.ELBOW_SETPOINTS)
    deadline = time.monotonic() + timeout_s
    seq = 0
    try:
        while not stop.is_set():
            if seq and seq % ARM_REPEAT_TICKS == 0:  # a gateway that missed the Arm takes a repeat; one that took it ignores it
                session.put(keys.CONTROL_ARM, arm)
            pub.put(ElbowSetpoints(home_id, seq, time.time() + HOME_LEAD_S, dict(target)).to_bytes())
            seq += 1
            el = measured()
            if at_targets(el, target, tolerance_rad):
                return True
            if time.monotonic() > deadline:
                raise HomingFailed(f"elbows did not reach their targets within {timeout_s:g} s "
                                   f"(target {dict(target)}, measured {dict(el)})")
            check()
            sleep_unless(stop, HOME_PERIOD_S)  # the main thread, whose stop a signal handler sets
        return False
    finally:
        pub.undeclare()


__all__ = ["ElbowWatch", "HomingFailed", "at_targets", "home_elbows"]
