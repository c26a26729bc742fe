"""The robot agent of one powered cell: closes the tracking loop of the paper on the robot.

It follows only the most recently armed plan (``keys.CONTROL_ARM``; an arm with a new plan id
atomically drops everything queued for the old one; a switch with ``replaces`` only from the
streamer that armed the plan, ``runtime.arming``), queues that plan's setpoints
(``keys.cell_setpoint_key(cell)``) and applies each at its execution time ``t_exec`` (UNIX s).
A setpoint that arrives more than one setpoint period after its ``t_exec`` is dropped (counted),
never applied late. Between setpoints the last one is extrapolated with its velocity and
acceleration. The command (world frame, m/s) is

    v = v_ff + alpha (p - r)

with ``p`` the setpoint position, ``r`` the measured position and ``v_ff`` the setpoint
velocity, saturated at the vehicle's speed ``v_max`` (norm) and acceleration ``a_max`` (rate of
change of the command). Deadman: the command is exactly zero while no setpoint or no pose has
arrived for ``deadman_s`` (0.3 s), before the first setpoint of an armed plan, when idle and
after an abort (``keys.CONTROL_ABORT``; latched until the next arm, confirmed by echoing its
id in the state published at once, learned from the others when the agent starts or a link
opens: ``runtime.abort``), and while the tracking error
exceeds ``max_error_m`` (0.5 m), so an absurd setpoint position can never drive the robot at
full speed towards it. A setpoint whose speed or acceleration is above ``limit_margin`` (1.25)
times the vehicle's limits, due more than ``max_lead_s`` ahead, or beyond ``max_pending``
queued ones is refused on receipt (counted in ``refused``, never queued).
Undecodable payloads are counted in ``bad``. With ``max_pose_age_s`` set (``atugv agent``: 0.3 s)
a pose whose own time stamp is older than that on arrival counts as no pose (a delayed motion
capture is as blind as a silent one; this needs the clocks synchronised, e.g. chrony). The agent keeps publishing
its (zero) command at the control rate in every mode: a ROSMASTER X3 driver has no command
timeout, so a silent agent would leave the robot running.

Every ``state_every`` ticks (and on every mode change) it publishes its state on
``keys.agent_state_key(cell)``, and holds the liveliness token ``keys.alive_agent_key(cell)``.
The control loop runs on its own thread, paced by the monotonic clock.

I/O profiles: ``native`` (the simulator's JSON, ``keys.mocap_pose_key`` in,
``keys.sim_command_key`` out, world frame) and ``ros2`` (``runtime.vehicle.ros2_profile``).
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

from planner.configs import rig_vehicle
from planner.errors import BadInput
from planner.model.vehicle import Vehicle, load_vehicle
from runtime import keys
from runtime.abort import LatchKeeper
from runtime.arming import ArmDecision, PlanFollowing
from runtime.termination import stop_on_signals, wait_for_termination
from runtime.vehicle.ros2_profile import PoseMeasurement, Ros2Profile, Ros2Settings
from runtime.wire import Abort, AgentState, Arm, CellSetpoint, MocapPose, Mode, SimCommand

log = logging.getLogger("atugv.agent")

DEFAULT_MAX_POSE_AGE_S = 0.3  # ``atugv agent --max-pose-age`` (s); 0 disables the check


# I/O profiles -------------------------------------------------------------------------------
class Profile(Protocol):
    name: str

    @property
    def pose_key(self) -> str: ...

    @property
    def command_key(self) -> str: ...

    def decode_pose(self, payload: bytes) -> PoseMeasurement: ...

    def encode_command(self, t: float, vx: float, vy: float, yaw: float) -> bytes: ...

    def declare_command_publisher(self, session: Any) -> Any: ...


def encode_mocap_pose(t: float, x: float, y: float, yaw: float) -> bytes:
    """The simulator's pose payload ``MocapPose`` {"t", "p": [x, y], "yaw"} (UNIX s, m, rad)."""
    return MocapPose(t, (x, y), yaw).to_bytes()


def decode_mocap_pose(payload: bytes) -> PoseMeasurement:
    m = MocapPose.from_bytes(payload)
    return PoseMeasurement(m.t, m.p[0], m.p[1], m.yaw)


def encode_sim_command(t: float, vx: float, vy: float) -> bytes:
    """The simulator's command payload ``SimCommand`` {"t", "v": [vx, vy]} (UNIX s, m/s world frame)."""
    return SimCommand(t, (vx, vy)).to_bytes()


def decode_sim_command(payload: bytes) -> tuple[float, float, float]:
    """(t, vx, vy) of a simulator command."""
    c = SimCommand.from_bytes(payload)
    return c.t, c.v[0], c.v[1]


@dataclass(frozen=True)
class NativeProfile:
    """Agent I/O for the simulator: JSON pose in, world-frame JSON velocity out."""

    cell: int

    name = "native"

    @property
    def pose_key(self) -> str:
        return keys.mocap_pose_key(self.cell)

    @property
    def command_key(self) -> str:
        return keys.sim_command_key(self.cell)

    def decode_pose(self, payload: bytes) -> PoseMeasurement:
        return decode_mocap_pose(payload)

    def encode_command(self, t: float, vx: float, vy: float, yaw: float) -> bytes:
        return encode_sim_command(t, vx, vy)

    def declare_command_publisher(self, session: Any) -> Any:
        return session.declare_publisher(self.command_key)


PROFILES = ("native", "ros2")


def make_profile(name: str, cell: int, namespace: str | None = None, ros2: Ros2Settings | None = None) -> Profile:
    """The I/O profile ``name``; the ros2 namespace (``{cell}`` substituted) defaults to
    ``Ros2Settings.namespace_format`` (``robot{cell}``)."""
    if name == "native":
        return NativeProfile(cell)
    if name == "ros2":
        settings = ros2 if ros2 is not None else Ros2Settings()
        if namespace is not None:
            settings = dataclasses.replace(settings, namespace_format=namespace)
        ns = settings.namespace(cell)
        return Ros2Profile(ns, settings)
    raise BadInput(f"--profile: '{name}' is not one of: {', '.join(PROFILES)}")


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
        session than the streamer that armed the plan) changes nothing and is counted."""
        with self._lock:
            decision = self._following.decide(arm, self._abort is None and self._current is not None)
            if decision is ArmDecision.REFUSED:
                self.refused += 1
                return decision
            self._following.apply(arm, decision)
            if decision is ArmDecision.SWITCH:  # the replaced plan's setpoints due before the switch stay
                self._pending = [e for e in self._pending if e[0] < arm.t_start]
            elif decision is ArmDecision.PREEMPT:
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
            return Command(vx, vy, mode, err, yaw, self._following.plan_id, self._applied_seq(), self._abort if mode is Mode.ABORTED else None)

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


# The agent (Zenoh I/O and the control thread) -----------------------------------------------
class RobotAgent:
    """The agent of powered cell ``cell`` on an open Zenoh ``session``; ``start()``/``stop()``
    or use as a context manager."""

    def __init__(
        self,
        session: Any,
        cell: int,
        vehicle: Vehicle,
        *,
        profile: Profile | None = None,
        **settings: Any,
    ) -> None:
        self.settings = AgentSettings.for_vehicle(vehicle, cell, **settings)
        self.cell = cell
        self.session = session
        self.profile = profile if profile is not None else NativeProfile(cell)
        self.tracker = Tracker(self.settings)
        self._stop = threading.Event()
        self._kick = threading.Event()  # run a control tick now and publish the state (an abort came)
        self._thread: threading.Thread | None = None
        self._latch: LatchKeeper | None = None
        self._decls: list[Any] = []
        self._token: Any = None
        self._graph: Any = None  # runtime.vehicle.ros2_graph.GraphTokens with --ros2-keys rmw_zenoh
        self._cmd_pub: Any = None
        self._state_pub: Any = None
        self.ticks = 0
        self.last_command: Command | None = None

    # callbacks (Zenoh threads): never raise
    def _on_setpoint(self, sample: Any) -> None:
        try:
            sp = CellSetpoint.from_bytes(sample.payload.to_bytes())
        except BadInput:
            self.tracker.bad += 1
            return
        self.tracker.on_setpoint(sp, time.time(), time.monotonic())

    def _on_pose(self, sample: Any) -> None:
        try:
            pose = self.profile.decode_pose(sample.payload.to_bytes())
        except BadInput:
            self.tracker.bad += 1
            return
        self.tracker.on_pose(pose, time.monotonic(), time.time())

    def _on_arm(self, sample: Any) -> None:
        try:
            arm = Arm.from_bytes(sample.payload.to_bytes())
        except BadInput:
            self.tracker.bad += 1
            return
        if self.tracker.on_arm(arm) is ArmDecision.REFUSED:
            log.warning("cell %d: refused a switch to plan %s: it replaces plan %s but comes from session '%s', "
                        "not the streamer that armed it", self.cell, arm.plan_id, arm.replaces, arm.armed_by)

    def _on_abort(self, sample: Any) -> None:
        try:
            abort = Abort.from_bytes(sample.payload.to_bytes())
        except BadInput:
            abort = Abort("undecodable abort", "", time.time())  # any abort stops the robot
            self.tracker.bad += 1
        self.obey_abort(abort)

    def obey_abort(self, abort: Abort) -> None:
        """Stop now for ``abort`` (heard, or learned from the latch); the zero command and the
        state that confirms it go out at once, from the control thread."""
        self.tracker.on_abort(abort)
        self._kick.set()

    def start(self) -> "RobotAgent":
        s = self.session
        self._cmd_pub = self.profile.declare_command_publisher(s)
        self._state_pub = s.declare_publisher(keys.agent_state_key(self.cell))
        self._decls = [
            s.declare_subscriber(keys.CONTROL_ABORT, self._on_abort),
            s.declare_subscriber(keys.CONTROL_ARM, self._on_arm),
            s.declare_subscriber(keys.cell_setpoint_key(self.cell), self._on_setpoint),
            s.declare_subscriber(self.profile.pose_key, self._on_pose),
        ]
        self._thread = threading.Thread(target=self._loop, name=f"agent-{self.cell}", daemon=True)
        self._thread.start()
        self._latch = LatchKeeper(s, f"agent/{self.cell}", self.tracker.abort_in_force, self.obey_abort,
                                  lambda: self.tracker.last_arm_wall).start()
        if isinstance(self.profile, Ros2Profile):  # rmw_zenoh's graph tokens (ros2 node list), before the alive token
            from runtime.vehicle.ros2_graph import agent_node, declare_graph

            self._graph = declare_graph(s, self.profile.settings, agent_node(self.profile.settings, self.cell))
        self._token = s.liveliness().declare_token(keys.alive_agent_key(self.cell))
        return self

    def stop(self) -> None:
        """Stop the loop, publish a final zero command, undeclare everything."""
        self._stop.set()
        self._kick.set()
        if self._latch is not None:
            self._latch.close()
            self._latch = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._graph is not None:
            self._graph.close()
            self._graph = None
        for d in self._decls:
            d.undeclare()
        self._decls = []
        if self._cmd_pub is not None:
            yaw = self.last_command.yaw if self.last_command is not None else 0.0
            self._cmd_pub.put(self.profile.encode_command(time.time(), 0.0, 0.0, yaw))
            self._cmd_pub.undeclare()
            self._state_pub.undeclare()
            self._cmd_pub = self._state_pub = None

    def __enter__(self) -> "RobotAgent":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _loop(self) -> None:
        period = 1.0 / self.settings.rate_hz
        next_t = time.monotonic()
        last_mode: Mode | None = None
        while not self._stop.is_set():
            kicked = self._kick.is_set()
            self._kick.clear()
            mono = time.monotonic()
            now = time.time()
            cmd = self.tracker.step(now, mono)
            self._cmd_pub.put(self.profile.encode_command(now, cmd.vx, cmd.vy, cmd.yaw))
            self.last_command = cmd
            if kicked or cmd.mode is not last_mode or self.ticks % self.settings.state_every == 0:
                state = self.state(now, cmd)
                self._state_pub.put(state.to_bytes())
                if cmd.mode is not last_mode:
                    cause = f": {self.tracker.deadman_cause}" if cmd.mode is Mode.DEADMAN else ""
                    log.info("cell %d: %s (plan %s, seq %d, tracking error %s)%s", self.cell, cmd.mode.value, state.plan_id,
                             state.seq, "-" if state.error is None else f"{state.error:.3f} m", cause)
                last_mode = cmd.mode
            self.ticks += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind by more than a tick: do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            if self._kick.wait(max(0.0, delay)):  # an abort: tick now, and keep the pace from here
                next_t = time.monotonic()

    def state(self, now: float, cmd: Command) -> AgentState:
        t, abort = self.tracker, cmd.abort
        pose, age = t.pose_and_age(time.monotonic())
        return AgentState(now, self.cell, cmd.mode, cmd.plan_id, cmd.seq, (cmd.vx, cmd.vy), cmd.error, t.dropped, t.ignored,
                          t.refused, t.bad, pose, age, self.settings.v_max, self.settings.a_max,
                          None if abort is None else abort.reason, None if abort is None else abort.abort_id)


# CLI ----------------------------------------------------------------------------------------
def run_agent(args: Any) -> int:
    """``atugv agent --cell ID [--vehicle NAME] [--profile native|ros2] [--namespace NS]
    [--ros2-keys bridge|rmw_zenoh] [--alpha 1/s]``: run one agent until SIGTERM/Ctrl-C."""
    from runtime.zenoh_bridge import open_session, settings_from_args, trust_note

    vehicle = load_vehicle(getattr(args, "vehicle", None) or rig_vehicle())
    cell = int(args.cell)
    from runtime.vehicle.ros2_profile import settings_from_args as ros2_settings_from_args

    profile = make_profile(getattr(args, "profile", None) or "native", cell, ros2=ros2_settings_from_args(args))
    extra: dict[str, Any] = {}
    if getattr(args, "alpha", None) is not None:
        extra["alpha"] = float(args.alpha)
    max_age = getattr(args, "max_pose_age", DEFAULT_MAX_POSE_AGE_S)
    if max_age is not None and max_age != 0:
        extra["max_pose_age_s"] = float(max_age)
    AgentSettings.for_vehicle(vehicle, cell, **extra)  # validate before opening a session
    stop = threading.Event()
    zsettings = settings_from_args(args)
    # SIGTERM/Ctrl-C stop it cleanly from the moment its session is open (before it declares anything)
    with open_session(zsettings) as session, stop_on_signals(stop):
        with RobotAgent(session, cell, vehicle, profile=profile, **extra):
            print(f"atugv agent: cell {cell} of {vehicle.name} ready (profile {profile.name}: setpoints on "
                  f"{keys.cell_setpoint_key(cell)}, poses from {profile.pose_key}, commands on {profile.command_key}; "
                  f"token {keys.alive_agent_key(cell)}); {trust_note(zsettings)}", file=sys.stderr, flush=True)
            wait_for_termination(stop)
    print(f"atugv agent: cell {cell} stopped (zero command sent)", file=sys.stderr, flush=True)
    return 0


__all__ = [
    "AgentSettings", "AgentState", "Command", "Mode", "NativeProfile", "PROFILES", "RobotAgent", "Tracker",
    "decode_mocap_pose", "decode_sim_command", "encode_mocap_pose", "encode_sim_command", "make_profile",
    "run_agent", "saturate",
]
