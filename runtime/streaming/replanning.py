"""Replanning while the vehicle moves: when to replan, the solver process, and the switch.

A replan is triggered by a tracking error above ``error_m`` (the worst reported by the agents)
or by a new corridor on ``keys.PLAN_CORRIDOR``. The streamer picks the switch sample ``k_s``
of the running plan ``lead_s`` ahead of the tick it is publishing; a solver process (spawned,
normal class) plans from the running plan's state there (``planner.replan``: pose and velocity, so
the setpoints stay continuous) to the same goal, warm-started from the rest of the running
plan. For a tracking-error replan with ``measured_offset``, the start is shifted by the
vehicle's measured offset from the plan (an affine fit of its motion capture): the new plan
starts where the vehicle is, the setpoints then move by that offset toward it. The new plan
is verified again here; when it is ready before ``k_s`` the streamer arms it with
``Arm.replaces`` and goes on from its sample 0 at that tick, else it is dropped (recorded)
and the running plan goes on. Units: m, s.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import msgspec
import numpy as np

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput
from planner.model.corridor import corridor_tables
from planner.typed import encode_json
from runtime.streaming.schedule import check_plan_bytes

log = logging.getLogger("atugv.replan")


@dataclass(frozen=True)
class ReplanSettings:
    """``error_m``: worst tracking error (m) that triggers a replan; ``lead_s``: the switch is
    this far (s) ahead of the tick being published (the solve's budget); ``min_interval_s``:
    no new trigger sooner after a switch or a failed attempt; ``max_replans``: at most this many
    switches per run; ``measured_offset``: an error replan starts at the measured pose (else
    on the running plan); ``max_fit_residual_m``: the fit of the motion capture may be this far
    from affine (a cell lagging alone makes it so: no affine plan starts where the vehicle is,
    and a looser fit let two cells come within 2 mm in the bench); ``nice``: the solver
    process's niceness."""

    error_m: float = 0.10
    lead_s: float | None = None  # None: from the replanner's measured solve times (lead_factor x, plus transfer)
    min_interval_s: float = 1.0
    max_replans: int = 20
    measured_offset: bool = True
    max_fit_residual_m: float = 0.05  # as for start = "current": farther, the vehicle is not in an affine shape
    # the replan has a deadline (braking must not begin first): at nice 10 beside two busy loops a
    # door replan took 2.25 s p95, at nice 0 0.39 s (bench/RESULTS.md "replan"); the real-time
    # parties stay ahead of it in SCHED_RR
    nice: int = 0
    lead_factor: float = 2.0  # the automatic lead: this many times the slowest solve measured (warm-up and live)
    allow_wider: bool = False  # replan in a corridor update that reaches beyond the armed corridor

    def __post_init__(self) -> None:
        for name in ("error_m", "lead_s", "min_interval_s", "max_fit_residual_m", "lead_factor"):
            v = getattr(self, name)
            if name == "lead_s" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise BadInput(f"--replan-{name.replace('_', '-')}: must be a finite number > 0, got {v!r}")
        if isinstance(self.max_replans, bool) or not isinstance(self.max_replans, int) or self.max_replans < 1:
            raise BadInput(f"--replan-max: must be an integer >= 1, got {self.max_replans!r}")
        if self.lead_s is not None and self.lead_s < 0.2:
            raise BadInput(f"--replan-lead-s: must be >= 0.2 s (the solve needs the time), got {self.lead_s}")


@dataclass
class Attempt:
    """One replan: why, where it switches (running plan's sample), the job, and what came of it."""

    reason: str
    plan_id: str  # the running plan it replaces
    k_switch: int
    submitted: float  # monotonic s
    future: Future
    outcome: str = "pending"  # switched | late | failed | pending
    new_plan_id: str | None = None
    latency_s: float | None = None  # submit -> verified plan ready
    message: str = ""
    prepared: tuple[PlanDocument, Any] | None = None  # the verified replan and its schedule
    body: bytes | None = None  # the verified replan as it is served (and archived)
    archived: str | None = None  # once switched: "archived" or "not archived: <why>" (runtime.streaming.replan_archive)
    world_version: int = 0  # the corridor update it was checked against (runtime.streaming.world_guard)
    ready: threading.Event = field(default_factory=threading.Event)  # set when prepared (or failed)

    def record(self) -> dict[str, Any]:
        return {"reason": self.reason, "replaces": self.plan_id, "k_switch": self.k_switch, "outcome": self.outcome,
                "plan_id": self.new_plan_id, "latency_s": self.latency_s, "message": self.message,
                **({"archived": self.archived} if self.archived is not None else {})}


class Replanner:
    """The solver process of a streamer's replans (one, spawned, warmed up at start)."""

    def __init__(self, nice: int = 0) -> None:
        from runtime.service.worker import worker_init

        self._pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=worker_init,
                                         initargs=(None, None, 0, nice))
        self._pool.submit(_ping).result(timeout=120.0)  # the worker imports the planner once, now
        self._sent: str | None = None  # id of the running plan the worker holds
        self._times: list[float] = []  # measured replan latencies (s): warm-up and live

    def prime(self, doc: PlanDocument, time_limit_s: float = 10.0) -> None:
        """Hand ``doc`` to the worker and replan it from its middle three times (discarded): once to
        build what later solves reuse, then from the planner's own guess in a corridor given anew
        (a corridor replan) and warm-started in its corridor (a tracking-error replan), timed
        under the machine's present load: those times set the automatic lead."""
        k = len(doc.samples.t) // 2
        corridor = corridor_tables(r.vertices for r in doc.corridor)
        # the first solve of the process builds what the later ones reuse (not timed: a live
        # replan never pays it); then one of each kind, timed
        for how, tables, timed in (("first", None, False), ("in a corridor given anew", corridor, True), ("warm", None, True)):
            t0 = time.monotonic()
            try:
                self.submit(doc, k, None, tables, time_limit_s).result(timeout=time_limit_s + 30.0)
                if timed:
                    self.observe(time.monotonic() - t0)
            except Exception as exc:  # a plan that cannot be replanned from there still streams
                log.info("replanner warm-up (%s) on plan %s: %s", how, doc.id, exc)
        log.info("replanner warm-up on plan %s: %s", doc.id, ", ".join(f"{t:.2f} s" for t in self._times) or "no solve")

    def observe(self, latency_s: float) -> None:
        """A replan's measured latency (s), from submission to a verified plan."""
        self._times.append(float(latency_s))

    def expected_s(self) -> float:
        """What a replan takes here (s): the slowest of the last 8 measured (1 s before any)."""
        return max(self._times[-8:]) if self._times else 1.0

    def submit(self, doc: PlanDocument, k: int, offset: np.ndarray | None, corridor: list[dict[str, Any]] | None,
               time_limit_s: float) -> Future:
        """Replan from sample ``k`` of ``doc`` (sent to the worker once per plan)."""
        from runtime.service.worker import replan_job

        body = None if self._sent == doc.id else msgspec.json.encode(doc)
        self._sent = doc.id
        return self._pool.submit(replan_job, doc.id, body, k, None if offset is None else [float(x) for x in offset],
                                 corridor, time_limit_s)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "Replanner":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def verified_replan(body: bytes) -> tuple[PlanDocument, bytes]:
    """A replan as the solver process sent it (the binary sibling), checked as every streamed
    plan is (``check_plan_bytes``: id, independent verifier), with the JSON it is served and
    archived as, encoded from the verified document."""
    doc = check_plan_bytes(body, "replan")
    return doc, encode_json(doc)


def _ping() -> int:
    return 0


def done_future() -> Future:
    """A future that is already done (an attempt that never reached the solver)."""
    f: Future = Future()
    f.set_result(b"")
    return f


@dataclass
class ReplanState:
    """What the streamer's replanning has done so far (read by the tick loop only)."""

    attempts: list[Attempt] = field(default_factory=list)
    last_event: float = -math.inf  # monotonic s of the last switch or failed attempt

    @property
    def in_flight(self) -> Attempt | None:
        return next((a for a in self.attempts if a.outcome == "pending"), None)

    @property
    def switches(self) -> int:
        return sum(1 for a in self.attempts if a.outcome == "switched")


def channels_of_plan(doc: PlanDocument, k: int) -> np.ndarray:
    from planner.replan import plan_state

    return plan_state(doc, k).x


def measured_offset(doc: PlanDocument, k_now: int, measured: Mapping[int, tuple[float, float]], max_residual_m: float) -> np.ndarray:
    """Channels of the affine fit of ``measured`` {cell: (x, y) m} minus the plan's at ``k_now``
    (``planner.model.affine_fit.NotAffine`` when the fit is farther than ``max_residual_m``)."""
    from planner.model.affine_fit import fit_pose
    from planner.model.vehicle import vehicle_from_table

    vehicle = vehicle_from_table(_vehicle_table(doc), "plan vehicle")
    fit = fit_pose(vehicle, measured, max_residual_m=max_residual_m)
    # a lagging cell stretches the best fit: its strains are clipped into the admissible band
    # (the start must be a shape the planner may use; the rest of the offset stays)
    lo, hi = vehicle.lambda_min * (1 + 1e-6), vehicle.limits.lambda_max
    l1, l2 = fit.pose.lambda1, fit.pose.lambda2
    assert l1 is not None and l2 is not None  # a fitted pose is complete
    pose = replace(fit.pose, lambda1=min(max(l1, lo), hi), lambda2=min(max(l2, lo), hi))
    return pose.channels() - channels_of_plan(doc, k_now)


def _vehicle_table(doc: PlanDocument) -> dict[str, Any]:
    table = doc.request.get("vehicle")
    if not isinstance(table, Mapping):
        raise BadInput(f"plan {doc.id}: request.vehicle is not an inline table")
    return dict(table)


__all__ = ["Attempt", "ReplanSettings", "ReplanState", "Replanner", "done_future", "measured_offset"]
