"""The streamer: arms the agents with a verified plan and publishes its setpoints on time.

``Streamer(session, plan, settings).run()`` (plan: a ``PlanDocument`` or its dict) (in-process:
tests, demo) and ``atugv stream`` (``runtime.streaming.cli``).

1. Refuses a plan that is not optimal, not its own hash or not passed by the independent
   verifier (``runtime.streaming.schedule.check_plan``, BadInput, exit 2); bounds the tick table.
2. Checks by Zenoh liveliness that every required party is alive (``AgentsMissing``, exit 5),
   then the pre-flight (``runtime.streaming.preflight``).
3. Publishes ``Arm(plan_id, t_start, armed_by=<its session id>, t=now)`` with ``t_start = now +
   start_in``, the common start of every agent, and repeats it until every party has confirmed
   it (``runtime.streaming.arm_confirm``); the first tick waits for that (a confirmation after
   the start moves the start later: nothing has been published yet). Unconfirmed after
   ``arm_confirm_s``: an acknowledged abort (NOT_ARMED), naming who. A replan's switch ``Arm`` is
   confirmed the same way while the ticks go on.
4. One tick loop: each tick publishes every powered cell's ``CellSetpoint`` and the elbows'
   ``ElbowSetpoints`` at the plan time of its clock, ``lead`` seconds before ``t_exec``, paced on
   the monotonic clock; a tick whose ``t_exec`` has passed is skipped (never sent late), but
   for the last (the plan's final rest, which no later tick brings). The
   clock is the plan's own (tick k = sample k), or slowed while a cell lags (``--time-scaling``,
   ``runtime.streaming.time_scaling``), or braking to rest (``runtime.streaming.braking``).
5. It stops for ``stop(reason)`` (ABORTED), another streamer's ``Arm`` (PREEMPTED, no abort), an
   operator's ``Abort`` (OPERATOR_ABORT, none of its own), a party lost or stopped
   (AGENT_LOST), its ticks falling behind (FELL_BEHIND), its own link failing (LINK_LOST). Its
   own aborts are acknowledged (``runtime.abort.send_abort``): the result says who confirmed.
6. The world as last heard: every corridor update is checked against the running plan
   (``runtime.streaming.world``, off the tick thread). A plan that still fits goes on; one that leaves
   the new corridor is replaced by a verified replan before it would (``--replan``), or brought
   to rest on its path before that point and aborted (CORRIDOR_STOP); never ``completed`` on a
   plan that leaves the corridor as last heard.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import msgspec
import numpy as np

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput, one_line
from runtime import keys
from runtime.abort import AbortReport, new_abort, send_abort
from runtime.streaming.arm_confirm import ArmConfirmation, ArmStatus
from runtime.streaming.braking import latest_brake_tick, stop_point
from runtime.streaming.clock import BrakingTiming, PlanTiming, ScaledTiming
from runtime.streaming.outcome import StreamOutcome, StreamResult, StreamSettings
from runtime.streaming.preflight import preflight
from runtime.streaming.replan_archive import ReplanArchive
from runtime.streaming.replanning import Attempt, Replanner, ReplanState, done_future, measured_offset, verified_replan
from runtime.streaming.schedule import Schedule, build_schedule, check_agents_alive, check_plan, required_tokens
from runtime.streaming.time_scaling import sample_at
from runtime.streaming.watch import StreamWatch
from runtime.streaming.world_guard import Verdict, WorldGuard
from runtime.wire import Arm, CellSetpoint, ElbowSetpoints

log = logging.getLogger("atugv.stream")


@dataclass
class _Run:
    """The publishers and counters of one stream."""

    cell_pubs: list[Any]
    elbow_pub: Any
    arm_pub: Any
    abort_pub: Any
    t_start0: float  # UNIX s of the first plan's start
    t_start: float  # UNIX s of the current plan's start (moves at a replan switch)
    mono_start: float  # its monotonic s
    published: int = 0
    skipped: int = 0
    late_since: float | None = None
    brake_by: int | None = None  # tick of the current plan by which braking must begin (a corridor exit)
    stop_reason: str = ""  # why it brakes
    exit_corridor: list | None = None  # the update's regions a replan before braking is tried in (again while time is left)
    confirming: ArmConfirmation | None = None  # a switch Arm not yet confirmed by every party
    notes: list[str] = field(default_factory=list)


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
        self.watch = StreamWatch(required_tokens(self.schedule), self.schedule.cells, self.schedule.needs_gateway)
        self._a_max = float(doc.limits.a_max)
        self._replans = ReplanState()
        self._replanner: Replanner | None = None
        self._guard: WorldGuard | None = None
        self._replan_pub: Any = None
        self._session_id = ""
        self._plan_share: Any = None  # runtime.streaming.plan_share.PlanShare while streaming: observers fetch the armed plans
        self._replan_archive: ReplanArchive | None = None  # the switched-in replans, to the service's archive

    @property
    def plan_id(self) -> str:
        return self.schedule.plan_id

    def stop(self, reason: str = "streamer stopped") -> None:
        """Ask ``run`` to publish ``Abort(reason)`` and return (thread-safe, idempotent)."""
        self.watch.stop(reason)

    def run(self, stop_event: Any = None) -> StreamResult:
        """Check the agents, arm, stream. ``stop_event`` (optional) set = ``stop()``."""
        import threading

        check_agents_alive(self.session, self.schedule, self.settings.alive_timeout)
        if self.settings.replan is not None and self._replanner is None:
            self._replanner = Replanner(self.settings.replan.nice)
            self._replanner.prime(self.document)
        if self.settings.preflight is not None:
            report = preflight(self.session, self.document, self.settings.preflight)
            log.info("plan %s: pre-flight passed: %s", self.plan_id, report.summary())
            self.watch.earlier_aborts(report.aborts_in_force)
        watcher, done = None, threading.Event()
        if stop_event is not None:
            watcher = threading.Thread(target=self._watch_stop, args=(stop_event, done), daemon=True, name="atugv-stream-stop")
            watcher.start()
        log.info("plan %s: arming (%d ticks at %g Hz)", self.plan_id, len(self.schedule.t), self.schedule.rate_hz)
        self._guard = WorldGuard(self.watch, self.document)
        if self.settings.replan is not None:
            self._replan_archive = ReplanArchive(self.session)
        try:
            result = self._stream()
            self._archived_replans()
            result = replace(result, replans=tuple(a.record() for a in self._replans.attempts),
                             corridors=self._guard.records())
            log.info("plan %s: %s, %d ticks published, %d skipped%s", result.plan_id, result.outcome.value, result.published,
                     result.skipped, f": {result.message}" if result.message else "")
            return result
        finally:
            self._guard.close()
            if self._replan_archive is not None:
                self._replan_archive.close(0.0)
                self._replan_archive = None
            if self._replanner is not None:
                self._replanner.close()
                self._replanner = None
            done.set()
            if watcher is not None:
                watcher.join()

    def _watch_stop(self, stop_event: Any, done: Any) -> None:
        while not done.is_set():
            if stop_event.wait(0.05):
                self.stop("stop requested")
                return

    def _stream(self) -> StreamResult:
        import zenoh

        s, sched, w = self.session, self.schedule, self.watch
        cc_block = zenoh.CongestionControl.BLOCK
        entities: list[Any] = []
        try:
            control = dict(congestion_control=cc_block, priority=zenoh.Priority.REAL_TIME, express=True)
            arm_pub = s.declare_publisher(keys.CONTROL_ARM, **control)
            abort_pub = s.declare_publisher(keys.CONTROL_ABORT, **control)
            # setpoints block rather than drop under congestion: a tick is then late as a whole
            # and skipped below (never sent late), instead of losing random cells of a tick
            qos = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=cc_block)
            cell_pubs = [s.declare_publisher(keys.cell_setpoint_key(c), **qos) for c in sched.cells]
            elbow_pub = s.declare_publisher(keys.ELBOW_SETPOINTS, **qos) if sched.links else None
            entities += [arm_pub, abort_pub, *cell_pubs] + ([elbow_pub] if elbow_pub else [])
            entities.append(s.declare_subscriber(keys.CONTROL_ARM, w.on_arm))
            entities.append(s.declare_subscriber(keys.CONTROL_ABORT, w.on_abort))
            entities.append(s.liveliness().declare_subscriber(keys.ALIVE_PREFIX + "/**", w.on_alive))
            entities.append(s.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", w.on_agent_state))
            entities.append(s.declare_subscriber(keys.GATEWAY_STATUS, w.on_gateway_status))
            entities.append(s.declare_subscriber(keys.PLAN_CORRIDOR, w.on_corridor))
            entities.append(s.liveliness().declare_token(keys.ALIVE_STREAMER))
            mocap = None
            if self.settings.replan is not None:
                self._replan_pub = s.declare_publisher(keys.REPLAN_EVENTS)
                entities.append(self._replan_pub)
                if self.settings.replan.measured_offset:
                    from runtime.vehicle.measured_state import MocapCache

                    mocap = MocapCache(s)
                    entities.append(mocap)
            from runtime.streaming.plan_share import PlanShare

            self._plan_share = PlanShare(s, self.document)  # served before the arm: an observer that hears it can ask
            entities.append(self._plan_share)
            self._session_id = str(s.zid())
            t_start = time.time() + self.settings.start_in
            run = _Run(cell_pubs, elbow_pub, arm_pub, abort_pub, t_start, t_start, time.monotonic() + self.settings.start_in)
            arm = Arm(sched.plan_id, t_start, armed_by=self._session_id, t=time.time())
            w.armed(arm, first=True)
            try:
                stopped = self._await_arm(run, ArmConfirmation.send(arm, arm_pub, w, self.settings.arm_confirm_s))
                return stopped if stopped is not None else self._ticks(run, mocap)
            except zenoh.ZError as exc:
                why = f"link lost ({exc}): the agents stop on their deadman"
                return self._result(StreamOutcome.LINK_LOST, run, why, abort=self._abort(run, why, link_lost=True))
        finally:
            for ent in reversed(entities):
                try:
                    ent.undeclare() if hasattr(ent, "undeclare") else ent.close()
                except Exception:
                    pass

    def _result(self, outcome: StreamOutcome, run: _Run, message: str = "", abort: AbortReport | None = None) -> StreamResult:
        if abort is not None:
            message = f"{message}; abort {abort.summary()}" if message else f"abort {abort.summary()}"
        return StreamResult(outcome, self.schedule.plan_id, run.t_start0, run.published, run.skipped, message, abort=abort)

    def _abort(self, run: _Run, reason: str, link_lost: bool = False) -> AbortReport | None:
        """Our own abort, acknowledged by every party (``runtime.abort``); None if the link is gone."""
        abort = new_abort(reason)
        self.watch.sending_abort(abort.abort_id)
        try:
            return send_abort(self.session, abort, timeout_s=self.settings.abort_confirm_s, expect=self.watch.required,
                              publisher=run.abort_pub)
        except Exception as exc:  # the session failed under it: nothing more can be sent
            log.warning("plan %s: abort (%s) not sent: %s", self.plan_id, reason, one_line(str(exc)))
            if not link_lost:
                raise
            return None

    def _await_arm(self, run: _Run, confirming: ArmConfirmation) -> StreamResult | None:
        """Before the first tick: wait until every party confirmed the Arm (repeated meanwhile);
        a confirmation after the first tick's publication time moves the start later. The outcome
        when the stream stopped instead (not armed in time, interrupted), else None."""
        while (status := confirming.poll()) is ArmStatus.WAITING:
            stopped = self._interrupted(run)
            if stopped is not None:
                return stopped
            self.watch.all_confirmed.wait(0.02)
        if status is ArmStatus.TIMED_OUT:
            return self._not_armed(run, confirming)
        late = time.monotonic() + 0.01 - (run.mono_start - self.lead)
        if late > 0:  # nothing is published yet: the common start moves, the agents take setpoints by t_exec
            run.mono_start += late
            run.t_start += late
            run.t_start0 += late
            run.notes.append(f"start moved {late:.2f} s later: the last party confirmed the arm after "
                             f"{confirming.elapsed_s():.2f} s")
        log.info("plan %s: armed: every party confirmed within %.3f s (%d send%s)", self.plan_id, confirming.elapsed_s(),
                 confirming.sends, "" if confirming.sends == 1 else "s")
        return self._interrupted(run)

    def _not_armed(self, run: _Run, confirming: ArmConfirmation) -> StreamResult:
        why = confirming.why_not()
        log.error("plan %s: %s", self.plan_id, why)
        return self._result(StreamOutcome.NOT_ARMED, run, why, abort=self._abort(run, why))

    # ---- the tick loop ----------------------------------------------------------------------
    def _ticks(self, run: _Run, mocap: Any) -> StreamResult:
        """Publish every tick on time (or stop when interrupted); switch to a verified replan at
        its switch tick, brake to rest before a corridor exit."""
        sched = self.schedule
        clock: Any = (ScaledTiming(sched, self.settings.scaling, self._a_max) if self.settings.scaling is not None
                      else PlanTiming(sched))
        j = 0
        dt = sched.period
        while True:
            tick_t = clock.tick_time(j)
            outcome = self._await_tick(run, run.mono_start + tick_t)
            if outcome is not None:
                return outcome
            if run.confirming is not None:  # a switch Arm: confirmed while the ticks go on
                status = run.confirming.poll()
                if status is ArmStatus.TIMED_OUT:
                    return self._not_armed(run, run.confirming)
                if status is ArmStatus.CONFIRMED:
                    run.confirming = None
            if clock.nominal and self.settings.replan is not None:
                switched = self._take_switch(j, run)
                if switched is not None:
                    sched, clock, j, tick_t = switched, PlanTiming(switched), 0, 0.0
                elif run.exit_corridor is not None and self._replans.in_flight is None:
                    self._try_corridor_replan(j, run)  # the last try failed or was late: again while time is left
            verdict = self._guard.poll(self.document, self._sample_executing(clock.tau)) if self._guard is not None else None
            if verdict is not None:
                stop = self._on_verdict(verdict, clock, j, run)
                if stop is not None:
                    return stop
            if run.brake_by is not None and j >= run.brake_by and not isinstance(clock, BrakingTiming):
                log.warning("plan %s: braking to rest at tick %d: %s", sched.plan_id, j, run.stop_reason)
                clock = BrakingTiming(sched, clock.tau, clock.s, self._a_max)
                run.exit_corridor = None
                if self._replans.in_flight is not None:  # too late for it now
                    self._replans.in_flight.future.cancel()
                    self._finish(self._replans.in_flight, "late", time.monotonic(), "the vehicle had to start braking")
            p, v, a, k = sample_at(sched.t, sched.p, sched.v, sched.a, clock.tau)
            last = clock.at_end()
            # its t_exec has passed: never sent late, but for the last tick (the rest the plan ends
            # at: no later tick brings it, and without it the agents and the gateway time out)
            if time.monotonic() > run.mono_start + tick_t and not last:
                run.skipped += 1
                run.late_since = tick_t if run.late_since is None else run.late_since
                if tick_t - run.late_since >= self.settings.max_late_s:
                    return self._fell_behind(run, tick_t - run.late_since)
            else:
                run.late_since = None
                self._publish(run, sched, j, run.t_start + tick_t, clock, p, v, a, k, last)
                run.published += 1
            if last:
                break
            if clock.nominal and self.settings.replan is not None:
                self._maybe_replan(j, mocap, run)
            error = self.watch.worst_error(self.settings.scaling.error_max_age_s) if self.settings.scaling else None
            clock.advance(dt, error, v, a)
            j += 1
        if isinstance(clock, BrakingTiming):
            why = "; ".join([f"stopped at rest at t = {clock.tau:.2f} s of plan {sched.plan_id}: {run.stop_reason}", *run.notes])
            return self._result(StreamOutcome.CORRIDOR_STOP, run, why, abort=self._abort(run, why))
        notes = list(run.notes)
        if isinstance(clock, ScaledTiming) and clock.clock.s_lowest < 1.0:
            notes.append(f"time scaled: slowest clock rate {clock.clock.s_lowest:.2f}, {tick_t:.2f} s for the plan's "
                         f"{float(sched.t[-1]):.2f} s")
        if self._replans.attempts:
            notes.append(f"{self._replans.switches} replan(s) switched")  # their archiving: StreamResult.replans
        return self._result(StreamOutcome.COMPLETED, run, "; ".join(notes))

    def _publish(self, run: _Run, sched: Schedule, j: int, t_exec: float, clock: Any, p: np.ndarray, v: np.ndarray,
                 a: np.ndarray, k: int, last: bool) -> None:
        """Tick ``j``: every cell's setpoint at the clock's plan time (velocities and accelerations
        through its rate), the elbows interpolated there; at a stop's end the rest itself."""
        pid = sched.plan_id
        s, ds = clock.s, clock.ds
        if isinstance(clock, BrakingTiming) and last:
            vs, as_ = np.zeros_like(v), np.zeros_like(a)
        else:
            vs, as_ = v * s, a * (s * s) + v * ds
        for c, pub in enumerate(run.cell_pubs):
            pub.put(CellSetpoint(pid, j, t_exec, (p[c, 0], p[c, 1]), (vs[c, 0], vs[c, 1]), (as_[c, 0], as_[c, 1]),
                                 last).to_bytes())
        if run.elbow_pub is not None:
            k1 = min(k + 1, len(sched.t) - 1)
            w = 0.0 if k1 == k else (clock.tau - float(sched.t[k])) / float(sched.t[k1] - sched.t[k])
            el = (1 - w) * sched.elbows[k] + w * sched.elbows[k1]
            run.elbow_pub.put(ElbowSetpoints(pid, j, t_exec, dict(zip(sched.links, el.tolist(), strict=True)), last).to_bytes())

    def _sample_executing(self, tau: float) -> int:
        """The sample being executed while the tick at plan time ``tau`` (s) is published (``lead``
        earlier; at most that far behind when the clock is slowed)."""
        k = int(np.searchsorted(self.schedule.t, tau, side="right")) - 1
        return max(0, k - math.ceil(self.lead * self.schedule.rate_hz))

    def _await_tick(self, run: _Run, mono_exec: float) -> StreamResult | None:
        """Sleep until ``lead`` before the tick's execution time (monotonic s), unless woken; the
        outcome when the stream was interrupted meanwhile, else None."""
        remaining = mono_exec - self.lead - time.monotonic()
        if remaining > 0:
            self.watch.wake.wait(remaining)
            self.watch.wake.clear()
        return self._interrupted(run)

    def _fell_behind(self, run: _Run, late_s: float) -> StreamResult:
        why = (f"streamer fell behind: every tick for {late_s:.2f} s was late (the agents would hold without setpoints); "
               "is this machine overloaded?")
        return self._result(StreamOutcome.FELL_BEHIND, run, why, abort=self._abort(run, why))

    def _interrupted(self, run: _Run) -> StreamResult | None:
        r = self.watch.reasons()
        if r.operator_abort is not None:
            return self._result(StreamOutcome.OPERATOR_ABORT, run,
                                f"aborted by an operator: {one_line(r.operator_abort.reason) or 'no reason given'}")
        if r.lost is not None:
            return self._result(StreamOutcome.AGENT_LOST, run, r.lost, abort=self._abort(run, r.lost))
        if r.preempted_by is not None:
            return self._result(StreamOutcome.PREEMPTED, run, f"preempted by plan {r.preempted_by.plan_id} ({r.preempted_by.how})")
        if r.stop is not None:
            return self._result(StreamOutcome.ABORTED, run, r.stop, abort=self._abort(run, r.stop))
        return None

    # ---- the world as last heard (runtime.streaming.world_guard) --------------------------------------
    def _on_verdict(self, verdict: Verdict, clock: Any, j: int, run: _Run) -> StreamResult | None:
        """A corridor update checked against the running plan: go on, plan to switch, brake, or
        (no stop within the limits before the exit) abort at once."""
        fit = verdict.fit
        if fit is None or fit.fits:
            return None
        sched = self.schedule
        why = f"plan {sched.plan_id} leaves the corridor update heard {verdict.age_s:.2f} s ago at t = {fit.t_exit:.2f} s (cell {fit.cell})"
        if clock.nominal:
            brake_by = latest_brake_tick(sched, j, fit.t_safe, self._a_max)
        else:
            brake_by = j if (fit.t_safe is not None and stop_point(sched, clock.tau, clock.s, sched.period, self._a_max)
                             <= fit.t_safe) else None
        if brake_by is None:
            why += ": no stop within the limits ends before it; aborted at once"
            log.error("plan %s: %s", sched.plan_id, why)
            return self._result(StreamOutcome.CORRIDOR_STOP, run, why, abort=self._abort(run, why))
        run.brake_by, run.stop_reason = brake_by, why
        if not (self.settings.replan is not None and clock.nominal and self._replan_for_corridor(verdict, j, brake_by, run)):
            run.brake_by = j  # nothing will replace the plan: stop now
        log.warning("plan %s: %s; %s", sched.plan_id, why,
                    f"braking from tick {run.brake_by} unless a replan switches first" if run.brake_by > j else "braking now")
        return None

    def _replan_for_corridor(self, verdict: Verdict, j: int, brake_by: int, run: _Run) -> bool:
        """Start a replan in the update that switches before ``brake_by``; whether one started."""
        rs, st = self.settings.replan, self._replans
        assert rs is not None and self._replanner is not None
        if verdict.beyond is not None and not rs.allow_wider:
            run.notes.append(f"corridor update refused for replanning: {verdict.beyond}")
            log.warning("plan %s: corridor update refused for replanning: %s (atugv stream --replan-allow-wider to accept it)",
                        self.plan_id, verdict.beyond)
            return False
        if st.in_flight is not None:
            st.in_flight.future.cancel()
            self._finish(st.in_flight, "failed", time.monotonic(), "superseded by a corridor update")
        run.exit_corridor = verdict.update.tables()
        return self._try_corridor_replan(j, run)

    def _try_corridor_replan(self, j: int, run: _Run) -> bool:
        """Submit a replan in ``run.exit_corridor`` switching as early as the solve allows (the
        vehicle is then farthest from the exit; ``--replan-lead`` is for tracking-error replans)
        and no later than ``run.brake_by``; when that leaves less time than a replan takes here,
        give up (the vehicle brakes at ``brake_by``). Whether one was submitted."""
        assert self._replanner is not None and run.brake_by is not None and run.exit_corridor is not None
        lead_ticks = math.ceil(self._replan_lead_s(auto_only=True) * self.schedule.rate_hz)
        k_switch = min(j + lead_ticks, run.brake_by)
        budget = (k_switch - j) * self.schedule.period - 2 * self.lead - 0.05
        if budget < self._replanner.expected_s():
            self._record(Attempt("new corridor", self.plan_id, k_switch, time.monotonic(), done_future(), "failed",
                                 message=f"{budget:.2f} s before braking must begin, a replan takes "
                                         f"{self._replanner.expected_s():.2f} s here"))
            run.exit_corridor = None
            return False
        self._submit("new corridor", j, k_switch, None, run.exit_corridor, budget)
        return True

    def _replan_lead_s(self, auto_only: bool = False) -> float:
        """How far ahead (s) a replan switches: ``lead_factor`` x what a replan takes here plus
        the transfer, at least 0.5 s, and at least ``--replan-lead`` unless ``auto_only``."""
        rs = self.settings.replan
        assert rs is not None and self._replanner is not None
        auto = max(0.5, rs.lead_factor * self._replanner.expected_s() + 2 * self.lead + 0.1)
        return auto if auto_only or rs.lead_s is None else max(rs.lead_s, auto)

    # ---- replanning (runtime.streaming.replanning) ----------------------------------------------------
    def _maybe_replan(self, k: int, mocap: Any, run: _Run) -> None:
        """After tick ``k`` of the running plan: start a tracking-error replan when one is due."""
        rs, st = self.settings.replan, self._replans
        assert rs is not None and self._replanner is not None
        now = time.monotonic()
        if st.in_flight is not None or st.switches >= rs.max_replans or now - st.last_event < rs.min_interval_s:
            return
        if run.brake_by is not None:
            return  # a corridor exit is being handled
        worst = self.watch.worst_error(0.5)
        if worst is None or worst <= rs.error_m:
            return
        reason = f"tracking error {worst:.3f} m > {rs.error_m:g} m"
        sched, doc = self.schedule, self.document
        lead_s = self._replan_lead_s()
        k_switch = k + math.ceil(lead_s * sched.rate_hz)
        if k_switch >= len(sched.t) - 2:  # too near the end to be worth a switch
            return
        offset = None
        if rs.measured_offset and mocap is not None:
            k_now = max(0, k - round(self.lead * sched.rate_hz))
            fresh = {c: pose.p for c, (t, pose) in mocap.latest().items() if mocap.now() - t <= 0.3}
            try:
                offset = measured_offset(doc, k_now, fresh, rs.max_fit_residual_m)
            except BadInput as exc:
                self._record(Attempt(reason, sched.plan_id, k_switch, now, done_future(), "failed",
                                     message=f"no measured offset: {one_line(str(exc))}"))
                st.last_event = now
                return
        heard = self.watch.corridor()
        corridor = heard.update.tables() if heard is not None and self._guard is not None and self._guard.accepted(heard, rs.allow_wider) else None
        self._submit(reason, k, k_switch, offset, corridor, lead_s - 2 * self.lead - 0.05)

    def _submit(self, reason: str, k: int, k_switch: int, offset: Any, corridor: list | None, budget: float) -> None:
        assert self._replanner is not None
        sched = self.schedule
        future = self._replanner.submit(self.document, k_switch, offset, corridor, max(budget, 0.1))
        attempt = Attempt(reason, sched.plan_id, k_switch, time.monotonic(), future)
        future.add_done_callback(lambda f: self._prepare(attempt))
        self._replans.attempts.append(attempt)
        log.info("plan %s: replanning (%s), switch at tick %d", sched.plan_id, reason, k_switch)

    def _prepare(self, attempt: Attempt) -> None:
        """(the solver's callback thread) verify the replan, check it against the world as last
        heard, and build its schedule, once."""
        try:
            doc, body = verified_replan(attempt.future.result())
            misfit = self._guard.misfit(doc) if self._guard is not None else None
            if misfit is not None:
                raise BadInput(f"replan {doc.id} does not fit the corridor as last heard: {misfit}")
            attempt.prepared, attempt.body = (doc, build_schedule(doc)), body
            attempt.world_version = self._guard.version() if self._guard is not None else 0
            if self._plan_share is not None:
                self._plan_share.offer(doc.id, body)  # served before its switch arm goes out
            attempt.latency_s = time.monotonic() - attempt.submitted
        except Exception as exc:  # typed errors of the planner and the check, or the process died
            attempt.message = one_line(str(exc)) or type(exc).__name__
        if self._replanner is not None:  # a failure's time too: one that ran out of time says a replan takes longer here
            self._replanner.observe(time.monotonic() - attempt.submitted)
        attempt.ready.set()

    def _take_switch(self, k: int, run: _Run) -> Schedule | None:
        """At tick ``k`` of the running plan: switch to the replan due now, if one is ready (the
        new schedule), publishing its ``Arm`` with ``replaces``."""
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
        if self._guard is not None and a.world_version != self._guard.version():
            misfit = self._guard.misfit(doc)  # a corridor heard after it was checked
            if misfit is not None:
                self._finish(a, "failed", now, f"does not fit the corridor as last heard: {misfit}")
                return None
        a.new_plan_id = doc.id
        old = self.schedule.plan_id
        tk = float(self.schedule.t[k])
        run.t_start, run.mono_start = run.t_start + tk, run.mono_start + tk
        arm = Arm(sched.plan_id, run.t_start, replaces=old, armed_by=self._session_id, t=time.time())
        self.watch.armed(arm, first=False)  # before it goes out: hearing our own switch is not a preemption
        self.document, self.schedule = doc, sched
        run.confirming = ArmConfirmation.send(arm, run.arm_pub, self.watch, self.settings.arm_confirm_s)
        run.brake_by = run.exit_corridor = None
        self._finish(a, "switched", now, "")
        if self._replan_archive is not None and a.body is not None:
            self._replan_archive.offer(doc.id, a.body)
        log.info("plan %s: switched to plan %s at tick %d", old, sched.plan_id, k)
        return sched

    def _archived_replans(self) -> None:
        """Wait (bounded) for the archive's answers on the switched-in replans; into their records."""
        if self._replan_archive is None:
            return
        archived = self._replan_archive.close()
        self._replan_archive = None
        for a in self._replans.attempts:
            if a.outcome == "switched" and a.new_plan_id is not None:
                a.archived = archived.get(a.new_plan_id, "not archived: no answer from the planner service in time")

    def _finish(self, a: Attempt, outcome: str, now: float, message: str) -> None:
        a.outcome, a.message = outcome, message or a.message
        self._replans.last_event = now
        self._record(a, append=False)

    def _record(self, a: Attempt, append: bool = True) -> None:
        if append:
            self._replans.attempts.append(a)
        log.info("replan of plan %s (%s): %s%s", a.plan_id, a.reason, a.outcome, f": {a.message}" if a.message else "")
        if self._replan_pub is not None:
            self._replan_pub.put(msgspec.json.encode({"t": time.time(), **a.record()}))


__all__ = ["StreamOutcome", "StreamResult", "StreamSettings", "Streamer"]
