"""Pre-flight: what must hold before a plan is armed, checked on the live network.

Every required agent publishes its state (``AgentState``) with a fresh pose, at the plan's
start within ``start_tolerance_m`` (per cell), with limits not below the plan's; when the plan
moves elbows, the servo gateway publishes its status (``GatewayStatus``) for the plan's vehicle
with exactly the plan's motorized links, and is not in ``fault``. Every failed condition is
named (which cell, how far, which link) in one ``PreflightFailed`` (a ``BadInput``: exit 2).
A pose that is stale when first heard is waited on, up to ``wait_s``: an agent that missed
motion capture for a moment (a loaded machine) is judged on its next state, not its first.
The plan itself is verified by ``runtime.streaming.schedule.check_plan`` before this runs.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput, one_line
from runtime import keys
from runtime.wire import AgentState, GatewayState, GatewayStatus, WireError


class PreflightFailed(BadInput):
    """The vehicle is not ready for the plan; the message names every cause."""


@dataclass(frozen=True)
class PreflightSettings:
    """``start_tolerance_m`` (m) per cell from the plan's start; ``max_pose_age_s`` (s) of the
    agents' latest pose; ``wait_s`` (s) to hear from every participant (the gateway repeats its
    status every second, the agents their state ten times a second)."""

    start_tolerance_m: float = 0.05
    max_pose_age_s: float = 0.3
    wait_s: float = 2.0

    def __post_init__(self) -> None:
        # named as the flags of `atugv stream` / `atugv check` give them (the pose age is no flag)
        for name, value in (("--start-tolerance", self.start_tolerance_m), ("max_pose_age_s", self.max_pose_age_s),
                            ("--alive-timeout", self.wait_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise BadInput(f"{name}: must be > 0, got {value}")


@dataclass
class _Heard:
    states: dict[int, AgentState] = field(default_factory=dict)
    gateway: GatewayStatus | None = None


@dataclass(frozen=True)
class PreflightReport:
    """What was heard: each agent's distance (m) from the plan's start, the gateway's state."""

    distances: dict[int, float]
    gateway_state: str | None
    aborts_in_force: frozenset[str] = frozenset()  # abort ids the agents and the gateway reported

    def summary(self) -> str:
        worst = max(self.distances.items(), key=lambda kv: kv[1], default=None)
        far = f"worst cell {worst[0]} at {worst[1]:.3f} m from the start" if worst else "no powered cells"
        return f"{len(self.distances)} agents ready ({far})" + (f", gateway {self.gateway_state}" if self.gateway_state else "")


def pose_age(state: AgentState, now: float) -> float | None:
    """Age (s) at ``now`` of the pose in ``state``: its age when sent plus the time since; None without a pose."""
    if state.pose is None or state.pose_age_s is None:
        return None
    return state.pose_age_s + max(0.0, now - state.t)


def listen(session: Any, cells: tuple[int, ...], needs_gateway: bool, wait_s: float,
           max_pose_age_s: float | None = None) -> _Heard:
    """The latest state of every agent in ``cells`` (and the gateway's status), waiting up to
    ``wait_s`` for all of them; with ``max_pose_age_s`` (s), also for every agent's latest
    pose to be that fresh."""
    heard = _Heard()
    lock = threading.Lock()
    complete = threading.Event()

    def fresh(state: AgentState) -> bool:
        if max_pose_age_s is None:
            return True
        age = pose_age(state, time.time())
        return age is not None and age <= max_pose_age_s

    def check() -> None:
        if (all(c in heard.states and fresh(heard.states[c]) for c in cells)
                and (heard.gateway is not None or not needs_gateway)):
            complete.set()

    def on_state(sample: Any) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with lock:
            if st.cell in cells:
                heard.states[st.cell] = st
                check()

    def on_status(sample: Any) -> None:
        try:
            st = GatewayStatus.from_bytes(sample.payload.to_bytes())
        except WireError:
            return
        with lock:
            heard.gateway = st
            check()

    subs = [session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", on_state)]
    if needs_gateway:
        subs.append(session.declare_subscriber(keys.GATEWAY_STATUS, on_status))
    try:
        with lock:
            check()
        complete.wait(wait_s)
    finally:
        for sub in subs:
            sub.undeclare()
    with lock:
        return _Heard(dict(heard.states), heard.gateway)


def evaluate(doc: PlanDocument, heard: _Heard, settings: PreflightSettings, *, now: float | None = None) -> PreflightReport:
    """Every condition on what was heard; ``PreflightFailed`` naming each one that fails."""
    now = time.time() if now is None else now
    problems: list[str] = []
    distances: dict[int, float] = {}
    lim = doc.limits
    for c in doc.vehicle.powered:
        st = heard.states.get(c)
        if st is None:
            problems.append(f"cell {c}: no state from its agent within {settings.wait_s:g} s")
            continue
        age = pose_age(st, now)
        if st.pose is None or age is None:
            problems.append(f"cell {c}: its agent has no pose")
        elif age > settings.max_pose_age_s:
            problems.append(f"cell {c}: pose {age:.2f} s old (limit {settings.max_pose_age_s:g} s)")
        else:
            x0, y0 = doc.samples.position(c)[0]
            d = math.hypot(st.pose[0] - x0, st.pose[1] - y0)
            distances[c] = d
            if d > settings.start_tolerance_m:
                problems.append(f"cell {c}: at ({st.pose[0]:.3f}, {st.pose[1]:.3f}), {d:.3f} m from the plan's start "
                                f"({x0:.3f}, {y0:.3f}) (tolerance {settings.start_tolerance_m:g} m)")
        for name, mine in (("v_max", st.v_max), ("a_max", st.a_max)):
            need = getattr(lim, name)
            if mine is not None and mine < need * (1 - 1e-9):
                problems.append(f"cell {c}: agent {name} {mine:g} below the plan's {need:g}")
    gateway_state = None
    if doc.vehicle.motorized_links:
        gw = heard.gateway
        if gw is None:
            problems.append(f"servo gateway: no status within {settings.wait_s:g} s")
        else:
            gateway_state = gw.state.value
            if gw.state in (GatewayState.FAULT, GatewayState.STARTING, GatewayState.STOPPED):
                problems.append(f"servo gateway: {gw.state.value} ({one_line(gw.message)})")
            if gw.vehicle is not None and gw.vehicle != doc.vehicle.name:
                problems.append(f"servo gateway: drives vehicle '{one_line(gw.vehicle)}', the plan is for '{doc.vehicle.name}'")
            plan_links, gw_links = set(doc.vehicle.motorized_links), set(gw.links)
            if gw_links and plan_links - gw_links:
                problems.append(f"servo gateway: no servo for link(s) {', '.join(sorted(plan_links - gw_links))}")
            if gw_links and gw_links - plan_links:
                problems.append(f"servo gateway: drives link(s) {', '.join(sorted(gw_links - plan_links))} the plan does not move")
    if problems:
        raise PreflightFailed(f"plan {doc.id}: not ready to arm: " + "; ".join(problems))
    in_force = {st.abort_id for st in heard.states.values() if st.abort_id is not None}
    if heard.gateway is not None and heard.gateway.abort_id is not None:
        in_force.add(heard.gateway.abort_id)
    return PreflightReport(distances, gateway_state, frozenset(in_force))


def preflight(session: Any, doc: PlanDocument, settings: PreflightSettings = PreflightSettings()) -> PreflightReport:
    """Listen, then evaluate (see the module docstring)."""
    heard = listen(session, doc.vehicle.powered, bool(doc.vehicle.motorized_links), settings.wait_s,
                   settings.max_pose_age_s)
    return evaluate(doc, heard, settings)


__all__ = ["PreflightFailed", "PreflightReport", "PreflightSettings", "evaluate", "listen", "pose_age", "preflight"]
