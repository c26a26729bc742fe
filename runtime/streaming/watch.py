"""What a streamer hears while it streams, from the Zenoh callbacks: reasons to stop and news.

Each callback only decodes, compares ids and enums under a lock and wakes the tick loop; the
loop reads ``reasons()``. Reasons to stop: another streamer's ``Arm`` (preemption; or an
agent that followed our plan now following another, when that ``Arm`` did not reach us), an
``Abort`` it did not send (an operator's, told by its ``abort_id``), an agent's or the
gateway's liveliness token gone, an agent in ``deadman`` or the gateway in a stop state for
the armed plan. News: each agent's tracking error (time scaling, replanning), the latest
corridor update (``runtime.streaming.world``), and who has confirmed our latest ``Arm`` (a
party echoes its ``Arm.t`` in its state, naming our plan, armed or following it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from planner.errors import BadInput, one_line
from runtime.streaming.world import CorridorUpdate
from runtime.wire import Abort, AgentState, Arm, GatewayState, GatewayStatus, Mode, WireError

log = logging.getLogger("atugv.stream")
GATEWAY_STOP_STATES = (GatewayState.FAULT, GatewayState.ESTOP, GatewayState.HOLD)  # the elbows no longer follow the plan


@dataclass(frozen=True)
class Preemption:
    """Another plan armed over ours: its id, and how we know (its Arm, or an agent following it)."""

    plan_id: str
    how: str


@dataclass(frozen=True)
class Reasons:
    """A snapshot of the reasons to stop (None: none of that kind)."""

    stop: str | None  # stop() was called (Ctrl-C, SIGTERM, a caller)
    preempted_by: Preemption | None
    lost: str | None  # who of the required parties is gone or stopped
    operator_abort: Abort | None


@dataclass(frozen=True)
class HeardCorridor:
    """A corridor update and when it was heard (monotonic s); ``version`` counts updates."""

    update: CorridorUpdate
    heard: float
    version: int


class StreamWatch:
    """The streamer's ears. ``required`` maps liveliness keys to who they are; ``cells`` are the
    plan's powered cells; ``needs_gateway`` whether the plan moves elbows."""

    def __init__(self, required: dict[str, str], cells: tuple[int, ...], needs_gateway: bool) -> None:
        self.wake = threading.Event()
        self._lock = threading.Lock()
        self.required, self.cells, self.needs_gateway = required, cells, needs_gateway
        self._stop: str | None = None
        self._preempted_by: Preemption | None = None
        self._lost: str | None = None
        self._operator_abort: Abort | None = None
        self._armed: Arm | None = None
        self._ours: set[str] = set()  # every plan id we armed (the first and our replans)
        self._following: set[int] = set()  # cells whose agent reported one of our plans armed or tracking
        self._armed_wall = float("inf")  # UNIX s of our first Arm: states before it are of another run
        self._own_aborts: set[str] = set()  # ids of the aborts this streamer sent
        # ids of aborts in force before our arm: a state still naming one after it is stale
        # (sent before the agent heard our arm), never a new abort
        self._earlier_aborts: set[str] = set()
        self._gateway_acked = False
        self._errors: dict[int, tuple[float, float]] = {}  # cell -> (monotonic receive time, error m)
        self._corridor: HeardCorridor | None = None
        self._corridor_versions = 0
        self._parties = {f"agent of cell {c}" for c in cells} | ({"servo gateway"} if needs_gateway else set())
        self._confirmed: set[str] = set()  # the parties that confirmed our latest Arm
        self._last_heard: dict[str, str] = {}  # party -> its latest state and plan, in words (why it did not confirm)
        self.all_confirmed = threading.Event()  # set once every party has (a wake of its own: not the tick loop's)

    # --- what the loop tells the watch -------------------------------------------------------
    def armed(self, arm: Arm, first: bool) -> None:
        """Our own ``arm`` (set before it goes out: hearing it is no preemption)."""
        with self._lock:
            self._armed = arm
            self._ours.add(arm.plan_id)
            self._confirmed = set()
            self.all_confirmed.clear()
            if first:
                self._armed_wall = time.time()

    def unconfirmed(self) -> list[str]:
        """The parties that have not confirmed our latest Arm yet, sorted."""
        with self._lock:
            return sorted(self._parties - self._confirmed)

    def unconfirmed_why(self) -> list[str]:
        """The same, each with what it last reported (``agent of cell 2 (last heard: deadman,
        plan <id>)``) or that nothing was heard from it."""
        with self._lock:
            return [f"{who} ({self._last_heard.get(who, 'nothing heard from it')})" for who in sorted(self._parties - self._confirmed)]

    def _confirm(self, who: str, arm_t: float | None) -> None:
        """``who`` echoed ``arm_t``: a confirmation when it is our latest Arm's (under the lock)."""
        assert self._armed is not None
        if arm_t != self._armed.t or who in self._confirmed:
            return
        self._confirmed.add(who)
        if self._confirmed >= self._parties:
            self.all_confirmed.set()

    def earlier_aborts(self, abort_ids: Iterable[str]) -> None:
        """Aborts in force before our arm (pre-flight heard them)."""
        with self._lock:
            self._earlier_aborts.update(abort_ids)

    def sending_abort(self, abort_id: str) -> None:
        with self._lock:
            self._own_aborts.add(abort_id)

    def stop(self, reason: str) -> None:
        with self._lock:
            if self._stop is None:
                self._stop = reason
        self.wake.set()

    def reasons(self) -> Reasons:
        with self._lock:
            return Reasons(self._stop, self._preempted_by, self._lost, self._operator_abort)

    def worst_error(self, max_age_s: float) -> float | None:
        """The largest tracking error (m) reported by an agent within ``max_age_s``, or None."""
        now = time.monotonic()
        with self._lock:
            fresh = [e for t, e in self._errors.values() if now - t <= max_age_s]
        return max(fresh) if fresh else None

    def corridor(self) -> HeardCorridor | None:
        """The latest corridor update heard (kept: it is the world as last heard)."""
        with self._lock:
            return self._corridor

    # --- callbacks (Zenoh threads): decode, compare, wake; never raise -----------------------
    def on_arm(self, sample: Any) -> None:
        try:
            arm = Arm.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            ours = self._armed
            if ours is None or arm == ours or self._preempted_by is not None:
                return
            if 0 < arm.t < ours.t:  # a resend of an Arm issued before ours: the parties ignore it too (runtime.arming)
                return
            if arm.replaces is not None and arm.replaces == ours.plan_id and arm.armed_by != ours.armed_by:
                # a switch of our plan from another session: the agents refuse it (runtime.arming)
                log.warning("ignoring an Arm of plan %s that claims to replace ours from session '%s'", arm.plan_id,
                            one_line(arm.armed_by))
                return
            self._preempted_by = Preemption(arm.plan_id, f"t_start {arm.t_start:.3f}")
        self.wake.set()

    def on_abort(self, sample: Any) -> None:
        try:
            abort = Abort.from_bytes(sample.payload.to_bytes())
        except WireError:
            abort = Abort("undecodable abort")
        with self._lock:
            if abort.abort_id in self._own_aborts or self._operator_abort is not None:
                return
            self._operator_abort = abort
        self.wake.set()

    def on_alive(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            return
        key = str(sample.key_expr)
        who = self.required.get(key)
        if who is None:
            return
        with self._lock:
            if self._lost is None:
                self._lost = f"{who} lost ({key})"
        self.wake.set()

    def on_agent_state(self, sample: Any) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            armed = self._armed
            if st.cell in self.cells:
                self._last_heard[f"agent of cell {st.cell}"] = f"last heard: {st.mode.value}, plan {st.plan_id}"
            if armed is None and st.abort_id is not None:
                self._earlier_aborts.add(st.abort_id)
            if armed is not None and self._switched_away(st):
                self._preempted_by = Preemption(str(st.plan_id), f"the agent of cell {st.cell} follows it; its Arm was not heard here")
                self.wake.set()
                return
            if armed is None or st.plan_id != armed.plan_id:
                return
            if st.mode in (Mode.ARMED, Mode.TRACKING, Mode.DONE) and st.cell in self.cells:
                self._confirm(f"agent of cell {st.cell}", st.arm_t)
            if st.mode is Mode.ABORTED and self._foreign_abort(st.abort_id, st.abort_reason, st.t):
                self.wake.set()
                return
            if st.mode is Mode.TRACKING and st.error is not None and st.cell in self.cells:
                self._errors[st.cell] = (time.monotonic(), float(st.error))
            # states stamped before the plan's start may still be those of an earlier run of
            # the same plan id; from t_start + 0.1 s on, deadman is a fault of this run
            if st.mode is not Mode.DEADMAN or st.t < armed.t_start + 0.1 or st.cell not in self.cells or self._lost is not None:
                return
            self._lost = f"agent of cell {st.cell} stopped (deadman: its poses or setpoints went stale, or it lost the track)"
        self.wake.set()

    def _foreign_abort(self, abort_id: str | None, reason: str | None, t: float) -> bool:
        """Whether a party's state (stamped ``t``, UNIX s) shows it obeyed an Abort we did not
        send, after our arm: an operator's, which in a peer mesh may reach the parties before or
        instead of us; recorded as that Abort (its id and reason), to stop as for it. Under the lock."""
        if (t <= self._armed_wall or abort_id in self._own_aborts or abort_id in self._earlier_aborts
                or self._operator_abort is not None):
            return False
        self._operator_abort = Abort(reason or "", abort_id or "")
        return True

    def _switched_away(self, st: AgentState) -> bool:
        """Whether ``st`` shows an agent that followed one of our plans now following another
        (armed or tracking it): a newer Arm reached that agent and not us (in a peer mesh a
        one-shot put can miss one subscriber). Called under the lock; records who follows us."""
        if st.cell not in self.cells or st.mode not in (Mode.ARMED, Mode.TRACKING) or st.plan_id is None:
            return False
        if st.plan_id in self._ours:
            self._following.add(st.cell)
            return False
        return st.cell in self._following and self._preempted_by is None

    def on_gateway_status(self, sample: Any) -> None:
        try:
            st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        except BadInput:  # a malformed status is ignored (the gateway's liveliness is watched)
            return
        with self._lock:
            armed = self._armed
            self._last_heard["servo gateway"] = f"last heard: {st.state.value}, plan {st.plan_id}"
            if armed is None and st.abort_id is not None:
                self._earlier_aborts.add(st.abort_id)
            if armed is None or not self.needs_gateway or self._lost is not None:
                return
            if st.abort_id is not None and st.abort_id in self._earlier_aborts and not self._gateway_acked:
                return  # a status sent before the gateway heard our arm
            ours = isinstance(st.plan_id, str) and st.plan_id == armed.plan_id  # by id, never by the message's words
            if st.state in (GatewayState.ARMED, GatewayState.RUNNING) and ours:
                self._gateway_acked = True  # later stop states are about this run
                self._confirm("servo gateway", st.arm_t)
                return
            if st.abort_id is not None and st.abort_id in self._own_aborts:
                return  # the gateway confirming our own abort
            if st.state is GatewayState.ESTOP and st.abort_id is not None and self._gateway_acked:
                # after it took our arm, an abort it obeys is a new one: ours (above) or another's
                if self._foreign_abort(st.abort_id, st.abort_reason, st.t):
                    self.wake.set()
                    return
                if self._operator_abort is not None and st.abort_id == self._operator_abort.abort_id:
                    return  # the gateway obeying the operator's abort we already stop for
            # a status naming our plan in any other state (e.g. "cannot arm plan <id>: fault")
            # means the gateway will not follow it; after it acknowledged, the stop states do
            if not (ours or (self._gateway_acked and st.state in GATEWAY_STOP_STATES)):
                return
            self._lost = f"servo gateway in {st.state.value} ({one_line(st.message)})"
        self.wake.set()

    def on_corridor(self, sample: Any) -> None:
        try:
            update = CorridorUpdate.from_bytes(sample.payload.to_bytes())
        except BadInput as exc:
            log.warning("ignoring a corridor update: %s", one_line(str(exc)))
            return
        with self._lock:  # the tick loop polls it every tick (no wake: the ticks keep their pace)
            self._corridor_versions += 1
            self._corridor = HeardCorridor(update, time.monotonic(), self._corridor_versions)


__all__ = ["GATEWAY_STOP_STATES", "HeardCorridor", "Preemption", "Reasons", "StreamWatch"]
