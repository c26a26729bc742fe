"""The simulator: the vehicle's robots, servos and motion capture on Zenoh.

Powered cells are robots (``runtime.simulator.models.Robot``) following the world-frame
velocity commands on ``keys.sim_command_key(cell)`` (no command timeout, like the X3 driver).
Unpowered cells are placed by forward kinematics (``runtime.simulator.fk``) from their two
motorized elbows. Elbow angles come from one of two sources, chosen automatically:

* no servo gateway alive (no ``keys.ALIVE_GATEWAY`` token): simulated servos (first-order
  lags with a rate limit) track the setpoints of ``keys.ELBOW_SETPOINTS``, each from its
  ``t_exec``;
* a gateway alive: the angles it measures and publishes on ``keys.ELBOW_STATE`` (its own
  emulated or real servos are the dynamics), held between messages.

Motion capture of every cell (powered and unpowered) is published at ``mocap_hz`` on
``keys.mocap_pose_key(cell)`` with Gaussian noise.

Profile ``ros2`` (``atugv sim --profile ros2``): the robots behave like ROSMASTER X3s under
ROS 2 (``runtime.vehicle.ros2_profile``): each takes ``geometry_msgs/Twist`` (body frame) on
``/<ns>/cmd_vel`` instead of the JSON command and publishes its pose as
``geometry_msgs/PoseStamped`` on ``/<ns>/pose`` at ``mocap_hz`` (with the motion capture's
noise), in either key format; the JSON motion capture of every cell goes on as well. The physics runs on its own thread, paced
by the monotonic clock; payload times are UNIX seconds.
"""

from __future__ import annotations

import bisect
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.errors import BadInput, SolverFailure
from planner.model.pose import Pose, pose_positions, shape_elbow_angles
from planner.model.vehicle import Vehicle, load_vehicle
from planner.request.parse import PlanRequest, load_request
from runtime import keys
from runtime.simulator.fk import ForwardKinematics
from runtime.simulator.models import Robot, Servo, SimSettings
from runtime.termination import stop_on_signals, wait_for_termination
from runtime.vehicle.agent import decode_sim_command, encode_mocap_pose
from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, Ros2Publisher, Ros2Settings, decode_twist, encode_pose_stamped
from runtime.wire import ElbowSetpoints, ElbowState

log = logging.getLogger("atugv.sim")


def resolve_scenario(spec: str | Path) -> Path:
    """A scenario file: an existing path, or a name in ``configs/scenarios/``."""
    from planner.configs import scenario_path

    return scenario_path(spec)


def decode_elbow_state(payload: bytes) -> tuple[float, dict[str, float], bool]:
    """(t, angles, ok) of a gateway ``keys.ELBOW_STATE`` message (``ElbowState``)."""
    m = ElbowState.from_bytes(payload)
    return m.t, dict(m.angles), m.ok


@dataclass
class _PendingReset:
    """A reset for the physics thread: the cells' positions (m), the query to answer (or None)."""

    positions: dict[int, tuple[float, float]]
    query: Any
    done: threading.Event = field(default_factory=threading.Event)
    elbows: str = "reset"


def _finish_query(query: Any, answer: Callable[[Any], None]) -> None:
    """Answer a query and finalise it (from any thread while it is alive)."""
    try:
        answer(query)
    except Exception:  # the querier is gone or the session closed: nothing left to tell
        log.warning("could not answer a reset query", exc_info=True)
    finally:
        try:
            query.drop()
        except Exception:
            pass


class Simulator:
    """The simulated vehicle on an open Zenoh ``session``, starting at ``start`` (cell id ->
    position, m; default the reference configuration). ``start()``/``stop()`` or ``with``."""

    def __init__(
        self,
        session: Any,
        vehicle: Vehicle,
        start: Mapping[int, tuple[float, float]] | None = None,
        *,
        seed: int = 0,
        settings: SimSettings = SimSettings(),
        profile: str = "native",
        ros2: Ros2Settings = Ros2Settings(),
    ) -> None:
        if profile not in ("native", "ros2"):
            raise BadInput(f"--profile: '{profile}' is not one of: native, ros2")
        self.session, self.vehicle, self.settings = session, vehicle, settings
        self.profile, self.ros2 = profile, ros2
        start = dict(start) if start is not None else pose_positions(vehicle, Pose())
        missing = [c for c in vehicle.ids if c not in start]
        if missing:
            raise BadInput(f"sim: start position missing for cells {missing}")
        self.rng = np.random.default_rng(seed)
        lim = vehicle.limits
        self.robots = {
            c: Robot(start[c], settings.accel_factor * lim.a_max, settings.robot_tau, settings.process_noise, self.rng,
                     settings.slip_speed)
            for c in vehicle.powered_ids
        }
        self.fk = ForwardKinematics(vehicle)
        angles = shape_elbow_angles(vehicle, start)
        self.servos: dict[str, Servo] = {
            name: Servo(angles[name], settings.servo_tau, settings.servo_rate_factor * lim.elbow_rate_max)
            for name in self.fk.motorized_links
        }
        self._lock = threading.Lock()
        self._cmd = {c: np.zeros(2) for c in self.robots}
        self._cmd_mono: dict[int, float] = {}  # receive time of each robot's last command
        self._elbow_pending: list[tuple[float, int, dict[str, float]]] = []
        self._gateway_alive = False
        self._measured: dict[str, float] = {}
        self.unreachable_steps = 0  # physics steps with an unplaceable cell
        self.bad = 0
        self.steps = 0
        self._positions = dict(start)
        self._resets: list[_PendingReset] = []  # applied by the physics thread between two steps
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decls: list[Any] = []
        self._pubs: dict[int, Any] = {}
        self._ros2_pubs: dict[int, Ros2Publisher] = {}
        self._graph: Any = None  # rmw_zenoh's graph tokens (runtime.vehicle.ros2_graph)

    # callbacks
    def _on_command(self, cell: int):
        def cb(sample: Any) -> None:
            try:
                _, vx, vy = decode_sim_command(sample.payload.to_bytes())
            except BadInput:
                self.bad += 1
                return
            with self._lock:
                self._cmd[cell] = np.array([vx, vy])
                self._cmd_mono[cell] = time.monotonic()

        return cb

    def _on_twist(self, cell: int):
        """A ROS 2 Twist (body frame of the robot's heading) as the robot's world velocity."""

        def cb(sample: Any) -> None:
            try:
                bx, by, _ = decode_twist(sample.payload.to_bytes())
            except BadInput:
                self.bad += 1
                return
            yaw = self.robots[cell].yaw
            c, s = np.cos(yaw), np.sin(yaw)
            with self._lock:
                self._cmd[cell] = np.array([c * bx - s * by, s * bx + c * by])
                self._cmd_mono[cell] = time.monotonic()

        return cb

    def _on_elbow_setpoints(self, sample: Any) -> None:
        try:
            msg = ElbowSetpoints.from_bytes(sample.payload.to_bytes())
        except BadInput:
            self.bad += 1
            return
        angles = {k: v for k, v in msg.angles.items() if k in self.servos}
        with self._lock:
            bisect.insort(self._elbow_pending, (msg.t_exec, msg.seq, angles), key=lambda e: (e[0], e[1]))

    def _on_elbow_state(self, sample: Any) -> None:
        try:
            _, angles, ok = decode_elbow_state(sample.payload.to_bytes())
        except BadInput:
            self.bad += 1
            return
        if ok:
            with self._lock:
                self._measured.update({k: v for k, v in angles.items() if k in self.servos})

    def _on_gateway_alive(self, sample: Any) -> None:
        import zenoh

        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            changed, self._gateway_alive = alive != self._gateway_alive, alive
        if changed:
            log.info("servo gateway %s: elbow angles %s", "alive" if alive else "gone",
                     "from the gateway's measurements" if alive else "from the simulated servos")

    @property
    def gateway_alive(self) -> bool:
        with self._lock:
            return self._gateway_alive

    def positions(self) -> dict[int, tuple[float, float]]:
        """The true positions (m) after the last physics step."""
        with self._lock:
            return dict(self._positions)

    def elbow_angles(self) -> dict[str, float]:
        with self._lock:
            return {k: s.angle for k, s in self.servos.items()}

    def reset(self, positions: Mapping[int, tuple[float, float]], *, timeout_s: float = 5.0) -> str:
        """Put every robot at rest at ``positions`` (m) and forget their commands; the servos
        follow the same positions unless a gateway's measured angles place the unpowered cells.
        Applied by the physics thread between two steps (never in the middle of one), and
        returned once the motion capture of the new positions is published. Returns
        ``"reset"`` or ``"gateway"`` (where the elbow angles now come from)."""
        pending = self._queue_reset(positions, None)
        if not pending.done.wait(timeout_s):
            raise SolverFailure(f"sim reset: the physics thread did not apply it within {timeout_s:g} s")
        return pending.elbows

    def _queue_reset(self, positions: Mapping[int, tuple[float, float]], query: Any) -> _PendingReset:
        missing = [c for c in self.vehicle.ids if c not in positions]
        if missing:
            raise BadInput(f"sim reset: position missing for cell {missing[0]}")
        pending = _PendingReset({c: (float(positions[c][0]), float(positions[c][1])) for c in self.vehicle.ids}, query)
        with self._lock:
            running = self._thread is not None and self._thread.is_alive()
            if running:
                self._resets.append(pending)
        if not running:  # no physics thread: nothing steps concurrently
            self._apply_reset(pending)
            self._answer_reset(pending, self.step(0.0, time.time()))
        return pending

    def _apply_reset(self, r: _PendingReset) -> None:
        """Physics thread (or no thread running): the robots and servos at ``r.positions``."""
        angles = {k: v for k, v in shape_elbow_angles(self.vehicle, r.positions).items() if k in self.servos}
        with self._lock:
            for c, robot in self.robots.items():
                robot.p = np.array(r.positions[c], dtype=float)
                robot.v = np.zeros(2)
                self._cmd[c] = np.zeros(2)
            self._elbow_pending.clear()
            for name, theta in angles.items():
                self.servos[name].angle = self.servos[name].target = theta
            r.elbows = "gateway" if self._gateway_alive else "reset"

    def _answer_reset(self, r: _PendingReset, placed: Mapping[int, tuple[float, float]]) -> None:
        """After the reset's first physics step (and its motion capture): reply with the cells'
        true positions, wake ``reset``."""
        from runtime.wire import SimResetReply

        log.info("reset: every robot at rest at %s (elbows: %s)",
                 ", ".join(f"{c}: ({x:.3f}, {y:.3f})" for c, (x, y) in placed.items()), r.elbows)
        if r.query is not None:
            reply = SimResetReply({str(c): p for c, p in placed.items()}, r.elbows)  # type: ignore[arg-type]
            _finish_query(r.query, lambda q: q.reply(keys.SIM_RESET, reply.to_bytes()))
        r.done.set()

    def _on_reset_query(self, query: Any) -> None:
        """Validate here; the physics thread applies the reset and replies (never in this callback)."""
        from planner.errors import AtugvError
        from planner.request.parse import start_pose
        from runtime.wire import ErrorReply, SimReset

        try:
            payload = query.payload.to_bytes() if query.payload is not None else b"{}"
            pose = start_pose(SimReset.from_bytes(payload).pose, "pose", self.vehicle)
            self._queue_reset(pose_positions(self.vehicle, pose), query)
        except AtugvError as exc:
            err = ErrorReply(exc.kind, str(exc)).to_bytes()
            _finish_query(query, lambda q: q.reply_err(err))

    # lifecycle
    def start(self) -> "Simulator":
        s = self.session
        self._pubs = {c: s.declare_publisher(keys.mocap_pose_key(c)) for c in self.vehicle.ids}
        if self.profile == "ros2":
            r2 = self.ros2
            self._decls = [s.declare_subscriber(r2.subscription(r2.namespace(c), "cmd_vel", TWIST), self._on_twist(c)) for c in self.robots]
            self._ros2_pubs = {c: Ros2Publisher(s.declare_publisher(r2.key(r2.namespace(c), "pose", POSE_STAMPED)), r2.key_format)
                               for c in self.robots}
            from runtime.vehicle.ros2_graph import declare_graph, sim_node

            self._graph = declare_graph(s, r2, sim_node(r2, tuple(sorted(self.robots))))
        else:
            self._decls = [s.declare_subscriber(keys.sim_command_key(c), self._on_command(c)) for c in self.robots]
        self._decls += [
            s.declare_subscriber(keys.ELBOW_SETPOINTS, self._on_elbow_setpoints),
            s.declare_subscriber(keys.ELBOW_STATE, self._on_elbow_state),
            s.liveliness().declare_subscriber(keys.ALIVE_GATEWAY, self._on_gateway_alive, history=True),
            s.declare_queryable(keys.SIM_RESET, self._on_reset_query),
        ]
        self._thread = threading.Thread(target=self._loop, name="sim-physics", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            left, self._resets = self._resets, []
        if left:
            from runtime.wire import ErrorReply

            err = ErrorReply("failed", "simulator stopping: the reset was not applied").to_bytes()
            for r in left:
                if r.query is not None:
                    _finish_query(r.query, lambda q: q.reply_err(err))
        for d in self._decls:
            d.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        for rp in self._ros2_pubs.values():
            rp.undeclare()
        if self._graph is not None:
            self._graph.close()
            self._graph = None
        self._decls, self._pubs, self._ros2_pubs = [], {}, {}

    def __enter__(self) -> "Simulator":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # physics
    def step(self, dt: float, now: float) -> dict[int, tuple[float, float]]:
        """Advance by ``dt`` (s) at UNIX time ``now``; the true positions."""
        timeout = self.settings.command_timeout_s
        mono = time.monotonic()
        with self._lock:
            cmds = {c: v.copy() for c, v in self._cmd.items()}
            if timeout is not None:  # the robot-side watchdog, when the robot has one
                for c in cmds:
                    if mono - self._cmd_mono.get(c, -np.inf) > timeout:
                        cmds[c][:] = 0.0
            while self._elbow_pending and self._elbow_pending[0][0] <= now:
                for k, v in self._elbow_pending.pop(0)[2].items():
                    self.servos[k].target = v
            gateway = self._gateway_alive
            measured = dict(self._measured)
        for c, f in self.settings.speed_factors:
            if c in cmds:
                cmds[c] = cmds[c] * f
        for c, robot in self.robots.items():
            robot.step(cmds[c], dt)
        if gateway:
            for k, v in measured.items():
                self.servos[k].angle = self.servos[k].target = v
        else:
            for servo in self.servos.values():
                servo.step(dt)
        placed, unreachable = self.fk.place(
            {c: (float(r.p[0]), float(r.p[1])) for c, r in self.robots.items()}, {k: s.angle for k, s in self.servos.items()}
        )
        if unreachable:
            self.unreachable_steps += 1
        with self._lock:
            self._positions = placed
        self.steps += 1
        return placed

    def _publish_mocap(self, now: float, placed: Mapping[int, tuple[float, float]]) -> None:
        s = self.settings
        noise = self.rng.standard_normal((len(placed), 3))
        for k, (c, p) in enumerate(placed.items()):
            yaw = self.robots[c].yaw if c in self.robots else 0.0
            x, y, yaw = p[0] + s.mocap_noise * noise[k, 0], p[1] + s.mocap_noise * noise[k, 1], yaw + s.yaw_noise * noise[k, 2]
            self._pubs[c].put(encode_mocap_pose(now, x, y, yaw))
            if c in self._ros2_pubs:
                self._ros2_pubs[c].put(encode_pose_stamped(now, x, y, yaw))

    def _loop(self) -> None:
        dt = 1.0 / self.settings.physics_hz
        every = max(1, round(self.settings.physics_hz / self.settings.mocap_hz))
        next_t = time.monotonic()
        last = next_t
        k = 0
        while not self._stop.is_set():
            with self._lock:
                resets, self._resets = self._resets, []
            for r in resets:
                self._apply_reset(r)
            mono = time.monotonic()
            now = time.time()
            placed = self.step(min(mono - last, 5 * dt) if k else 0.0, now)
            last = mono
            if k % every == 0 or resets:
                self._publish_mocap(now, placed)
            for r in resets:
                self._answer_reset(r, placed)
            k += 1
            next_t += dt
            delay = next_t - time.monotonic()
            if delay < -dt:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))


def start_from_scenario(vehicle: Vehicle, request: PlanRequest) -> dict[int, tuple[float, float]]:
    """Initial cell positions: the scenario's start pose applied to ``vehicle``."""
    if request.vehicle.ids != vehicle.ids:
        raise BadInput(
            f"sim: scenario vehicle '{request.vehicle.name}' has cells {list(request.vehicle.ids)}, "
            f"--vehicle '{vehicle.name}' has {list(vehicle.ids)}"
        )
    return pose_positions(vehicle, request.start)


def run_sim(args: Any) -> int:
    """``atugv sim --vehicle NAME [--scenario SPEC] [--seed N]``: run until SIGTERM/Ctrl-C.
    ``atugv sim --reset SCENARIO|POSE``: reset the running simulator and exit (0, or the
    typed error's code: 2 a bad pose, 4 no simulator answered or the vehicle not measured
    there; ``runtime.simulator.reset``)."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    if getattr(args, "reset", None):
        from runtime.simulator.reset import run_reset

        return run_reset(args)
    scenario = getattr(args, "scenario", None)
    request = load_request(resolve_scenario(scenario)) if scenario else None
    vehicle_spec = getattr(args, "vehicle", None)
    if vehicle_spec is not None:
        vehicle = load_vehicle(vehicle_spec)
    elif request is not None:
        vehicle = request.vehicle
    else:
        raise BadInput("sim: --vehicle or --scenario is required")
    start = start_from_scenario(vehicle, request) if request is not None else None
    from runtime.vehicle.ros2_profile import settings_from_args as ros2_settings_from_args

    seed = getattr(args, "seed", None)
    profile = getattr(args, "profile", None) or "native"
    ros2 = ros2_settings_from_args(args)
    stop = threading.Event()
    # SIGTERM/Ctrl-C stop it cleanly from the moment its session is open (before it declares anything)
    with open_session(settings_from_args(args)) as session, stop_on_signals(stop):
        with Simulator(session, vehicle, start, seed=0 if seed is None else int(seed), profile=profile, ros2=ros2) as sim:
            where = ", ".join(f"{c}: ({x:.3f}, {y:.3f})" for c, (x, y) in sim.positions().items())
            if profile == "ros2":
                c = vehicle.powered_ids[0]
                io = (f"ros2 profile, {ros2.key_format} keys: cell {c} takes Twist on {ros2.subscription(ros2.namespace(c), 'cmd_vel', TWIST)} "
                      f"and publishes PoseStamped on {ros2.key(ros2.namespace(c), 'pose', POSE_STAMPED)}, likewise cells "
                      f"{list(vehicle.powered_ids)}")
            else:
                io = f"commands on {keys.sim_command_key(0).rsplit('/', 1)[0]}/<cell>"
            print(f"atugv sim: simulating {vehicle.name} ready: {len(sim.robots)} robots ({io}), {len(sim.servos)} servos, "
                  f"motion capture at {sim.settings.mocap_hz:g} Hz on {keys.mocap_pose_key(0).rsplit('/', 1)[0]}/<cell>; cells at {where}",
                  file=sys.stderr, flush=True)
            wait_for_termination(stop)
    print("atugv sim: stopped", file=sys.stderr, flush=True)
    return 0


__all__ = ["Simulator", "SimSettings", "decode_elbow_state", "resolve_scenario", "run_sim", "start_from_scenario"]
