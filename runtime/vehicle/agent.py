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

import dataclasses
import logging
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
from runtime.arming import ArmDecision
from runtime.termination import stop_on_signals, wait_for_termination
from runtime.vehicle.ros2_profile import PoseMeasurement, Ros2Profile, Ros2Settings
from runtime.vehicle.tracker import AgentSettings, Command, Tracker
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
        decision = self.tracker.on_arm(arm)
        if decision is ArmDecision.REFUSED:
            log.warning("cell %d: refused a switch to plan %s: it replaces plan %s but comes from session '%s', "
                        "not the streamer that armed it", self.cell, arm.plan_id, arm.replaces, arm.armed_by)
        elif decision is not ArmDecision.REPEAT:
            self._kick.set()  # its state, which confirms the Arm to the streamer, goes out at once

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
                          None if abort is None else abort.reason, None if abort is None else abort.abort_id, cmd.arm_t)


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
    "AgentState", "Mode", "NativeProfile", "PROFILES", "RobotAgent",
    "decode_mocap_pose", "decode_sim_command", "encode_mocap_pose", "encode_sim_command", "make_profile",
    "run_agent",
]
