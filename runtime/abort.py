"""Acknowledged, latched aborts: a stop is done when every party has confirmed it.

``send_abort`` publishes ``Abort(reason, abort_id, t)`` on ``keys.CONTROL_ABORT`` and repeats it
every ``resend_s`` until every live party has confirmed it or ``timeout_s`` has passed. The
parties are the robot agents (liveliness token ``keys.alive_agent_key(c)``, or a state heard
from them) and the servo gateway (``keys.ALIVE_GATEWAY``); a party confirms by echoing the
abort's id in its state (``AgentState.abort_id`` in mode ``aborted``, ``GatewayStatus.abort_id``),
which it publishes at once for every abort it receives. The repeats are what make a fresh
session reliable: it learns the routes to the other processes one by one, and a single put
reached only those already known (measured: 2 of 12 aborts missed an agent on an idle
machine). The result is an ``AbortReport`` naming who confirmed, who did not, and when.

Latched: a party keeps the abort in force until the next ``Arm`` and answers
``keys.abort_latch_key(who)`` with it (``LatchKeeper``). When it starts, and whenever a new
Zenoh transport opens (a restart, a link that comes back), it asks every other party and obeys
an abort in force that was issued after the last ``Arm`` it took (a repeat does not count), so a party that joins
late learns the abort and nothing moves until a new arm. Units: s, UNIX s.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from planner.errors import BadInput, one_line
from runtime import keys
from runtime.arming import ArmDecision, PlanFollowing
from runtime.wire import Abort, AbortLatch, AgentState, Arm, GatewayStatus, Mode, WireError

log = logging.getLogger("atugv.abort")

DEFAULT_CONFIRM_TIMEOUT_S = 1.0  # `atugv abort --confirm-timeout`, the streamer's own aborts
RESEND_S = 0.05  # the abort is published again this often until every party has confirmed it
SETTLE_S = 0.1  # a party discovered this recently may have company on the way: wait that long


def party_name(token_key: str) -> str | None:
    """Who a liveliness token belongs to, when that party must confirm an abort (agents and the
    gateway; the planner and streamers do not drive anything)."""
    prefix = keys.ALIVE_PREFIX + "/agent/"
    if token_key.startswith(prefix) and token_key[len(prefix):].isdigit():
        return f"agent of cell {int(token_key[len(prefix):])}"
    if token_key == keys.ALIVE_GATEWAY:
        return "servo gateway"
    return None


class AbortStatus(str, Enum):
    CONFIRMED = "confirmed"  # every live party (and every expected one) echoed the abort's id
    UNCONFIRMED = "unconfirmed"  # some live or expected party did not, within the timeout
    NOBODY = "nobody"  # no agent or gateway was alive or heard from


@dataclass(frozen=True)
class AbortReport:
    """What came of an abort: who confirmed it (name -> seconds after the first send), who did
    not (name -> why), how long it took and how often it was sent."""

    abort: Abort
    status: AbortStatus
    confirmed: dict[str, float]
    missing: dict[str, str]
    elapsed_s: float
    sends: int

    @property
    def last_confirmation_s(self) -> float | None:
        return max(self.confirmed.values()) if self.confirmed else None

    def summary(self) -> str:
        if self.status is AbortStatus.NOBODY:
            return f"no agent or gateway alive to confirm it within {self.elapsed_s:.2f} s"
        done = f"confirmed by {len(self.confirmed)} of {len(self.confirmed) + len(self.missing)}"
        if self.confirmed:
            done += f" (last after {self.last_confirmation_s:.3f} s)"
        if self.missing:
            done += "; not confirmed by " + ", ".join(f"{who} ({why})" for who, why in sorted(self.missing.items()))
        return done


@dataclass
class _Tally:
    """What ``send_abort`` has heard so far (under its lock)."""

    alive: dict[str, str] = field(default_factory=dict)  # token key -> party name
    gone: set[str] = field(default_factory=set)  # token keys whose token was deleted
    confirmed: dict[str, float] = field(default_factory=dict)  # token key -> s after the first send
    last_new: float = -math.inf  # monotonic s of the latest party discovered


def new_abort(reason: str, abort_id: str | None = None) -> Abort:
    """An ``Abort`` with a fresh id, stamped now; the reason cut to what the message allows."""
    return Abort(one_line(reason)[:1000], abort_id or secrets.token_hex(8), time.time())


def send_abort(session: Any, reason: str | Abort, *, timeout_s: float = DEFAULT_CONFIRM_TIMEOUT_S,
               expect: Mapping[str, str] | None = None, publisher: Any = None, resend_s: float = RESEND_S,
               settle_s: float = SETTLE_S) -> AbortReport:
    """Publish an abort until every live party confirmed it or ``timeout_s`` (s) passed.

    ``expect`` (token key -> name): parties that must confirm even if their token is not seen
    (a streamer's required agents); one whose token is gone is reported as not alive without
    waiting for it. ``publisher``: an abort publisher to reuse (else one is declared)."""
    import zenoh

    if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
        raise BadInput(f"--confirm-timeout: must be a finite number > 0 s, got {timeout_s!r}")
    abort = reason if isinstance(reason, Abort) else new_abort(reason)
    tally, lock, wake = _Tally(), threading.Lock(), threading.Event()
    t0 = time.monotonic()

    def discovered(key: str, name: str) -> None:
        if key not in tally.alive:
            tally.alive[key] = name
            tally.last_new = time.monotonic()
        tally.gone.discard(key)

    def on_token(sample: Any) -> None:
        key = str(sample.key_expr)
        name = party_name(key)
        if name is None:
            return
        with lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                tally.alive.pop(key, None)
                tally.gone.add(key)
            else:
                discovered(key, name)
        wake.set()

    def confirm(key: str, name: str, echoed: bool) -> None:
        with lock:
            discovered(key, name)
            if echoed and key not in tally.confirmed:
                tally.confirmed[key] = time.monotonic() - t0
        wake.set()

    def on_agent_state(sample: Any) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        key = keys.alive_agent_key(st.cell)
        confirm(key, f"agent of cell {st.cell}", st.mode is Mode.ABORTED and st.abort_id == abort.abort_id)

    def on_gateway(sample: Any) -> None:
        try:
            st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        confirm(keys.ALIVE_GATEWAY, "servo gateway", st.abort_id == abort.abort_id)

    entities = [
        session.liveliness().declare_subscriber(keys.ALIVE_PREFIX + "/**", on_token, history=True),
        session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", on_agent_state),
        session.declare_subscriber(keys.GATEWAY_STATUS, on_gateway),
    ]
    pub = publisher
    if pub is None:
        pub = session.declare_publisher(keys.CONTROL_ABORT, congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        entities.append(pub)
    expect = dict(expect or {})
    sends = 0
    try:
        payload = abort.to_bytes()
        deadline, next_put = t0 + timeout_s, t0
        while True:
            now = time.monotonic()
            if now >= next_put:
                pub.put(payload)
                sends += 1
                next_put = now + resend_s
            with lock:
                waiting = [k for k in tally.alive if k not in tally.confirmed]
                waiting += [k for k in expect if k not in tally.alive and k not in tally.gone and k not in tally.confirmed]
                settled = now - t0 >= settle_s and now - tally.last_new >= settle_s
                anyone = bool(tally.alive or tally.confirmed)
            if (anyone and not waiting and settled) or now >= deadline:
                break
            wake.wait(max(0.0, min(next_put, deadline) - now))
            wake.clear()
    finally:
        for ent in reversed(entities):
            try:
                ent.undeclare()
            except Exception:  # a session already failing: nothing more to undeclare
                pass
    return _report(abort, tally, expect, time.monotonic() - t0, sends, timeout_s)


def _report(abort: Abort, tally: _Tally, expect: Mapping[str, str], elapsed: float, sends: int, timeout_s: float) -> AbortReport:
    names = {**expect, **tally.alive}
    confirmed = {names.get(k, k): s for k, s in tally.confirmed.items()}
    missing: dict[str, str] = {}
    for key, name in names.items():
        if key in tally.confirmed:
            continue
        alive = key in tally.alive
        missing[name] = f"no confirmation within {timeout_s:g} s" if alive else "not alive"
    if not confirmed and not tally.alive:
        status = AbortStatus.NOBODY if not expect else AbortStatus.UNCONFIRMED
    else:
        status = AbortStatus.UNCONFIRMED if missing else AbortStatus.CONFIRMED
    return AbortReport(abort, status, confirmed, missing, elapsed, sends)


# ---------------------------------------------------------------------------------------------
# The latch: each party's abort in force, learned by whoever joins late.


class LatchKeeper:
    """One party's side of the latch. Answers ``keys.abort_latch_key(who)`` with ``current()``
    (the abort in force there, or None); when started and whenever a new Zenoh transport opens,
    asks every party (in its own thread, never in a Zenoh callback) and hands ``learn(abort)``
    the newest abort in force elsewhere that was issued after ``last_arm()`` (UNIX s of the last
    ``Arm`` this party took, -inf if none), when this party holds none itself."""

    def __init__(self, session: Any, who: str, current: Callable[[], Abort | None], learn: Callable[[Abort], None],
                 last_arm: Callable[[], float], *, query_timeout_s: float = 0.5) -> None:
        self.session, self.who = session, who
        self._current, self._learn, self._last_arm = current, learn, last_arm
        self._timeout = query_timeout_s
        self._ask = threading.Event()
        self._closed = threading.Event()
        self._entities: list[Any] = []
        self._thread: threading.Thread | None = None
        self.learned: list[Abort] = []  # aborts learned from others (tests, logs)

    def start(self) -> "LatchKeeper":
        s = self.session
        self._entities.append(s.declare_queryable(keys.abort_latch_key(self.who), self._on_query))
        self._entities.append(s.info.declare_transport_events_listener(self._on_transport))
        self._thread = threading.Thread(target=self._loop, name=f"atugv-latch-{self.who}", daemon=True)
        self._thread.start()
        self._ask.set()  # a party that starts asks at once
        return self

    def close(self) -> None:
        self._closed.set()
        self._ask.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities = []

    def __enter__(self) -> "LatchKeeper":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_query(self, query: Any) -> None:
        query.reply(keys.abort_latch_key(self.who), AbortLatch(self.who, self._current()).to_bytes())

    def _on_transport(self, event: Any) -> None:
        import zenoh

        if event.kind == zenoh.SampleKind.PUT:
            self._ask.set()

    def _loop(self) -> None:
        while True:
            self._ask.wait()
            if self._closed.is_set():
                return
            self._ask.clear()
            try:
                self._ask_others()
            except Exception as exc:  # a closing session: the next transport asks again
                log.debug("%s: latch query failed: %s", self.who, exc)

    def _ask_others(self) -> None:
        asked_after_arm = self._last_arm()
        newest: Abort | None = None
        for reply in self.session.get(keys.ABORT_LATCH + "/**", timeout=self._timeout):
            if reply.ok is None:
                continue
            try:
                latch = AbortLatch.from_bytes(reply.ok.payload.to_bytes())
            except WireError:
                continue
            if latch.who == self.who or latch.abort is None:
                continue
            if newest is None or latch.abort.t > newest.t:
                newest = latch.abort
        if newest is None or self._closed.is_set():
            return
        # only an abort issued after this party's last arm (an arm received meanwhile is newer)
        if newest.t > max(asked_after_arm, self._last_arm()) and self._current() is None:
            log.warning("%s: an abort is in force (%s, id %s): obeying it", self.who, newest.reason or "no reason given",
                        newest.abort_id)
            self.learned.append(newest)
            self._learn(newest)


class AbortHolder:
    """A latch for a party that drives nothing (the planner service): it hears every abort and
    arm and keeps the abort in force, so a party that restarts alone still learns it."""

    def __init__(self, session: Any, who: str = "service") -> None:
        self._lock = threading.Lock()
        self._abort: Abort | None = None
        self._last_arm = -math.inf
        self._following = PlanFollowing()  # only to tell a repeated Arm from a new one
        self._subs = [session.declare_subscriber(keys.CONTROL_ABORT, self._on_abort),
                      session.declare_subscriber(keys.CONTROL_ARM, self._on_arm)]
        self.keeper = LatchKeeper(session, who, self.current, self._hold, lambda: self._last_arm).start()

    def current(self) -> Abort | None:
        with self._lock:
            return self._abort

    def _hold(self, abort: Abort) -> None:
        with self._lock:
            self._abort = abort

    def _on_abort(self, sample: Any) -> None:
        try:
            self._hold(Abort.from_bytes(sample.payload.to_bytes()))
        except WireError:
            self._hold(Abort("undecodable abort", "", time.time()))

    def _on_arm(self, sample: Any) -> None:
        try:
            arm = Arm.from_bytes(sample.payload.to_bytes())
        except WireError:  # only a valid arm clears an abort (as at the agents)
            return
        with self._lock:  # a repeat, or an Arm issued before the abort, clears nothing (runtime.arming)
            decision = self._following.decide(arm, False, self._abort)
            if decision is ArmDecision.REPEAT:
                return
            self._following.apply(arm, ArmDecision.PREEMPT)
            self._abort, self._last_arm = None, time.time()

    def close(self) -> None:
        self.keeper.close()
        for s in self._subs:
            s.undeclare()
        self._subs = []


__all__ = ["AbortHolder", "AbortReport", "AbortStatus", "DEFAULT_CONFIRM_TIMEOUT_S", "LatchKeeper", "new_abort", "party_name",
           "send_abort"]
