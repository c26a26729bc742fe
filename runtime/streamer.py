"""The streamer: arms the agents with a verified plan and publishes its setpoints on time.

``Streamer(session, plan, settings).run()`` (plan: a ``PlanDocument`` or its dict) (in-process: tests, demo) and ``atugv stream``.

1. Refuses (BadInput, exit 2) a plan whose status is not ``optimal``, whose id is not the hash
   of its request and samples, or that the independent verifier, run here on the document
   itself, does not pass (the failed checks named); then bounds the tick table before it is
   built.
2. Checks by Zenoh liveliness that every required agent is alive: each powered cell's
   ``keys.alive_agent_key(cell)`` and, when the vehicle has unpowered cells, the servo gateway
   ``keys.ALIVE_GATEWAY``; refuses naming who is missing (``AgentsMissing``, exit 5).
3. Publishes ``Arm(plan_id, t_start)`` on ``keys.CONTROL_ARM`` with ``t_start = now + start_in``
   (UNIX s, default 1 s ahead): the common start of every agent.
4. For each sample k (the plan's rate, or ``rate_hz`` by linear interpolation) publishes every
   powered cell's ``CellSetpoint`` (``keys.cell_setpoint_key``) and the motorized elbows'
   ``ElbowSetpoints`` (``keys.ELBOW_SETPOINTS``) with ``t_exec = t_start + t_k``, each ``lead``
   seconds (default one period) before ``t_exec``, paced on the monotonic clock. Samples whose
   ``t_exec`` has already passed when their turn comes are skipped (counted, never sent late).
5. ``stop(reason)`` (Ctrl-C/SIGTERM in the CLI) publishes ``Abort(reason)`` on
   ``keys.CONTROL_ABORT`` and returns ``ABORTED``. Another ``Arm`` seen on ``CONTROL_ARM`` (a
   newer plan, or the same plan re-armed at another start) preempts: the streamer stops
   publishing at once, without aborting, and returns ``PREEMPTED``.
6. While streaming it watches every required agent: when one's liveliness token disappears
   (its process died or its link was cut), or a robot agent reports ``deadman`` for this plan
   (its motion capture or setpoints went stale, or its tracking error passed its limit), or
   the servo gateway reports ``fault``, ``estop`` or ``hold`` (its elbows no longer follow the
   plan while the robots would), it
   publishes ``Abort("<who> lost (<key>)")`` / ``Abort("agent of cell i stopped (deadman)")``
   at once, so the rest of the vehicle stops too (the cells are bolted together), and
   returns ``AGENT_LOST`` (exit 5).
7. If its own Zenoh session fails under it (closed, link gone: ``zenoh.ZError`` on a put) it
   returns ``LINK_LOST`` (exit 4): nothing more can be sent, and every agent stops on its
   deadman (no setpoints for 0.3 s).
"""

from __future__ import annotations

import logging
import math
import re
import sys
import threading
import time
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any, Mapping, TypeGuard

import msgspec
import numpy as np

from planner.bounds import check_samples
from planner.errors import AtugvError, BadInput
from planner.plan_document import PlanDocument
from runtime import keys
from runtime.preflight import PreflightSettings, preflight
from runtime.replanning import Attempt, CorridorUpdate, Replanner, ReplanSettings, ReplanState, done_future, measured_offset
from runtime.time_scaling import ScalingSettings
from runtime.wire import (
    Abort,
    AgentState,
    Arm,
    CellSetpoint,
    ElbowSetpoints,
    GatewayState,
    GatewayStatus,
    Mode,
    WireError,
    one_line,
)

log = logging.getLogger("atugv.stream")
PLAN_ID_RE = re.compile(r"^[0-9a-f]{16}$")
GATEWAY_STOP_STATES = (GatewayState.FAULT, GatewayState.ESTOP, GatewayState.HOLD)  # the elbows no longer follow the plan


class AgentsMissing(AtugvError):
    """A required agent (robot agent or servo gateway) is not alive. Exit code 5."""

    kind = "failed"
    exit_code = 5


class StreamOutcome(str, Enum):
    COMPLETED = "completed"  # every sample published
    ABORTED = "aborted"  # stopped by stop(); Abort published
    PREEMPTED = "preempted"  # another plan armed; stopped publishing, no abort
    AGENT_LOST = "agent_lost"  # a required agent's liveliness token disappeared; Abort published
    LINK_LOST = "link_lost"  # the streamer's own session failed; the agents stop on their deadman
    OPERATOR_ABORT = "operator_abort"  # someone else's Abort (atugv abort, another tool): stopped, none published
    FELL_BEHIND = "fell_behind"  # its ticks were late (skipped) for longer than max_late_s; Abort published


@dataclass(frozen=True)
class StreamResult:
    outcome: StreamOutcome
    plan_id: str
    t_start: float  # UNIX s
    published: int  # ticks published
    skipped: int  # ticks skipped because their t_exec had passed
    message: str = ""
    replans: tuple[dict[str, Any], ...] = ()  # one record per replan attempt (runtime.replanning.Attempt.record)


@dataclass(frozen=True)
class StreamSettings:
    """``start_in`` (s) until the common start; ``rate_hz`` publish rate (None: the plan's);
    ``lead`` (s) publish ahead of t_exec (None: one period); ``alive_timeout`` (s) for the
    liveliness query; ``verify`` runs the independent verifier on the plan before anything
    is armed (False only in transport benchmarks); ``preflight`` the checks of the live
    vehicle before arming (``runtime.preflight``; None skips them: fakes in tests, or an
    operator's ``--no-preflight``); ``scaling`` slows the plan's clock while the worst reported
    tracking error is large (``runtime.time_scaling``; None: the plan's own timing);
    ``max_late_s`` (s): when every tick for this long was late (skipped, never sent late), the
    streamer aborts (``fell_behind``) instead of reporting a run it did not stream."""

    start_in: float = 1.0
    rate_hz: float | None = None
    lead: float | None = None
    alive_timeout: float = 2.0
    verify: bool = True
    preflight: PreflightSettings | None = PreflightSettings()
    scaling: ScalingSettings | None = None  # slow the plan's clock when a cell falls behind (runtime.time_scaling)
    max_late_s: float = 0.25  # consecutive late (skipped) ticks for this long: abort, the stream is not keeping up
    replan: ReplanSettings | None = None  # replan while moving on a tracking error or a new corridor (runtime.replanning)

    def __post_init__(self) -> None:
        _positive_or_zero(self.start_in, "--start-in")
        if self.rate_hz is not None and not (_finite(self.rate_hz) and self.rate_hz > 0):
            raise BadInput(f"--rate: must be > 0 Hz, got {self.rate_hz}")
        if self.lead is not None:
            _positive_or_zero(self.lead, "--lead")
        if not (_finite(self.alive_timeout) and self.alive_timeout > 0):
            raise BadInput(f"--alive-timeout: must be > 0 s, got {self.alive_timeout}")
        if not (_finite(self.max_late_s) and self.max_late_s > 0):
            raise BadInput(f"max_late_s: must be > 0 s, got {self.max_late_s}")
        if self.replan is not None and self.scaling is not None:
            raise BadInput("--replan and --time-scaling: choose one (a replan starts on the plan's own clock)")
        if self.replan is not None and self.rate_hz is not None:
            raise BadInput("--replan: streams at the plan's own rate (leave out --rate)")


def _finite(x: Any) -> TypeGuard[float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _positive_or_zero(x: Any, name: str) -> None:
    if not (_finite(x) and x >= 0):
        raise BadInput(f"{name}: must be a finite number >= 0 s, got {x}")


# ---------------------------------------------------------------------------------------------
# The schedule: what to publish at each tick, from the plan samples.


@dataclass(frozen=True)
class Schedule:
    """Tick times ``t`` (s from t_start) and per-tick arrays: ``p``/``v``/``a`` (T, C, 2) for the
    powered cells ``cells``, ``elbows`` (T, L) for the motorized ``links``."""

    plan_id: str
    rate_hz: float
    t: np.ndarray
    cells: tuple[int, ...]
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    links: tuple[str, ...]
    elbows: np.ndarray
    needs_gateway: bool

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def check_plan(plan: PlanDocument | Mapping[str, Any], *, verify: bool = True) -> PlanDocument:
    """The typed plan, or BadInput for a plan that does not fit the plan format, is not
    optimal, whose id is not the hash of its request and samples, or that the independent
    verifier — run here, on this very document — does not pass. The plan's own
    ``verification`` field is not trusted: a plan edited after it was verified is refused,
    naming the failed checks. ``verify=False`` is for benchmarks of the transport only."""
    doc = PlanDocument.of(plan)
    if not doc.optimal:
        raise BadInput(f"plan {doc.id}: status is '{doc.status.value}', only 'optimal' plans are streamed")
    if not verify:
        return doc
    from planner.plan_file import plan_id
    from planner.verify import verify_document

    table = doc.to_dict()
    expected = plan_id(table)
    if expected != doc.id:
        raise BadInput(f"plan {one_line(doc.id)}: the id does not match its request and samples (they hash to {expected}): "
                       "the plan was changed after it was made")
    report = verify_document(table)
    if not report.passed:
        from planner.verification.report import failed_checks

        why = failed_checks(report.to_dict()) or [report.reason or report.status.value]
        raise BadInput(f"plan {doc.id}: the independent verifier finds it {report.status.value}: {'; '.join(why)}")
    return doc


def build_schedule(plan: PlanDocument | Mapping[str, Any], rate_hz: float | None = None) -> Schedule:
    """The tick table of a plan (powered cells and motorized links only); a plan that does not
    fit the plan format is a BadInput naming the field."""
    doc = PlanDocument.of(plan)
    samples = doc.samples
    t = samples.times()
    powered, links = doc.vehicle.powered, doc.vehicle.motorized_links
    rate = float(samples.rate_hz)
    # bounded before any per-tick array is built
    check_samples(float(t[-1] - t[0]), float(rate_hz if rate_hz is not None else rate), f"plan {doc.id}: schedule")
    n = len(t)
    p = np.stack([samples.position(c) for c in powered], axis=1) if powered else np.zeros((n, 0, 2))
    v = np.stack([samples.velocity(c) for c in powered], axis=1) if powered else np.zeros((n, 0, 2))
    a = np.stack([samples.acceleration(c) for c in powered], axis=1) if powered else np.zeros((n, 0, 2))
    e = np.stack([samples.elbow(name) for name in links], axis=1) if links else np.zeros((n, 0))
    if rate_hz is not None and abs(rate_hz - rate) > 1e-9 * rate:
        rate = float(rate_hz)
        t_new = np.arange(0.0, t[-1], 1.0 / rate)
        if t_new.size == 0 or t[-1] - t_new[-1] > 1e-9:
            t_new = np.append(t_new, t[-1])
        p, v, a = (_interp(t, x, t_new) for x in (p, v, a))
        e = _interp(t, e, t_new)
        t = t_new
    return Schedule(doc.id, rate, t - t[0], powered, p, v, a, links, e, bool(doc.vehicle.unpowered))


def _interp(t: np.ndarray, x: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    flat = x.reshape(len(t), -1)
    out = np.empty((len(t_new), flat.shape[1]))
    for k in range(flat.shape[1]):
        out[:, k] = np.interp(t_new, t, flat[:, k])
    return out.reshape((len(t_new), *x.shape[1:]))


def required_tokens(schedule: Schedule) -> dict[str, str]:
    """Liveliness key -> who it is, for every agent the plan needs."""
    out = {keys.alive_agent_key(c): f"agent of cell {c}" for c in schedule.cells}
    if schedule.needs_gateway:
        out[keys.ALIVE_GATEWAY] = "servo gateway"
    return out


def alive_tokens(session: Any, timeout: float) -> set[str]:
    """Key expressions of every liveliness token under ``keys.ALIVE_PREFIX``."""
    out: set[str] = set()
    for reply in session.liveliness().get(keys.ALIVE_PREFIX + "/**", timeout=timeout):
        if reply.ok is not None:
            out.add(str(reply.ok.key_expr))
    return out


def check_agents_alive(session: Any, schedule: Schedule, timeout: float) -> None:
    """Raise ``AgentsMissing`` naming every required agent without a liveliness token after
    ``timeout`` (s). The liveliness query is asked again until then: on a loaded machine one
    answer came back complete but empty while a liveliness subscriber saw the tokens."""
    needed = required_tokens(schedule)
    deadline = time.monotonic() + timeout
    while True:
        alive = alive_tokens(session, max(0.1, deadline - time.monotonic()))
        missing = [f"{who} ({key})" for key, who in needed.items() if key not in alive]
        if not missing:
            return
        if time.monotonic() >= deadline:
            raise AgentsMissing(f"plan {schedule.plan_id}: not alive: {', '.join(missing)}")
        time.sleep(0.05)  # the next query: the tokens are seen within a round trip when they exist


# ---------------------------------------------------------------------------------------------
# The streamer.


class Streamer:
    """Streams one plan on an open session. ``run()`` blocks until the plan is done, ``stop()``
    is called (from any thread) or another plan is armed."""

    def __init__(self, session: Any, plan: PlanDocument | Mapping[str, Any], settings: StreamSettings = StreamSettings()) -> None:
        doc = check_plan(plan, verify=settings.verify)
        self.document = doc
        self.session = session
        self.settings = settings
        self.schedule = build_schedule(doc, settings.rate_hz)
        self.lead = settings.lead if settings.lead is not None else self.schedule.period
        self._wake = threading.Event()
        self._lock = threading.Lock()
        self._stop_reason: str | None = None
        self._preempted_by: Arm | None = None
        self._armed: Arm | None = None
        self._lost: str | None = None  # who of the required agents disappeared
        self._progress = (0, 0)  # (published, skipped) ticks so far
        self._gateway_acked = False  # the gateway reported our plan armed or running
        self._operator_abort: Abort | None = None  # an Abort we did not publish
        self._aborting = False  # set before our own Abort goes out: what we hear after is ours
        self._armed_wall = math.inf  # UNIX time of our Arm: agents' states before it are of another run
        self._errors: dict[int, tuple[float, float]] = {}  # cell -> (monotonic receive time, tracking error m)
        self._replans = ReplanState()
        self._replanner: Replanner | None = None
        self._plan_share: Any = None  # runtime.plan_share.PlanShare while streaming: observers fetch the armed plans

    @property
    def plan_id(self) -> str:
        return self.schedule.plan_id

    def stop(self, reason: str = "streamer stopped") -> None:
        """Ask ``run`` to publish ``Abort(reason)`` and return (thread-safe, idempotent)."""
        with self._lock:
            if self._stop_reason is None:
                self._stop_reason = reason
        self._wake.set()

    def _on_arm(self, sample: Any) -> None:
        try:
            arm = Arm.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            if self._armed is None or arm == self._armed or self._preempted_by is not None:
                return
            self._preempted_by = arm
        self._wake.set()

    def _on_abort(self, sample: Any) -> None:
        try:
            abort = Abort.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            if self._aborting or self._operator_abort is not None:
                return
            self._operator_abort = abort
        self._wake.set()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            return
        key = str(sample.key_expr)
        who = required_tokens(self.schedule).get(key)
        if who is None:
            return
        with self._lock:
            if self._lost is None:
                self._lost = f"{who} lost ({key})"
        self._wake.set()

    def _on_agent_state(self, sample: Any) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with self._lock:
            armed = self._armed
            if (st.mode is Mode.ABORTED and armed is not None and st.plan_id == armed.plan_id and st.t > self._armed_wall
                    and not self._aborting and self._operator_abort is None):
                # an agent obeyed an Abort after our arm that we did not publish (an operator's; in
                # a peer mesh it may reach the agents and not us): stop as for that Abort
                self._operator_abort = Abort(st.abort_reason or "")
                self._wake.set()
                return
            if (armed is not None and st.plan_id == armed.plan_id and st.mode is Mode.TRACKING and st.error is not None
                    and st.cell in self.schedule.cells):
                self._errors[st.cell] = (time.monotonic(), float(st.error))
            # states stamped before the plan's start may still be those of an earlier run of
            # the same plan id; from t_start + 0.1 s on, deadman is a fault of this run
            if (armed is None or st.plan_id != armed.plan_id or st.mode is not Mode.DEADMAN
                    or st.t < armed.t_start + 0.1 or st.cell not in self.schedule.cells or self._lost is not None):
                return
            self._lost = f"agent of cell {st.cell} stopped (deadman: its poses or setpoints went stale, or it lost the track)"
        self._wake.set()

    def _on_gateway_status(self, sample: Any) -> None:
        try:
            st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        except BadInput:  # a malformed status is ignored (the gateway's liveliness is watched)
            return
        state, message, concerns = st.state, st.message, st.plan_id
        with self._lock:
            armed = self._armed
            if armed is None or not self.schedule.needs_gateway or self._lost is not None:
                return
            ours = isinstance(concerns, str) and concerns == armed.plan_id  # by id, never by the message's words
            if state in (GatewayState.ARMED, GatewayState.RUNNING) and ours:
                self._gateway_acked = True  # later stop states are about this run
                return
            # a status naming our plan in any other state (e.g. "cannot arm plan <id>: fault")
            # means the gateway will not follow it; after it acknowledged, the stop states do
            if not (ours or (self._gateway_acked and state in GATEWAY_STOP_STATES)):
                return
            self._lost = f"servo gateway in {state.value} ({one_line(message)})"
        self._wake.set()

    def run(self, stop_event: threading.Event | None = None) -> StreamResult:
        """Check the agents, arm, stream. ``stop_event`` (optional) set = ``stop()``."""
        check_agents_alive(self.session, self.schedule, self.settings.alive_timeout)
        if self.settings.replan is not None and self._replanner is None:
            self._replanner = Replanner(self.settings.replan.nice)
            self._replanner.prime(self.document)
        if self.settings.preflight is not None:
            report = preflight(self.session, self.document, self.settings.preflight)
            log.info("plan %s: pre-flight passed: %s", self.plan_id, report.summary())
        watcher = None
        if stop_event is not None:
            watcher = threading.Thread(target=self._watch, args=(stop_event,), daemon=True, name="atugv-stream-stop")
            watcher.start()
        log.info("plan %s: arming (%d ticks at %g Hz)", self.plan_id, len(self.schedule.t), self.schedule.rate_hz)
        try:
            result = self._stream()
            if self._replans.attempts:
                result = replace(result, replans=tuple(a.record() for a in self._replans.attempts))
            log.info("plan %s: %s, %d ticks published, %d skipped%s", result.plan_id, result.outcome.value, result.published,
                     result.skipped, f": {result.message}" if result.message else "")
            return result
        finally:
            if self._replanner is not None:
                self._replanner.close()
                self._replanner = None
            self._wake.set()
            if watcher is not None:
                watcher.join()

    def _watch(self, stop_event: threading.Event) -> None:
        while not self._wake.is_set():
            if stop_event.wait(0.05):
                self.stop("stop requested")
                return

    def _stream(self) -> StreamResult:
        import zenoh

        s = self.session
        sched = self.schedule
        cc_block = zenoh.CongestionControl.BLOCK
        entities: list[Any] = []
        try:
            arm_pub = s.declare_publisher(keys.CONTROL_ARM, congestion_control=cc_block, priority=zenoh.Priority.REAL_TIME,
                                          express=True)
            abort_pub = s.declare_publisher(keys.CONTROL_ABORT, congestion_control=cc_block,
                                            priority=zenoh.Priority.REAL_TIME, express=True)
            # setpoints block rather than drop under congestion: a tick is then late as a whole
            # and skipped below (never sent late), instead of losing random cells of a tick
            qos = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=cc_block)
            cell_pubs = [s.declare_publisher(keys.cell_setpoint_key(c), **qos) for c in sched.cells]
            elbow_pub = s.declare_publisher(keys.ELBOW_SETPOINTS, **qos) if sched.links else None
            entities += [arm_pub, abort_pub, *cell_pubs] + ([elbow_pub] if elbow_pub else [])
            entities.append(s.declare_subscriber(keys.CONTROL_ARM, self._on_arm))
            entities.append(s.declare_subscriber(keys.CONTROL_ABORT, self._on_abort))
            entities.append(s.liveliness().declare_subscriber(keys.ALIVE_PREFIX + "/**", self._on_alive))
            entities.append(s.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", self._on_agent_state))
            entities.append(s.declare_subscriber(keys.GATEWAY_STATUS, self._on_gateway_status))
            entities.append(s.liveliness().declare_token(keys.ALIVE_STREAMER))
            mocap = None
            if self.settings.replan is not None:
                entities.append(s.declare_subscriber(keys.PLAN_CORRIDOR, self._on_corridor))
                self._replan_pub = s.declare_publisher(keys.REPLAN_EVENTS)
                entities.append(self._replan_pub)
                if self.settings.replan.measured_offset:
                    from runtime.measured_state import MocapCache

                    mocap = MocapCache(s)
                    entities.append(mocap)

            from runtime.plan_share import PlanShare

            self._plan_share = PlanShare(s, self.document)  # served before the arm: an observer that hears it can ask
            entities.append(self._plan_share)

            mono0 = time.monotonic()
            t_start = time.time() + self.settings.start_in
            mono_start = mono0 + self.settings.start_in
            arm = Arm(sched.plan_id, t_start)
            with self._lock:
                self._armed = arm
                self._armed_wall = time.time()
            arm_pub.put(arm.to_bytes())

            pid = sched.plan_id
            try:
                if self.settings.scaling is not None:
                    return self._ticks_scaled(sched, cell_pubs, elbow_pub, abort_pub, t_start, mono_start)
                return self._ticks(sched, cell_pubs, elbow_pub, abort_pub, t_start, mono_start, arm_pub, mocap)
            except zenoh.ZError as exc:
                with self._lock:
                    published, skipped = self._progress
                return StreamResult(StreamOutcome.LINK_LOST, pid, t_start, published, skipped,
                                    f"link lost ({exc}): the agents stop on their deadman")
        finally:
            for ent in reversed(entities):
                try:
                    ent.undeclare() if hasattr(ent, "undeclare") else ent.close()
                except Exception:
                    pass

    def _ticks(self, sched: Schedule, cell_pubs: list, elbow_pub: Any, abort_pub: Any, t_start: float,
               mono_start: float, arm_pub: Any = None, mocap: Any = None) -> StreamResult:
        """Publish every tick on time (or stop when interrupted); with ``replan``, switch to a
        verified replan at its switch tick (``Arm.replaces``) and go on from its sample 0."""
        published = skipped = 0
        late_since: float | None = None  # plan time of the first of consecutive late ticks
        pid = sched.plan_id
        t_start0 = t_start
        k = 0
        while k < len(sched.t):
            tk = float(sched.t[k])
            outcome = self._await_tick(mono_start + tk, abort_pub, t_start0, published, skipped)
            if outcome is not None:
                return outcome
            if self.settings.replan is not None:
                switched = self._take_switch(k)
                if switched is not None:
                    new_doc, new_sched = switched
                    t_start, mono_start = t_start + tk, mono_start + tk
                    arm = Arm(new_sched.plan_id, t_start, replaces=pid)
                    with self._lock:
                        self._armed = arm  # before it goes out: hearing our own switch is not a preemption
                        self.document, self.schedule = new_doc, new_sched
                    arm_pub.put(arm.to_bytes())
                    log.info("plan %s: switched to plan %s at tick %d", pid, new_sched.plan_id, k)
                    sched, pid, k, tk = new_sched, new_sched.plan_id, 0, 0.0
            if time.monotonic() > mono_start + tk:  # its t_exec has passed: never send late
                skipped += 1
                self._progress = (published, skipped)
                late_since = tk if late_since is None else late_since
                if tk - late_since >= self.settings.max_late_s:
                    return self._fell_behind(abort_pub, t_start0, published, skipped, tk - late_since)
                k += 1
                continue
            late_since = None
            t_exec = t_start + tk
            p, v, a = sched.p[k], sched.v[k], sched.a[k]
            last = k == len(sched.t) - 1
            for c, pub in enumerate(cell_pubs):
                pub.put(CellSetpoint(pid, k, t_exec, (p[c, 0], p[c, 1]), (v[c, 0], v[c, 1]),
                                     (a[c, 0], a[c, 1]), last).to_bytes())
            if elbow_pub is not None:
                angles = dict(zip(sched.links, sched.elbows[k].tolist(), strict=True))
                elbow_pub.put(ElbowSetpoints(pid, k, t_exec, angles, last).to_bytes())
            published += 1
            with self._lock:
                self._progress = (published, skipped)
            if self.settings.replan is not None:
                self._maybe_replan(k, mocap)
            k += 1
        return StreamResult(StreamOutcome.COMPLETED, pid, t_start0, published, skipped,
                            f"{self._replans.switches} replan(s) switched" if self._replans.attempts else "")

    # ---- replanning (runtime.replanning) ----------------------------------------------------
    def _on_corridor(self, sample: Any) -> None:
        try:
            update = CorridorUpdate.from_bytes(sample.payload.to_bytes())
        except BadInput as exc:
            log.warning("ignoring a corridor update: %s", one_line(str(exc)))
            return
        with self._lock:
            self._replans.corridor = update

    def _maybe_replan(self, k: int, mocap: Any) -> None:
        """After tick ``k`` of the running plan: start a replan when one is due."""
        rs, st = self.settings.replan, self._replans
        assert rs is not None and self._replanner is not None
        if st.in_flight is not None or st.switches >= rs.max_replans:
            return
        now = time.monotonic()
        if now - st.last_event < rs.min_interval_s:
            return
        with self._lock:
            corridor, st.corridor = st.corridor, None
        worst = self._worst_error(0.5)
        if corridor is not None:
            reason = "new corridor"
        elif worst is not None and worst > rs.error_m:
            reason = f"tracking error {worst:.3f} m > {rs.error_m:g} m"
        else:
            return
        sched, doc = self.schedule, self.document
        k_switch = k + math.ceil(rs.lead_s * sched.rate_hz)
        if k_switch >= len(sched.t) - 2:  # too near the end to be worth a switch
            if corridor is not None:  # a corridor heard now is not planned in: say so, once
                self._record(Attempt(reason, sched.plan_id, k_switch, now, done_future(), "failed",
                                     message="too near the plan's end for a switch"))
            return
        offset = None
        if corridor is None and rs.measured_offset and mocap is not None:
            k_now = max(0, k - round(self.lead * sched.rate_hz))
            fresh = {c: pose.p for c, (t, pose) in mocap.latest().items() if mocap.now() - t <= 0.3}
            try:
                offset = measured_offset(doc, k_now, fresh, rs.max_fit_residual_m)
            except BadInput as exc:
                self._record(Attempt(reason, sched.plan_id, k_switch, now, done_future(), "failed",
                                     message=f"no measured offset: {one_line(str(exc))}"))
                st.last_event = now
                return
        budget = rs.lead_s - 2 * self.lead - 0.05  # the verified plan must be back before its switch tick
        future = self._replanner.submit(doc, k_switch, offset,
                                        corridor.tables() if corridor is not None else None, max(budget, 0.1))
        attempt = Attempt(reason, sched.plan_id, k_switch, now, future)
        future.add_done_callback(lambda f: self._prepare(attempt))
        st.attempts.append(attempt)
        log.info("plan %s: replanning (%s), switch at tick %d", sched.plan_id, reason, k_switch)

    def _prepare(self, attempt: Attempt) -> None:
        """(the solver's callback thread) verify the replan and build its schedule, once."""
        try:
            body = attempt.future.result()
            doc = check_plan(PlanDocument.from_json(body, "replan"))
            attempt.prepared = (doc, build_schedule(doc))
            if self._plan_share is not None:
                self._plan_share.offer(doc.id, body)  # served before its switch arm goes out
            attempt.latency_s = time.monotonic() - attempt.submitted
        except Exception as exc:  # typed errors of the planner and the check, or the process died
            attempt.message = one_line(str(exc)) or type(exc).__name__
        attempt.ready.set()

    def _take_switch(self, k: int) -> tuple[PlanDocument, Schedule] | None:
        """At tick ``k`` of the running plan: the replan to switch to now, if one is ready."""
        a = self._replans.in_flight
        if a is None:
            return None
        now = time.monotonic()
        if not a.ready.is_set():
            if k >= a.k_switch:
                a.future.cancel()
                self._finish(a, "late", now, f"not ready by its switch tick {a.k_switch}")
            return None
        if a.prepared is None:
            self._finish(a, "failed", now, a.message)
            return None
        if k < a.k_switch:
            return None
        if k > a.k_switch:
            self._finish(a, "late", now, f"ready after its switch tick {a.k_switch}")
            return None
        doc, sched = a.prepared
        a.new_plan_id = doc.id
        self._finish(a, "switched", now, "")
        return doc, sched

    def _finish(self, a: Attempt, outcome: str, now: float, message: str) -> None:
        a.outcome, a.message = outcome, message or a.message
        self._replans.last_event = now
        self._record(a, append=False)

    def _record(self, a: Attempt, append: bool = True) -> None:
        if append:
            self._replans.attempts.append(a)
        log.info("replan of plan %s (%s): %s%s", a.plan_id, a.reason, a.outcome, f": {a.message}" if a.message else "")
        pub = getattr(self, "_replan_pub", None)
        if pub is not None:
            pub.put(msgspec.json.encode({"t": time.time(), **a.record()}))

    def _await_tick(self, mono_exec: float, abort_pub: Any, t_start: float, published: int,
                    skipped: int) -> StreamResult | None:
        """Sleep until ``lead`` before the tick's execution time (monotonic s), unless woken; the
        outcome when the stream was interrupted meanwhile, else None."""
        remaining = mono_exec - self.lead - time.monotonic()
        if remaining > 0:
            self._wake.wait(remaining)
        return self._interrupted(abort_pub, t_start, published, skipped)

    def _worst_error(self, max_age_s: float) -> float | None:
        """The largest tracking error (m) reported by an agent within ``max_age_s``, or None."""
        now = time.monotonic()
        with self._lock:
            fresh = [e for t, e in self._errors.values() if now - t <= max_age_s]
        return max(fresh) if fresh else None

    def _ticks_scaled(self, sched: Schedule, cell_pubs: list, elbow_pub: Any, abort_pub: Any, t_start: float,
                      mono_start: float) -> StreamResult:
        """Publish a tick every period at the plan time of a clock that slows down while a cell
        lags (``runtime.time_scaling.PlanClock``); seq counts ticks, ``last`` marks the tick
        that reaches the plan's end. At most duration / s_min / period + 1 ticks."""
        from runtime.time_scaling import PlanClock, sample_at

        scaling = self.settings.scaling
        assert scaling is not None
        clock = PlanClock(scaling, float(self.document.limits.a_max))
        dt = sched.period
        end = float(sched.t[-1])
        published = skipped = 0
        late_since: float | None = None
        pid = sched.plan_id
        j = 0
        while True:
            tj = j * dt
            outcome = self._await_tick(mono_start + tj, abort_pub, t_start, published, skipped)
            if outcome is not None:
                return outcome
            last = clock.tau >= end - 1e-9
            tau = min(clock.tau, end)
            p, v, a, k = sample_at(sched.t, sched.p, sched.v, sched.a, tau)
            if time.monotonic() > mono_start + tj:  # its t_exec has passed: never send late
                skipped += 1
                late_since = tj if late_since is None else late_since
                if tj - late_since >= self.settings.max_late_s:
                    return self._fell_behind(abort_pub, t_start, published, skipped, tj - late_since)
            else:
                late_since = None
                s, ds = clock.s, clock.ds
                vs, as_ = v * s, a * (s * s) + v * ds
                t_exec = t_start + tj
                for c, pub in enumerate(cell_pubs):
                    pub.put(CellSetpoint(pid, j, t_exec, (p[c, 0], p[c, 1]), (vs[c, 0], vs[c, 1]),
                                         (as_[c, 0], as_[c, 1]), last).to_bytes())
                if elbow_pub is not None:
                    k1 = min(k + 1, len(sched.t) - 1)
                    w = 0.0 if k1 == k else (tau - float(sched.t[k])) / float(sched.t[k1] - sched.t[k])
                    el = (1 - w) * sched.elbows[k] + w * sched.elbows[k1]
                    elbow_pub.put(ElbowSetpoints(pid, j, t_exec, dict(zip(sched.links, el.tolist(), strict=True)), last).to_bytes())
                published += 1
            with self._lock:
                self._progress = (published, skipped)
            if last:
                break
            clock.step(dt, self._worst_error(scaling.error_max_age_s), v, a)
            j += 1
        note = (f"time scaled: slowest clock rate {clock.s_lowest:.2f}, {tj:.2f} s for the plan's {end:.2f} s"
                if clock.s_lowest < 1.0 else "")
        return StreamResult(StreamOutcome.COMPLETED, pid, t_start, published, skipped, note)

    def _fell_behind(self, abort_pub: Any, t_start: float, published: int, skipped: int, late_s: float) -> StreamResult:
        why = (f"streamer fell behind: every tick for {late_s:.2f} s was late (the agents would hold without setpoints); "
               "is this machine overloaded?")
        self._publish_abort(abort_pub, why)
        return StreamResult(StreamOutcome.FELL_BEHIND, self.schedule.plan_id, t_start, published, skipped, why)

    def _interrupted(self, abort_pub: Any, t_start: float, published: int, skipped: int) -> StreamResult | None:
        with self._lock:
            reason, preempted, lost, operator = self._stop_reason, self._preempted_by, self._lost, self._operator_abort
        pid = self.schedule.plan_id
        if operator is not None:
            return StreamResult(StreamOutcome.OPERATOR_ABORT, pid, t_start, published, skipped,
                                f"aborted by an operator: {one_line(operator.reason) or 'no reason given'}")
        if lost is not None:
            self._publish_abort(abort_pub, lost)
            return StreamResult(StreamOutcome.AGENT_LOST, pid, t_start, published, skipped, lost)
        if preempted is not None:
            return StreamResult(StreamOutcome.PREEMPTED, pid, t_start, published, skipped,
                                f"preempted by plan {preempted.plan_id} (t_start {preempted.t_start:.3f})")
        if reason is not None:
            self._publish_abort(abort_pub, reason)
            return StreamResult(StreamOutcome.ABORTED, pid, t_start, published, skipped, reason)
        return None

    def _publish_abort(self, abort_pub: Any, reason: str) -> None:
        with self._lock:
            self._aborting = True
        abort_pub.put(Abort(reason).to_bytes())


def publish_abort(session: Any, reason: str, *, wait_s: float = 2.0) -> bool:
    """Publish ``Abort(reason)`` on ``keys.CONTROL_ABORT`` (blocking congestion control).

    A freshly opened session may not know the remote subscribers yet, so this first waits up
    to ``wait_s`` for a matching subscriber; returns whether there was one when it published."""
    import zenoh

    pub = session.declare_publisher(keys.CONTROL_ABORT, congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.REAL_TIME, express=True)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
    try:
        if pub.matching_status.matching:  # the status object itself is always truthy
            matched.set()
        matched.wait(wait_s)
        pub.put(Abort(reason).to_bytes())
        return matched.is_set()
    finally:
        listener.undeclare()
        pub.undeclare()


# ---------------------------------------------------------------------------------------------
# CLI.


def load_plan_arg(session: Any, arg: str) -> PlanDocument:
    """A plan from a file path, or by id (16 hex digits) from the service's archive."""
    from planner.plan_document import read_plan
    from runtime.client import fetch_plan

    path = Path(arg)
    if path.suffix == ".json" or path.exists():
        return read_plan(path)
    if PLAN_ID_RE.match(arg):
        return PlanDocument.of(fetch_plan(session, arg), f"plan {arg}")
    raise BadInput(f"plan: '{arg}' is neither a plan file nor a plan id (16 hex digits)")


def preflight_settings_from_args(args: Any) -> PreflightSettings:
    return PreflightSettings(start_tolerance_m=args.start_tolerance, wait_s=args.alive_timeout)


def run_check(args: Any) -> int:
    """``atugv check PLAN.json|PLAN_ID [--start-tolerance M] [--alive-timeout S]``: verify the
    plan and run the pre-flight on the live vehicle; arms nothing. Exit 0 ready, 2 bad plan or
    not ready (every cause named), 5 a required agent is not alive."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    pf = preflight_settings_from_args(args)
    with open_session(settings_from_args(args)) as session:
        doc = check_plan(load_plan_arg(session, args.plan))
        check_agents_alive(session, build_schedule(doc), args.alive_timeout)
        report = preflight(session, doc, pf)
    print(f"atugv check: plan {doc.id} ready: {report.summary()}", file=sys.stderr, flush=True)
    return 0


def run_until_signalled(streamer: Streamer, who: str) -> StreamResult:
    """``streamer.run()`` with SIGINT/SIGTERM turned into ``streamer.stop`` (an abort is
    published); the previous handlers are restored afterwards. Main thread only."""
    import signal

    previous = {}

    def handler(signum: int, frame: Any) -> None:
        streamer.stop(f"{who} interrupted ({signal.Signals(signum).name})")

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        return streamer.run()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def run_stream(args: Any) -> int:
    """``atugv stream PLAN.json|PLAN_ID [--start-in S] [--rate HZ] [--lead S]``.
    Exit 0 completed, 2 bad plan or pre-flight refused, 4 own link lost, 5 an agent missing or lost while
    streaming, 6 preempted, 7 an operator's abort, 8 fell behind (ticks late for max_late_s; aborted),
    130 aborted (Ctrl-C/SIGTERM)."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    settings = StreamSettings(start_in=args.start_in, rate_hz=args.rate, lead=args.lead,
                              alive_timeout=args.alive_timeout,
                              preflight=None if args.no_preflight else preflight_settings_from_args(args),
                              scaling=ScalingSettings() if getattr(args, "time_scaling", False) else None,
                              replan=replan_settings_from_args(args))
    zsettings = settings_from_args(args)
    with open_session(zsettings) as session:
        doc = load_plan_arg(session, args.plan)
        streamer = Streamer(session, doc, settings)
        print(f"atugv stream: plan {streamer.plan_id}, {len(streamer.schedule.t)} ticks at "
              f"{streamer.schedule.rate_hz:g} Hz, {len(streamer.schedule.cells)} cells, "
              f"{len(streamer.schedule.links)} elbows", file=sys.stderr, flush=True)
        result = run_until_signalled(streamer, "streamer")
    for r in result.replans:
        print(f"atugv stream: replan ({r['reason']}) at tick {r['k_switch']} of plan {r['replaces']}: {r['outcome']}"
              + (f" to plan {r['plan_id']}" if r["plan_id"] else "")
              + (f", ready after {r['latency_s']:.3f} s" if r["latency_s"] is not None else "")
              + (f" ({r['message']})" if r["message"] else ""), file=sys.stderr, flush=True)
    print(f"atugv stream: {result.outcome.value}: plan {result.plan_id}, {result.published} ticks published, "
          f"{result.skipped} skipped{': ' + result.message if result.message else ''}", file=sys.stderr, flush=True)
    return OUTCOME_EXIT_CODES[result.outcome]


def replan_settings_from_args(args: Any) -> ReplanSettings | None:
    if not getattr(args, "replan", False):
        return None
    return ReplanSettings(error_m=args.replan_error, lead_s=args.replan_lead, max_replans=args.replan_max,
                          measured_offset=not args.replan_from_plan)


OUTCOME_EXIT_CODES = {StreamOutcome.COMPLETED: 0, StreamOutcome.PREEMPTED: 6, StreamOutcome.ABORTED: 130,
                      StreamOutcome.AGENT_LOST: 5, StreamOutcome.LINK_LOST: 4, StreamOutcome.OPERATOR_ABORT: 7,
                      StreamOutcome.FELL_BEHIND: 8}


def run_abort(args: Any) -> int:
    """``atugv abort [--reason TEXT]``: publish one Abort; exit 5 if no subscriber of the abort
    key (agent, gateway) was seen within 2 s, so a script knows nobody may have heard it."""
    from runtime.zenoh_bridge import open_session, settings_from_args

    with open_session(settings_from_args(args)) as session:
        matched = publish_abort(session, args.reason)
    if not matched:
        print(f"atugv abort: published ({args.reason}), but no subscriber of {keys.CONTROL_ABORT} was seen within 2 s: "
              "is any agent or gateway running on this Zenoh network?", file=sys.stderr, flush=True)
        return 5
    print(f"atugv abort: published ({args.reason})", file=sys.stderr, flush=True)
    return 0


__all__ = [
    "AgentsMissing", "OUTCOME_EXIT_CODES", "Schedule", "StreamOutcome", "StreamResult", "StreamSettings", "Streamer", "build_schedule",
    "check_agents_alive", "check_plan", "load_plan_arg", "publish_abort", "required_tokens", "run_abort", "run_stream",
    "run_until_signalled",
]
