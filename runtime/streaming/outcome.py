"""What a stream is given and what it gives: ``StreamSettings`` (checked once, the CLI's
defaults), ``StreamOutcome`` and ``StreamResult`` (``runtime.streaming.streamer.Streamer.run``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any, TypeGuard

from planner.errors import BadInput
from runtime.abort import DEFAULT_CONFIRM_TIMEOUT_S, AbortReport
from runtime.streaming.preflight import PreflightSettings
from runtime.streaming.replanning import ReplanSettings
from runtime.streaming.time_scaling import ScalingSettings


class StreamOutcome(str, Enum):
    COMPLETED = "completed"  # every sample published
    ABORTED = "aborted"  # stopped by stop(); Abort published
    PREEMPTED = "preempted"  # another plan armed; stopped publishing, no abort
    AGENT_LOST = "agent_lost"  # a required agent's liveliness token disappeared; Abort published
    LINK_LOST = "link_lost"  # the streamer's own session failed; the agents stop on their deadman
    OPERATOR_ABORT = "operator_abort"  # someone else's Abort (atugv abort, another tool): stopped, none published
    FELL_BEHIND = "fell_behind"  # its ticks were late (skipped) for longer than max_late_s; Abort published
    CORRIDOR_STOP = "corridor_stop"  # the plan left a corridor update: stopped on its path before that; Abort published
    NOT_ARMED = "not_armed"  # a party did not confirm an Arm (the first or a replan's switch) in time; Abort published


@dataclass(frozen=True)
class StreamResult:
    outcome: StreamOutcome
    plan_id: str
    t_start: float  # UNIX s
    published: int  # ticks published
    skipped: int  # ticks skipped because their t_exec had passed
    message: str = ""
    replans: tuple[dict[str, Any], ...] = ()  # one record per replan attempt (runtime.streaming.replanning.Attempt.record)
    abort: AbortReport | None = None  # the streamer's own abort and who confirmed it
    corridors: tuple[dict[str, Any], ...] = ()  # one record per corridor update checked (runtime.streaming.world_guard)


@dataclass(frozen=True)
class StreamSettings:
    """``start_in`` (s) until the common start; ``rate_hz`` publish rate (None: the plan's);
    ``lead`` (s) publish ahead of t_exec (None: one period); ``alive_timeout`` (s) for the
    liveliness query; ``verify`` runs the independent verifier on the plan before anything
    is armed (False only in transport benchmarks); ``preflight`` the checks of the live
    vehicle before arming (``runtime.streaming.preflight``; None skips them: fakes in tests, or an
    operator's ``--no-preflight``); ``scaling`` slows the plan's clock while the worst reported
    tracking error is large (``runtime.streaming.time_scaling``; None: the plan's own timing);
    ``max_late_s`` (s): when every tick for this long was late (skipped, never sent late), the
    streamer aborts (``fell_behind``) instead of reporting a run it did not stream;
    ``abort_confirm_s`` (s): how long its own aborts wait for every party's confirmation;
    ``arm_confirm_s`` (s): how long its ``Arm`` (the first, and each replan's switch) is
    repeated until every party confirms it, before it aborts (``not_armed``)."""

    start_in: float = 1.0
    rate_hz: float | None = None
    lead: float | None = None
    alive_timeout: float = 2.0
    verify: bool = True
    preflight: PreflightSettings | None = PreflightSettings()
    scaling: ScalingSettings | None = None  # slow the plan's clock when a cell falls behind (runtime.streaming.time_scaling)
    max_late_s: float = 0.25  # consecutive late (skipped) ticks for this long: abort, the stream is not keeping up
    replan: ReplanSettings | None = None  # replan while moving on a tracking error or a new corridor (runtime.streaming.replanning)
    abort_confirm_s: float = DEFAULT_CONFIRM_TIMEOUT_S
    arm_confirm_s: float = 1.0

    def __post_init__(self) -> None:
        _positive_or_zero(self.start_in, "--start-in")
        if self.rate_hz is not None and not (_finite(self.rate_hz) and self.rate_hz > 0):
            raise BadInput(f"--rate: must be > 0 Hz, got {self.rate_hz}")
        if self.lead is not None:
            _positive_or_zero(self.lead, "--lead")
        for name, value in (("--alive-timeout", self.alive_timeout), ("max_late_s", self.max_late_s),
                            ("--confirm-timeout", self.abort_confirm_s), ("--arm-timeout", self.arm_confirm_s)):
            if not (_finite(value) and value > 0):
                raise BadInput(f"{name}: must be > 0 s, got {value}")
        if self.replan is not None and self.scaling is not None:
            raise BadInput("--replan and --time-scaling: choose one (a replan starts on the plan's own clock)")
        if self.replan is not None and self.rate_hz is not None:
            raise BadInput("--replan: streams at the plan's own rate (leave out --rate)")


def _finite(x: Any) -> TypeGuard[float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _positive_or_zero(x: Any, name: str) -> None:
    if not (_finite(x) and x >= 0):
        raise BadInput(f"{name}: must be a finite number >= 0 s, got {x}")


__all__ = ["StreamOutcome", "StreamResult", "StreamSettings"]
