"""Which plan an agent or the servo gateway follows: the one arm/replace state machine of both.

A party follows the most recently armed plan id. An ``Arm`` with ``replaces`` naming the plan
it follows (a replan while moving) switches without a stop: the replaced plan's setpoints due
before the new ``t_start`` stay valid. Such a switch is accepted only from the streamer that
armed the plan being replaced (``Arm.armed_by``, its Zenoh session id, compared as an id): a
``replaces`` from anyone else is refused and the running plan goes on. Any other new plan id is
a plain preemption (drop everything queued, wait for the new plan's first setpoint).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from runtime.wire import Arm


class ArmDecision(str, Enum):
    """What an ``Arm`` does to the party that receives it."""

    SAME = "same"  # the plan it follows already: nothing changes (an abort is cleared)
    SWITCH = "switch"  # a replan of the plan it follows, from the streamer that armed it
    PREEMPT = "preempt"  # another plan: drop the queue, follow the new one from its first setpoint
    REFUSED = "refused"  # a replan of the plan it follows from another session: ignored


@dataclass
class PlanFollowing:
    """The plan followed (``plan_id``), who armed it (``armed_by``) and, after a switch, the
    replaced plan and the switch time (UNIX s) up to which its setpoints are still taken."""

    plan_id: str | None = None
    armed_by: str = ""
    replaced: tuple[str, float] | None = None

    def decide(self, arm: Arm, moving: bool) -> ArmDecision:
        """The decision for ``arm``; ``moving``: the party is following its plan (not idle,
        not aborted), the only case in which a switch without a stop makes sense."""
        if arm.plan_id == self.plan_id:
            return ArmDecision.SAME
        if arm.replaces is not None and arm.replaces == self.plan_id and moving:
            if not arm.armed_by or arm.armed_by != self.armed_by:
                return ArmDecision.REFUSED
            return ArmDecision.SWITCH
        return ArmDecision.PREEMPT

    def apply(self, arm: Arm, decision: ArmDecision) -> None:
        """Follow ``arm`` as ``decision`` says (SAME and REFUSED change nothing)."""
        if decision is ArmDecision.SWITCH:
            assert self.plan_id is not None
            self.replaced = (self.plan_id, arm.t_start)
            self.plan_id = arm.plan_id
        elif decision is ArmDecision.PREEMPT:
            self.plan_id, self.armed_by, self.replaced = arm.plan_id, arm.armed_by, None

    def accepts(self, plan_id: str, t_exec: float) -> bool:
        """Whether a setpoint of ``plan_id`` due at ``t_exec`` (UNIX s) is one to follow."""
        if plan_id == self.plan_id:
            return True
        return self.replaced is not None and plan_id == self.replaced[0] and t_exec < self.replaced[1]


__all__ = ["ArmDecision", "PlanFollowing"]
