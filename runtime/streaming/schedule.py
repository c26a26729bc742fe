"""A plan turned into ticks: the checks before anything is armed, and the tick table.

``check_plan`` refuses (BadInput, exit 2) a plan whose status is not ``optimal``, whose id is
not the hash of its request and samples, or that the independent verifier, run here on the
document itself, does not pass (the failed checks named); ``check_plan_bytes`` the same for a
plan as it arrived (a replan from the solver process). ``build_schedule`` bounds the tick
table before it is built. ``check_agents_alive`` asks Zenoh liveliness for every party the plan
needs. Units: s, m, m/s, m/s^2, rad.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from planner.documents.plan_document import PlanDocument
from planner.errors import AtugvError, BadInput, one_line
from planner.formats.bounds import check_samples
from runtime import keys


class AgentsMissing(AtugvError):
    """A required agent (robot agent or servo gateway) is not alive. Exit code 5."""

    kind = "failed"
    exit_code = 5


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
    doc = _optimal(PlanDocument.of(plan))
    if not verify:
        return doc
    from planner.verification import verify_document

    return _verified(doc, lambda: verify_document(doc.to_dict()))


def check_plan_bytes(body: bytes, where: str) -> PlanDocument:
    """``check_plan`` of a plan as it arrived (JSON or its binary sibling, ``where`` naming it
    in errors): the typed document read from ``body``, and the independent verifier run on
    ``body`` with its own reader (the binary sibling: no list per sample on either side)."""
    from planner.documents.plan_document import plan_from_bytes
    from planner.verification import verify_bytes

    doc = _optimal(plan_from_bytes(body, where))
    return _verified(doc, lambda: verify_bytes(body))


def _optimal(doc: PlanDocument) -> PlanDocument:
    if not doc.optimal:
        raise BadInput(f"plan {doc.id}: status is '{doc.status.value}', only 'optimal' plans are streamed")
    return doc


def _verified(doc: PlanDocument, verify: Any) -> PlanDocument:
    """``doc`` once its id matches its request and samples and ``verify()``'s report passed."""
    _check_id(doc)
    report = verify()
    if not report.passed:
        from planner.verification.report import failed_checks

        why = failed_checks(report.to_dict()) or [report.reason or report.status.value]
        raise BadInput(f"plan {doc.id}: the independent verifier finds it {report.status.value}: {'; '.join(why)}")
    return doc


def _check_id(doc: PlanDocument) -> None:
    from planner.documents.plan_file import plan_id

    expected = plan_id(doc)
    if expected != doc.id:
        raise BadInput(f"plan {one_line(doc.id)}: the id does not match its request and samples (they hash to {expected}): "
                       "the plan was changed after it was made")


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



__all__ = ["AgentsMissing", "Schedule", "alive_tokens", "build_schedule", "check_agents_alive", "check_plan", "check_plan_bytes", "required_tokens"]
