"""Servo gateway core: elbow setpoints in, SET_ANGLES out, measured angles and status back.

Transport-free: Zenoh (or a test) calls ``on_setpoint`` / ``on_arm`` / ``on_abort`` from any
thread with the raw payloads, and gets ``ELBOW_STATE`` / ``GATEWAY_STATUS`` dicts through the
injected ``publish_state`` / ``publish_status``. One loop thread (``run``) owns all node I/O.

Safe states (``docs/firmware_protocol.md``, "Gateway"):
- stale setpoints (none for ``stale_s``) or a setpoint refused: HOLD - nothing new is sent,
  heartbeats go on, every node keeps its last target. Fresh setpoints of the armed plan resume.
- abort: ESTOP on every node (hold position, targets refused); only a new arm releases it. The
  abort is latched (``abort_in_force``) and confirmed: every abort heard is echoed at once as
  ``GatewayStatus.abort_id`` (``runtime.abort``).
- a node not answering (port gone, no STATE for ``node_timeout_s``, or a command failing):
  FAULT - ESTOP on every node still reachable; when all answer again: ESTOP, re-arm to resume.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import EllipsisType
from typing import Protocol

from firmware_iface.driver import NodeReading
from firmware_iface.errors import AngleOutOfRange, FirmwareError
from firmware_iface.protocol import StatusFlag
from firmware_iface.servo_map import ServoMap
from planner.errors import BadInput
from runtime.arming import ArmDecision, PlanFollowing
from runtime.wire import Abort, Arm, ElbowState, GatewayCounters, GatewayState, GatewayStatus
from runtime.wire import ElbowSetpoints as Setpoint

log = logging.getLogger("atugv.gateway")


class NodeHandle(Protocol):
    """What the gateway needs of a node (``NodeDriver`` provides it)."""

    node_id: int

    @property
    def connected(self) -> bool: ...

    @property
    def generation(self) -> int: ...

    def handshake(self) -> object: ...

    def set_angles(self, angles_rad: list[float]) -> int: ...

    def heartbeat(self) -> None: ...

    def estop(self, engage: bool = True) -> int: ...

    def latest(self) -> NodeReading | None: ...


@dataclass(frozen=True)
class GatewayConfig:
    """Timing of the gateway (s)."""

    stale_s: float = 0.3  # setpoints older than this: HOLD
    node_timeout_s: float = 0.3  # no STATE for this long: FAULT
    startup_timeout_s: float = 3.0  # nodes not ready by then: FAULT
    heartbeat_s: float = 0.1
    publish_s: float = 0.02  # ELBOW_STATE period
    status_every_s: float = 1.0  # GATEWAY_STATUS repeated this often (and on every change)
    period_s: float = 0.02  # setpoint stream period: a setpoint later than this is dropped
    max_pending: int = 10_000


class Gateway:
    """The servo gateway of one vehicle (see the module docstring)."""

    def __init__(self, servo_map: ServoMap, nodes: Mapping[int, NodeHandle],
                 publish_state: Callable[[dict], None], publish_status: Callable[[dict], None],
                 *, config: GatewayConfig = GatewayConfig(),
                 wall_clock: Callable[[], float] = time.time,
                 mono_clock: Callable[[], float] = time.monotonic) -> None:
        missing = sorted(set(servo_map.nodes) - set(nodes))
        if missing:
            raise BadInput(f"gateway: no port for node {missing[0]} of vehicle {servo_map.vehicle}")
        self.map = servo_map
        self.nodes = {n: nodes[n] for n in servo_map.nodes}
        self.config = config
        self._publish_state = publish_state
        self._publish_status = publish_status
        self._wall = wall_clock
        self._mono = mono_clock
        self._inbox: queue.Queue = queue.Queue()
        self.state = GatewayState.STARTING
        self.message = "opening ports"
        self._started_mono = mono_clock()
        self._handshaken: dict[int, int] = {}
        self._following = PlanFollowing()  # the armed plan (runtime.arming); plan_id None when not armed
        self._abort: Abort | None = None  # the abort in force (latched until the next arm)
        self.last_arm_wall = -math.inf  # UNIX s the last Arm taken was received (what the abort latch compares)
        self._completed = False  # the last setpoint applied was the plan's final one
        self._concerns: str | None = None  # the plan the published state is about
        self._pending: list[Setpoint] = []
        self._last_activity = 0.0
        self._next_heartbeat = 0.0
        self._next_publish = 0.0
        self._next_status = 0.0
        self._status_dirty = True
        self._n = {"applied": 0, "dropped_late": 0, "ignored": 0, "refused": 0}
        self._state_lock = threading.Lock()

    # --- inputs (any thread) -----------------------------------------------------------------
    def on_setpoint(self, payload: bytes) -> None:
        """An ``ELBOW_SETPOINTS`` payload (JSON bytes)."""
        try:
            self._inbox.put((self._wall(), Setpoint.from_bytes(payload)))
        except BadInput as exc:
            self._inbox.put((self._wall(), exc))

    def on_arm(self, payload: bytes) -> None:
        """A ``CONTROL_ARM`` payload."""
        try:
            arm = Arm.from_bytes(payload)
        except BadInput as exc:
            self._inbox.put((self._wall(), exc))
            return
        self._inbox.put((self._wall(), arm))

    def on_abort(self, payload: bytes) -> None:
        """A ``CONTROL_ABORT`` payload; one that does not decode aborts all the same."""
        try:
            abort = Abort.from_bytes(payload)
        except BadInput as exc:
            abort = Abort(f"malformed abort ({exc})", "", self._wall())
        self._inbox.put((self._wall(), abort))

    def on_latched_abort(self, abort: Abort) -> None:
        """An abort in force learned from another party (``runtime.abort.LatchKeeper``)."""
        self._inbox.put((self._wall(), abort))

    def abort_in_force(self) -> Abort | None:
        """The abort this gateway obeys (until the next arm), or None (any thread)."""
        return self._abort

    @property
    def _armed(self) -> str | None:
        return self._following.plan_id

    # --- loop --------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set, then ESTOP every node and publish STOPPED."""
        try:
            while not stop.is_set():
                self.process_inbox(timeout=self._wait_s())
                self.tick()
        finally:
            self.shutdown()

    def counters(self) -> GatewayCounters:
        return GatewayCounters(**self._n)

    def process_inbox(self, timeout: float = 0.0) -> None:
        """Handle queued inputs, waiting up to ``timeout`` s for the first one."""
        try:
            item = self._inbox.get(timeout=timeout) if timeout > 0 else self._inbox.get_nowait()
        except queue.Empty:
            return
        while True:
            self._handle(*item)
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return

    def tick(self) -> None:
        """One turn of the control loop at the current clocks."""
        wall, mono = self._wall(), self._mono()
        self._check_nodes(mono)
        if self.state in (GatewayState.ARMED, GatewayState.RUNNING, GatewayState.HOLD):
            self._apply_due(wall)
        if (self.state is GatewayState.RUNNING and not self._pending
                and wall - self._last_activity > self.config.stale_s):
            if self._completed:
                self._set(GatewayState.DONE, f"plan {self._armed} completed: holding its last angles")
            else:
                self._set(GatewayState.HOLD, f"setpoints stale for {wall - self._last_activity:.2f} s: "
                                             "holding the last target")
        if mono >= self._next_heartbeat:
            self._next_heartbeat = mono + self.config.heartbeat_s
            for node in self.nodes.values():
                if node.connected:
                    try:
                        node.heartbeat()
                    except FirmwareError:
                        pass  # the health check reports it
        if mono >= self._next_publish:
            self._next_publish = mono + self.config.publish_s
            self._publish_state(self._elbow_state(wall, mono))
        if self._status_dirty or mono >= self._next_status:
            self._next_status = mono + self.config.status_every_s
            self._status_dirty = False
            self._publish_status(self._status(wall))

    def shutdown(self) -> None:
        """ESTOP every reachable node (hold) and publish STOPPED."""
        if self.state is GatewayState.STOPPED:
            return
        self._estop_all()
        self._set(GatewayState.STOPPED, "gateway stopped: nodes ESTOPped (holding)")
        self._publish_status(self._status(self._wall()))

    # --- internals ---------------------------------------------------------------------------
    def _status(self, wall: float) -> dict:
        """The ``GATEWAY_STATUS`` payload: state, message, ``plan_id`` (the plan the state
        concerns, or null: what a streamer compares, never the message) and the setpoint
        counters (applied, dropped_late, ignored, refused: undecodable or invalid inputs are
        counted there)."""
        abort = self._abort
        return GatewayStatus(wall, self.state, self.message, self._concerns, GatewayCounters(**self._n), self.map.vehicle,
                             tuple(a.link for a in self.map.links), None if abort is None else abort.abort_id,
                             self._following.arm_t, None if abort is None else abort.reason).to_dict()

    def _wait_s(self) -> float:
        mono, wall = self._mono(), self._wall()
        waits = [self._next_heartbeat - mono, self._next_publish - mono, 0.02]
        if self._pending:
            waits.append(self._pending[0].t_exec - wall)
        return max(0.0, min(waits))

    def _set(self, state: GatewayState, message: str, plan_id: str | None | EllipsisType = ...) -> None:
        """Change the state; ``plan_id`` is the plan it concerns (default: the armed one)."""
        concerns = self._armed if isinstance(plan_id, EllipsisType) else plan_id
        if (state, message, concerns) != (self.state, self.message, self._concerns):
            if state is not self.state:
                log.info("%s -> %s (plan %s): %s", self.state.value, state.value, concerns, message)
            self.state, self.message, self._concerns = state, message, concerns
            self._status_dirty = True

    def _note(self, message: str, plan_id: str | None | EllipsisType = ...) -> None:
        """Change the status message, keeping the state."""
        self._set(self.state, message, self._concerns if isinstance(plan_id, EllipsisType) else plan_id)

    def _handle(self, received: float, item: object) -> None:
        if isinstance(item, BadInput):
            self._n["refused"] += 1
            self._note(f"refused input: {item}")
        elif isinstance(item, Abort):
            aborted = self._armed
            self._pending.clear()
            self._following.disarm()
            self._abort = item
            self._estop_all()
            if self.state is not GatewayState.FAULT:
                self._set(GatewayState.ESTOP, f"abort: {item.reason or 'no reason given'}", aborted)
            self._status_dirty = True  # every abort heard is confirmed at once (its id in the status)
        elif isinstance(item, Arm):
            self._arm(item, received)
        elif isinstance(item, Setpoint):
            self._receive(received, item)

    def _arm(self, arm: Arm, received: float) -> None:
        """Take ``arm`` (received at UNIX s ``received``) as ``runtime.arming`` decides; a repeat,
        a refused switch or an arm while faulted or starting is not taken."""
        decision = self._following.decide(arm, self.state in (GatewayState.ARMED, GatewayState.RUNNING), self._abort)
        if decision is ArmDecision.REPEAT:  # the streamer's resend, or issued before the abort in force
            return
        if decision is ArmDecision.REFUSED:
            self._n["refused"] += 1
            self._note(f"refused a switch to plan {arm.plan_id}: it replaces plan {arm.replaces} but does not come "
                       "from the streamer that armed it")
            return
        if decision is ArmDecision.SWITCH:
            # a replan while moving: no stop; the replaced plan's setpoints due before the switch stay
            self._pending = [sp for sp in self._pending if sp.t_exec < arm.t_start]
            self._following.apply(arm, decision)
            self.last_arm_wall = received
            self._completed = False
            self._note(f"switching to plan {arm.plan_id} at t_start {arm.t_start:.3f} (replaces {arm.replaces})", plan_id=arm.plan_id)
            self._status_dirty = True  # at once, even unchanged: its arm_t confirms the Arm to the streamer
            return
        if self.state in (GatewayState.FAULT, GatewayState.STARTING):
            self._note(f"cannot arm plan {arm.plan_id}: {self.state.value} ({self.message})", plan_id=arm.plan_id)
            return
        try:
            for node in self.nodes.values():
                node.estop(False)
        except FirmwareError as exc:
            self._fault(f"arming plan {arm.plan_id} failed: {exc}", plan_id=arm.plan_id)
            return
        self._pending.clear()
        self._following.disarm()
        self._following.apply(arm, ArmDecision.PREEMPT)
        self.last_arm_wall = received
        self._abort = None
        self._completed = False
        self._set(GatewayState.ARMED, f"armed plan {arm.plan_id} (t_start {arm.t_start:.3f})")
        self._status_dirty = True  # at once, even unchanged: its arm_t confirms the Arm to the streamer

    def _receive(self, received: float, sp: Setpoint) -> None:
        if self.state not in (GatewayState.ARMED, GatewayState.RUNNING, GatewayState.HOLD):
            self._n["ignored"] += 1
            return
        if not self._following.accepts(sp.plan_id, sp.t_exec):
            self._n["ignored"] += 1
            self._note(f"ignoring setpoints of plan {sp.plan_id} (armed: {self._armed})")
            return
        try:
            self._validate(sp)
        except (BadInput, AngleOutOfRange) as exc:
            self._n["refused"] += 1
            self._set(GatewayState.HOLD, f"setpoint seq {sp.seq} refused: {exc}; holding")
            return
        if len(self._pending) >= self.config.max_pending:
            self._n["refused"] += 1
            self._note(f"setpoint seq {sp.seq} refused: {len(self._pending)} already pending")
            return
        self._last_activity = max(self._last_activity, received)
        self._pending.append(sp)
        self._pending.sort(key=lambda s: s.t_exec)

    def _validate(self, sp: Setpoint) -> None:
        for a in self.map.links:
            if a.link not in sp.angles:
                raise BadInput(f"link {a.link} missing")
            a.calibration.check(sp.angles[a.link])

    def _apply_due(self, wall: float) -> None:
        due = [sp for sp in self._pending if sp.t_exec <= wall]
        if not due:
            return
        del self._pending[:len(due)]
        # late ones are dropped (newer ones follow), except the plan's last: none follows it, and
        # its angles are those the plan ends at rest on (dropped, the elbows would miss the end
        # and the gateway report stale setpoints instead of done)
        fresh = [sp for sp in due if wall - sp.t_exec <= self.config.period_s or sp.last]
        self._n["dropped_late"] += len(due) - (1 if fresh else 0)
        if not fresh:
            return
        sp = fresh[-1]
        try:
            for node_id, node in self.nodes.items():
                node.set_angles([sp.angles[a.link] for a in self.map.channels(node_id)])
        except AngleOutOfRange as exc:  # validated on receipt; kept for safety
            self._set(GatewayState.HOLD, f"setpoint seq {sp.seq} refused: {exc}; holding")
            return
        except FirmwareError as exc:
            self._fault(f"setpoint seq {sp.seq} not applied: {exc}")
            return
        self._n["applied"] += 1
        self._completed = sp.last
        self._last_activity = max(self._last_activity, sp.t_exec)
        if self.state is not GatewayState.RUNNING:
            self._set(GatewayState.RUNNING, f"running plan {sp.plan_id}")

    def _check_nodes(self, mono: float) -> None:
        problems = []
        for node_id, node in self.nodes.items():
            problem = self._node_problem(node_id, node, mono)
            if problem:
                problems.append(problem)
        if self.state is GatewayState.STARTING:
            if not problems:
                self._estop_all()
                if self._abort is not None:  # an abort came (or was learned) while starting: it holds
                    self._set(GatewayState.ESTOP, f"{len(self.nodes)} node(s) ready; abort in force: "
                                                  f"{self._abort.reason or 'no reason given'}", None)
                else:
                    self._set(GatewayState.IDLE, f"{len(self.nodes)} node(s) ready, ESTOP held until arm")
            elif mono - self._started_mono > self.config.startup_timeout_s:
                self._fault("; ".join(problems))
            else:
                self._note("waiting for " + "; ".join(problems))
        elif problems and self.state not in (GatewayState.FAULT, GatewayState.STOPPED):
            self._fault("; ".join(problems))
        elif not problems and self.state is GatewayState.FAULT:
            self._estop_all()
            self._set(GatewayState.ESTOP, "every node answers again: ESTOP held, re-arm to resume")

    def _node_problem(self, node_id: int, node: NodeHandle, mono: float) -> str:
        if not node.connected:
            return f"node {node_id}: port not connected ({getattr(node, 'last_error', '') or 'not opened yet'})"
        if self._handshaken.get(node_id) != node.generation:
            try:
                node.handshake()
            except FirmwareError as exc:
                return f"node {node_id}: handshake failed: {exc}"
            self._handshaken[node_id] = node.generation
            if self.state in (GatewayState.FAULT, GatewayState.ESTOP):
                try:
                    node.estop(True)
                except FirmwareError as exc:
                    return f"node {node_id}: ESTOP failed: {exc}"
        reading = node.latest()
        if reading is None:
            return f"node {node_id}: no STATE received"
        age = mono - reading.t
        if age > self.config.node_timeout_s:
            return f"node {node_id}: no STATE for more than {self.config.node_timeout_s:.2f} s"
        if not reading.flags & StatusFlag.CONFIGURED:
            return f"node {node_id}: not configured"
        return ""

    def _fault(self, message: str, plan_id: str | None | EllipsisType = ...) -> None:
        """FAULT, about ``plan_id`` (default: the plan that was armed)."""
        concerns = self._armed if isinstance(plan_id, EllipsisType) else plan_id
        self._pending.clear()
        self._following.disarm()
        self._estop_all()
        self._set(GatewayState.FAULT, message, concerns)

    def _estop_all(self) -> None:
        for node in self.nodes.values():
            if node.connected:
                try:
                    node.estop(True)
                except FirmwareError:
                    pass  # reported by the health check

    def _elbow_state(self, wall: float, mono: float) -> dict:
        angles: dict[str, float] = {}
        ok = True
        for node_id, node in self.nodes.items():
            reading = node.latest()
            fresh = (node.connected and reading is not None
                     and mono - reading.t <= self.config.node_timeout_s
                     and reading.flags & StatusFlag.CONFIGURED)
            if not fresh or reading is None or reading.flags & StatusFlag.POT_FAULT:
                ok = False
            if fresh and reading is not None:
                # a node reporting more or fewer channels than mapped must not stop the gateway's loop
                for a, value in zip(self.map.channels(node_id), reading.angles_rad, strict=False):
                    angles[a.link] = value
        return ElbowState(wall, angles, bool(ok)).to_dict()
