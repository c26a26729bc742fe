"""The outcome of a planning call: a status enum, a message, the plan document."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from planner.documents.plan_file import PlanStatus


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one planning call. ``plan`` is the plan document (also for ``failed``
    results when a trajectory exists, so it can be inspected); ``None`` for ``infeasible``."""

    status: PlanStatus
    message: str
    plan: dict[str, Any] | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.OPTIMAL


__all__ = ["PlanResult", "PlanStatus"]
