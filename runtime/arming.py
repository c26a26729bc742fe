"""Which plan an agent or the servo gateway follows: the one arm/replace state machine of both.

A party follows the most recently armed plan id. An ``Arm`` with ``replaces`` naming the plan
it follows (a replan while moving) switches without a stop: the replaced plan's setpoints due
before the new ``t_start`` stay valid. Such a switch is accepted only from the streamer that
armed the plan being replaced (``Arm.armed_by``, its Zenoh session id, compared as an id): a
``replaces`` from anyone else is refused and the running plan goes on. Any other new plan id is
a plain preemption (drop everything queued, wait for the new plan's first setpoint).

The streamer repeats its ``Arm`` until every party has confirmed it (a put can miss a
subscriber whose route a session has not learned yet). A repeat must never undo what came
after the original: an ``Arm`` equal to the last one taken, or issued (``Arm.t``) before it or
before the abort in force (``Abort.t``), is a ``REPEAT`` and changes nothing; an abort stays in
force. Only an ``Arm`` issued after the abort clears it. Times of 0 are unknown and order nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from runtime.wire import Abort, Arm


class ArmDecision(str, Enum):
    """What an ``Arm`` does to the party that receives it."""

    REPEAT = "repeat"  # the Arm last taken again, or one issued before it or before the abort in force: nothing changes
    SAME = "same"  # a new Arm of the plan it follows (a new run of it): as PREEMPT, the plan id unchanged; an abort is cleared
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
    last: Arm | None = None  # the last Arm taken (kept when the party disarms: a repeat of it stays a repeat)

    def decide(self, arm: Arm, moving: bool, abort: Abort | None = None) -> ArmDecision:
        """The decision for ``arm``; ``moving``: the party is following its plan (not idle,
        not aborted), the only case in which a switch without a stop makes sense; ``abort``:
        the abort in force, if any."""
        if self._repeat(arm, abort):
            return ArmDecision.REPEAT
        if arm.plan_id == self.plan_id:
            return ArmDecision.SAME
        if arm.replaces is not None and arm.replaces == self.plan_id and moving:
            if not arm.armed_by or arm.armed_by != self.armed_by:
                return ArmDecision.REFUSED
            return ArmDecision.SWITCH
        return ArmDecision.PREEMPT

    def _repeat(self, arm: Arm, abort: Abort | None) -> bool:
        last = self.last
        if last is not None and (arm == last or 0 < arm.t < last.t):
            return True
        return abort is not None and 0 < arm.t <= abort.t

    def apply(self, arm: Arm, decision: ArmDecision) -> None:
        """Follow ``arm`` as ``decision`` says (REPEAT and REFUSED are not taken)."""
        if decision in (ArmDecision.REPEAT, ArmDecision.REFUSED):
            return
        self.last = arm
        if decision is ArmDecision.SWITCH:
            assert self.plan_id is not None
            self.replaced = (self.plan_id, arm.t_start)
            self.plan_id = arm.plan_id
        else:  # PREEMPT, SAME: a new run, armed by this streamer (its switches are the ones accepted)
            self.plan_id, self.armed_by, self.replaced = arm.plan_id, arm.armed_by, None

    @property
    def arm_t(self) -> float | None:
        """``Arm.t`` of the last Arm taken (what the party echoes as its confirmation), or None."""
        return None if self.last is None else self.last.t

    def disarm(self) -> None:
        """Follow no plan (an abort); the last Arm taken is kept."""
        self.plan_id, self.armed_by, self.replaced = None, "", None

    def accepts(self, plan_id: str, t_exec: float) -> bool:
        """Whether a setpoint of ``plan_id`` due at ``t_exec`` (UNIX s) is one to follow."""
        if plan_id == self.plan_id:
            return True
        return self.replaced is not None and plan_id == self.replaced[0] and t_exec < self.replaced[1]


__all__ = ["ArmDecision", "PlanFollowing"]
