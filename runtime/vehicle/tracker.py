"""The tracking logic of one powered cell's agent, without I/O (``runtime.vehicle.agent``
runs it): plan following (``runtime.arming``), setpoint timing, deadman and the saturated
control law ``v = v_ff + alpha (p - r)``. Units: m, m/s, m/s^2, UNIX s and monotonic s."""

from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

from planner.errors import BadInput
from planner.model.vehicle import Vehicle
from runtime.arming import ArmDecision, PlanFollowing
from runtime.vehicle.ros2_profile import PoseMeasurement
from runtime.wire import Abort, Arm, CellSetpoint, Mode


# Settings, state ----------------------------------------------------------------------------
@dataclass(frozen=True)
class AgentSettings:
    """Tracking gain ``alpha`` (1/s), control rate (Hz), deadman timeout (s), the setpoint
    period (s) that bounds a setpoint's lateness, the limits (m/s, m/s^2) and how often the state
    is published (every ``state_every`` control ticks)."""

    cell: int
    v_max: float
    a_max: float
    alpha: float = 2.0
    rate_hz: float = 50.0
    deadman_s: float = 0.3
    setpoint_period_s: float = 0.02
    state_every: int = 5
    max_error_m: float = 0.5
    limit_margin: float = 1.25
    max_pose_age_s: float | None = None
    max_pending: int = 256  # setpoints queued ahead of their t_exec; more are refused
    max_lead_s: float = 5.0  # a setpoint due further ahead than this is refused

    def __post_init__(self) -> None:
        if not (isinstance(self.max_pending, int) and not isinstance(self.max_pending, bool) and self.max_pending >= 1):
            raise BadInput(f"agent {self.cell}: max_pending must be an integer >= 1, got {self.max_pending!r}")
        for name in ("v_max", "a_max", "rate_hz", "deadman_s", "setpoint_period_s", "max_error_m", "limit_margin", "max_lead_s"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise BadInput(f"agent {self.cell}: {name} must be a finite number > 0, got {val!r}")
        if self.max_pose_age_s is not None and not (math.isfinite(self.max_pose_age_s) and self.max_pose_age_s > 0):
            raise BadInput(f"agent {self.cell}: max_pose_age_s must be a finite number > 0 (s) or None, got {self.max_pose_age_s!r}")
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise BadInput(f"agent {self.cell}: alpha must be a finite number >= 0 (1/s), got {self.alpha!r}")
        if not (isinstance(self.state_every, int) and self.state_every >= 1):
            raise BadInput(f"agent {self.cell}: state_every must be an integer >= 1, got {self.state_every!r}")

    @classmethod
    def for_vehicle(cls, vehicle: Vehicle, cell: int, **kwargs: Any) -> "AgentSettings":
        """Settings with the vehicle's limits; ``cell`` must be one of its powered cells."""
        if cell not in vehicle.ids:
            raise BadInput(f"--cell: {cell} is not a cell of vehicle '{vehicle.name}' (cells {list(vehicle.ids)})")
        if cell not in vehicle.powered_ids:
            raise BadInput(f"--cell: cell {cell} of vehicle '{vehicle.name}' is unpowered (powered: {list(vehicle.powered_ids)})")
        return cls(cell=cell, v_max=vehicle.limits.v_max, a_max=vehicle.limits.a_max, **kwargs)


@dataclass(frozen=True)
class Command:
    """One control tick's output: world velocity (m/s), the mode, tracking error (m); the plan
    followed, the seq applied and the abort in force as of that same instant (what the state
    reports: read later, an arm in between would pair this mode with the next plan's id)."""

    vx: float
    vy: float
    mode: Mode
    error: float | None
    yaw: float
    plan_id: str | None
    seq: int
    abort: Abort | None
    arm_t: float | None  # Arm.t of the last Arm taken


# The tracking logic (no I/O) ----------------------------------------------------------------
class Tracker:
    """Plan following, setpoint timing, deadman and the saturated control law; thread-safe.

    ``now`` is UNIX time (s, compared with payload times), ``mono`` the monotonic clock (s,
    for timeouts)."""

    def __init__(self, settings: AgentSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._following = PlanFollowing()
        self._abort: Abort | None = None  # the abort in force (latched until the next arm)
        self.last_arm_wall = -math.inf  # UNIX s of the last valid Arm received
        self._pending: list[tuple[float, int, CellSetpoint]] = []  # sorted by (t_exec, seq)
        self._current: CellSetpoint | None = None
        self._last_setpoint_rx: float | None = None  # mono
        self._pose: PoseMeasurement | None = None
        self._last_pose_rx: float | None = None  # mono
        self._last_v = (0.0, 0.0)
        self._last_step: float | None = None  # mono
        self.dropped = 0
        self.ignored = 0
        self.refused = 0  # implausible setpoints (speed, acceleration, distance from the pose)
        self.bad = 0  # undecodable payloads
        self.stale_poses = 0  # poses older than max_pose_age_s on arrival
        self.deadman_cause = ""  # why the last step was in deadman (for the log), "" otherwise

    # inputs
    def on_arm(self, arm: Arm, now: float | None = None) -> ArmDecision:
        """Follow ``arm`` (``runtime.arming``); a switch refused (a ``replaces`` from another
        session than the streamer that armed the plan) changes nothing and is counted; a repeat
        (the streamer's resend, or an Arm issued before the abort in force) changes nothing."""
        with self._lock:
            decision = self._following.decide(arm, self._abort is None and self._current is not None, self._abort)
            if decision is ArmDecision.REFUSED:
                self.refused += 1
                return decision
            if decision is ArmDecision.REPEAT:
                return decision
            self._following.apply(arm, decision)
            if decision is ArmDecision.SWITCH:  # the replaced plan's setpoints due before the switch stay
                self._pending = [e for e in self._pending if e[0] < arm.t_start]
            else:  # another plan, or a new run of this one (a new Arm, not a repeat): from its first setpoint
                self._pending.clear()
                self._current = None
                self._last_setpoint_rx = None
            self._abort = None
            self.last_arm_wall = time.time() if now is None else now
            return decision

    def on_abort(self, abort: Abort) -> None:
        with self._lock:
            self._abort = abort
            self._pending.clear()
            self._current = None

    def abort_in_force(self) -> Abort | None:
        """The abort this agent obeys (until the next arm), or None."""
        with self._lock:
            return self._abort

    @property
    def abort_reason(self) -> str | None:
        a = self.abort_in_force()
        return None if a is None else a.reason

    def on_setpoint(self, sp: CellSetpoint, now: float, mono: float) -> str:
        """Queue ``sp``; returns "queued", "dropped" (late), "ignored" (not the armed plan) or
        "refused" (speed or acceleration implausible)."""
        with self._lock:
            if self._abort is not None or not self._following.accepts(sp.plan_id, sp.t_exec):
                self.ignored += 1
                return "ignored"
            if now - sp.t_exec > self.settings.setpoint_period_s:
                self.dropped += 1
                return "dropped"
            if not self._plausible(sp) or sp.t_exec - now > self.settings.max_lead_s or len(self._pending) >= self.settings.max_pending:
                self.refused += 1  # implausible, due too far ahead, or the queue is full: bounded memory
                return "refused"
            bisect.insort(self._pending, (sp.t_exec, sp.seq, sp), key=lambda e: (e[0], e[1]))
            self._last_setpoint_rx = mono
            return "queued"

    def _plausible(self, sp: CellSetpoint) -> bool:
        s = self.settings
        return math.hypot(*sp.v) <= s.limit_margin * s.v_max and math.hypot(*sp.a) <= s.limit_margin * s.a_max

    def on_pose(self, pose: PoseMeasurement, mono: float, now: float | None = None) -> None:
        """A pose received at ``mono``; with ``max_pose_age_s`` and ``now`` (UNIX s), a pose
        stamped longer ago than that is dropped (counted in ``stale_poses``)."""
        age_limit = self.settings.max_pose_age_s
        with self._lock:
            if age_limit is not None and now is not None and now - pose.t > age_limit:
                self.stale_poses += 1
                return
            self._pose = pose
            self._last_pose_rx = mono

    # output
    def step(self, now: float, mono: float) -> Command:
        with self._lock:
            dt = 0.0 if self._last_step is None else max(0.0, mono - self._last_step)
            self._last_step = mono
            while self._pending and self._pending[0][0] <= now:
                self._current = self._pending.pop(0)[2]
            mode, vx, vy, err = self._law(now, mono, dt)
            self.deadman_cause = self._deadman_cause(now, mono, err) if mode is Mode.DEADMAN else ""
            if mode is not Mode.TRACKING:
                vx = vy = 0.0  # exactly zero, no ramp: the deadman is the safety net
            self._last_v = (vx, vy)
            yaw = self._pose.yaw if self._pose is not None else 0.0
            return Command(vx, vy, mode, err, yaw, self._following.plan_id, self._applied_seq(),
                           self._abort if mode is Mode.ABORTED else None, self._following.arm_t)

    def _law(self, now: float, mono: float, dt: float) -> tuple[Mode, float, float, float | None]:
        s = self.settings
        if self._abort is not None:
            return Mode.ABORTED, 0.0, 0.0, None
        if self._following.plan_id is None:
            return Mode.IDLE, 0.0, 0.0, None
        pose_fresh = self._last_pose_rx is not None and mono - self._last_pose_rx <= s.deadman_s
        sp = self._current
        if sp is None:
            return (Mode.ARMED if pose_fresh else Mode.DEADMAN), 0.0, 0.0, None
        # the setpoint stream: nothing received for deadman_s, or the applied one too old
        tau = now - sp.t_exec
        if sp.last and tau > s.deadman_s:  # the plan's end held long enough: completed, not a fault
            return Mode.DONE, 0.0, 0.0, None
        # after the plan's last setpoint none is due: only its own age counts (it arrived a lead
        # before its t_exec, so the receive age alone ran out just before the hold ended in done)
        sp_fresh = tau <= s.deadman_s and (
            sp.last or (self._last_setpoint_rx is not None and mono - self._last_setpoint_rx <= s.deadman_s)
        )
        if not (pose_fresh and sp_fresh) or self._pose is None:
            return Mode.DEADMAN, 0.0, 0.0, None
        tau = max(0.0, tau)
        px = sp.p[0] + sp.v[0] * tau + 0.5 * sp.a[0] * tau * tau
        py = sp.p[1] + sp.v[1] * tau + 0.5 * sp.a[1] * tau * tau
        ex, ey = px - self._pose.x, py - self._pose.y
        if math.hypot(ex, ey) > s.max_error_m:  # lost the track (stuck, pushed, bad pose): stop
            return Mode.DEADMAN, 0.0, 0.0, math.hypot(ex, ey)
        vx = sp.v[0] + sp.a[0] * tau + s.alpha * ex
        vy = sp.v[1] + sp.a[1] * tau + s.alpha * ey
        vx, vy = saturate(vx, vy, self._last_v, s.v_max, s.a_max, dt)
        return Mode.TRACKING, vx, vy, math.hypot(ex, ey)

    def _deadman_cause(self, now: float, mono: float, error: float | None) -> str:
        """Which input of ``_law`` put it in deadman: the pose, the setpoint stream, the applied
        setpoint's age or the track, with the ages (s) against ``deadman_s``."""
        s = self.settings
        if error is not None:
            return f"lost the track: {error:.3f} m from the setpoint > max_error {s.max_error_m:.3f} m"
        parts = []
        if self._last_pose_rx is None or self._pose is None:
            parts.append("no pose yet")
        elif mono - self._last_pose_rx > s.deadman_s:
            parts.append(f"last pose {mono - self._last_pose_rx:.2f} s ago")
        sp = self._current
        if sp is not None and now - sp.t_exec > s.deadman_s:
            parts.append(f"applied setpoint {now - sp.t_exec:.2f} s past its t_exec")
        if sp is not None and not sp.last and (self._last_setpoint_rx is None or mono - self._last_setpoint_rx > s.deadman_s):
            ago = "never" if self._last_setpoint_rx is None else f"{mono - self._last_setpoint_rx:.2f} s ago"
            parts.append(f"last setpoint received {ago}")
        return ", ".join(parts) + f" (deadman {s.deadman_s:.2f} s)"

    def pose_and_age(self, mono: float) -> tuple[tuple[float, float] | None, float | None]:
        """The latest pose's position (m) and its age (s) at ``mono``, or (None, None)."""
        with self._lock:
            if self._pose is None or self._last_pose_rx is None:
                return None, None
            return (self._pose.x, self._pose.y), max(0.0, mono - self._last_pose_rx)

    def snapshot(self) -> tuple[str | None, int]:
        with self._lock:
            return self._following.plan_id, self._applied_seq()

    def _applied_seq(self) -> int:
        """The seq of the setpoint applied, -1 none (under the lock)."""
        return self._current.seq if self._current is not None else -1


def saturate(vx: float, vy: float, last: tuple[float, float], v_max: float, a_max: float, dt: float) -> tuple[float, float]:
    """Limit the change from ``last`` to ``a_max dt`` (m/s) and the speed to ``v_max`` (m/s)."""
    dvx, dvy = vx - last[0], vy - last[1]
    dv = math.hypot(dvx, dvy)
    step = a_max * dt
    if dv > step:
        k = step / dv
        vx, vy = last[0] + dvx * k, last[1] + dvy * k
    speed = math.hypot(vx, vy)
    if speed > v_max:
        vx, vy = vx * v_max / speed, vy * v_max / speed
    return vx, vy


__all__ = ["AgentSettings", "Command", "Tracker", "saturate"]
