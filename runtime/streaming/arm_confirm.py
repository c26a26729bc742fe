"""Confirmed arming: the streamer repeats its ``Arm`` until every party has confirmed it.

A single put can miss a subscriber whose route the streamer's session has not learned yet (the
loss ``runtime.abort`` repeats its aborts for). An agent that missed the ``Arm`` would stay idle,
ignoring the setpoints, while the others move. So the streamer repeats the same ``Arm`` every
``ARM_RESEND_S`` until every party (the plan's agents, the gateway when the plan moves elbows)
has echoed its ``Arm.t`` in a state naming the plan, armed or following it (``StreamWatch``);
after ``timeout_s`` it gives up and aborts (``not_armed``, the parties named). A repeat changes
nothing at a party that took the ``Arm``, and never undoes an abort issued after it
(``runtime.arming``). Units: s (monotonic).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum
from typing import Any

from runtime.streaming.watch import StreamWatch
from runtime.wire import Arm

ARM_RESEND_S = 0.1  # the Arm is put again this often until every party has confirmed it


class ArmStatus(str, Enum):
    CONFIRMED = "confirmed"  # every party echoed the Arm
    WAITING = "waiting"  # not yet; put again when due
    TIMED_OUT = "timed_out"  # some party did not within the timeout


@dataclass
class ArmConfirmation:
    """One ``Arm`` being confirmed: put by ``send``, repeated by ``poll``."""

    arm: Arm
    publisher: Any
    watch: StreamWatch
    timeout_s: float
    first_put: float  # monotonic s
    last_put: float
    sends: int = 1

    @classmethod
    def send(cls, arm: Arm, publisher: Any, watch: StreamWatch, timeout_s: float) -> "ArmConfirmation":
        """Put ``arm`` (``watch.armed`` must have been told first) and start waiting for it."""
        publisher.put(arm.to_bytes())
        now = time.monotonic()
        return cls(arm, publisher, watch, timeout_s, now, now)

    def poll(self, now: float | None = None) -> ArmStatus:
        """Confirmed, timed out, or still waiting (the Arm put again when a resend is due)."""
        if self.watch.all_confirmed.is_set():
            return ArmStatus.CONFIRMED
        now = time.monotonic() if now is None else now
        if now - self.first_put >= self.timeout_s:
            return ArmStatus.TIMED_OUT
        if now - self.last_put >= ARM_RESEND_S:
            self.publisher.put(self.arm.to_bytes())
            self.last_put, self.sends = now, self.sends + 1
        return ArmStatus.WAITING

    def elapsed_s(self) -> float:
        return time.monotonic() - self.first_put

    def why_not(self) -> str:
        """Who has not confirmed, in one line."""
        what = f"the switch to plan {self.arm.plan_id}" if self.arm.replaces else f"the arm of plan {self.arm.plan_id}"
        return (f"not armed: {', '.join(self.watch.unconfirmed_why())} did not confirm {what} within {self.timeout_s:g} s "
                f"(sent {self.sends} times)")


__all__ = ["ARM_RESEND_S", "ArmConfirmation", "ArmStatus"]
