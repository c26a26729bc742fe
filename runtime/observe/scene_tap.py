"""The Foxglove scene of a run, from its Zenoh traffic (``planner.views.scene`` draws it).

``LiveScene.on_sample(key, payload, now)`` takes one sample (``now``: receive time, UNIX s)
and returns the scene messages it causes, as (topic, Foxglove message):

- motion capture (``keys.mocap_pose_key``) and, with the ROS 2 profile, the robots'
  ``PoseStamped`` poses (``on_pose_stamped``) update the measured cells; at most ``scene_hz`` times a second
  the vehicle (``/scene/vehicle``), its cell frames (``/tf``) and, while a plan runs, the
  desired shape as a ghost with the powered cells' latest setpoints (``/scene/desired``);
- the plan (``set_plan``; the recorder and the live view fetch an armed plan from the
  service's archive) gives the corridor, walls and paths (``/scene/corridor``), re-sent every
  ``static_every_s`` for viewers that join late;
- arm, abort, agents' mode changes and the gateway's state changes are ``foxglove.Log`` lines
  (``/log``). A tap that joins a run after its arm takes the plan id from the setpoints, and
  the plan's start time from two setpoints' ``seq`` and ``t_exec`` (the stream's period).

Before a plan is known the vehicle's topology and radius are unknown: only ``/tf`` and the
log are produced. A plan that replaces the running one while moving (``Arm.replaces``) is drawn
once it is known (archive); until then the vehicle is drawn with the previous plan's topology
and no ghost. Payloads that do not decode are ignored here (the raw log keeps them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput
from planner.views.scene import (
    TOPIC_CORRIDOR,
    TOPIC_DESIRED,
    TOPIC_LOG,
    TOPIC_TF,
    TOPIC_VEHICLE,
    PlanSampler,
    cell_transforms,
    corridor_update,
    log_message,
    markers_entity,
    vehicle_entity,
)
from runtime import keys, wire

SceneMessage = tuple[str, Any]

_MOCAP = keys.mocap_pose_key(0)[:-1]
_SETPOINT = keys.cell_setpoint_key(0)[:-1]
_AGENT = keys.agent_state_key(0)[:-1]


@dataclass(frozen=True)
class SceneSettings:
    """Scene frame rate (Hz) and how often the static scene is re-sent (s; None: once per plan)."""

    scene_hz: float = 20.0
    static_every_s: float | None = None

    def __post_init__(self) -> None:
        if not self.scene_hz > 0:
            raise BadInput(f"scene: scene_hz must be > 0, got {self.scene_hz}")
        if self.static_every_s is not None and not self.static_every_s > 0:
            raise BadInput(f"scene: static_every_s must be > 0 or None, got {self.static_every_s}")


class LiveScene:
    """Scene state of one run; not thread-safe (one thread feeds it)."""

    def __init__(self, settings: SceneSettings = SceneSettings()) -> None:
        self.settings = settings
        self.doc: PlanDocument | None = None
        self._sampler: PlanSampler | None = None
        self.armed: str | None = None
        self._last_arm: wire.Arm | None = None
        self.t_start: float | None = None
        self.poses: dict[int, tuple[float, float, float]] = {}
        self.setpoints: dict[int, tuple[float, float]] = {}
        self._first_setpoint: tuple[int, float] | None = None  # (seq, t_exec) when joining a run
        self._modes: dict[int, str] = {}
        self._gateway: str | None = None
        self._last_frame = -1e18
        self._last_static = -1e18

    @property
    def wanted(self) -> str | None:
        """The armed plan id when its plan is not known yet (to fetch from the archive)."""
        if self.armed is not None and (self.doc is None or self.doc.id != self.armed):
            return self.armed
        return None

    def set_plan(self, plan: PlanDocument | Mapping[str, Any], now: float) -> list[SceneMessage]:
        self.doc = PlanDocument.of(plan)
        self._sampler = PlanSampler(self.doc)
        self._last_static = now
        return [(TOPIC_CORRIDOR, corridor_update(self.doc, now)),
                (TOPIC_LOG, log_message(now, "info", f"plan {self.doc.id}: {self.doc.vehicle.name}, {self.doc.method}, "
                                                      f"{self.doc.duration:.2f} s, {len(self.doc.corridor)} regions"))]

    def on_sample(self, key: str, payload: bytes, now: float) -> list[SceneMessage]:
        try:
            return self._on_sample(key, payload, now)
        except BadInput:
            return []

    def _on_sample(self, key: str, payload: bytes, now: float) -> list[SceneMessage]:
        if key.startswith(_MOCAP):
            m = wire.MocapPose.from_bytes(payload)
            self.poses[int(key[len(_MOCAP):])] = (m.p[0], m.p[1], m.yaw)
            return self._frame(now)
        if key.startswith(_SETPOINT):
            sp = wire.CellSetpoint.from_bytes(payload)
            out: list[SceneMessage] = []
            if self.armed is None:  # joined a run in progress: its setpoints name the plan
                self.armed, self.t_start, self._first_setpoint = sp.plan_id, None, None
                out.append((TOPIC_LOG, log_message(now, "info", f"joined plan {sp.plan_id} in progress (setpoint {sp.seq})")))
            if sp.plan_id == self.armed:
                self.setpoints[int(key[len(_SETPOINT):])] = sp.p
                if self.t_start is None:  # two setpoints give the stream's period, hence its start
                    first = self._first_setpoint
                    if first is None or first[0] >= sp.seq:
                        self._first_setpoint = (sp.seq, sp.t_exec)
                    else:
                        period = (sp.t_exec - first[1]) / (sp.seq - first[0])
                        self.t_start = sp.t_exec - sp.seq * period
            return out
        if key == keys.CONTROL_ARM:
            arm = wire.Arm.from_bytes(payload)
            if arm == self._last_arm:  # the streamer repeats its Arm until every party confirmed it
                return []
            self._last_arm = arm
            self.armed, self.t_start = arm.plan_id, arm.t_start
            self.setpoints.clear()
            what = f"replan: plan {arm.plan_id} replaces {arm.replaces} in" if arm.replaces else f"armed plan {arm.plan_id}, starting in"
            return [(TOPIC_LOG, log_message(now, "info", f"{what} {arm.t_start - now:.2f} s"))]
        if key == keys.CONTROL_ABORT:
            abort = wire.Abort.from_bytes(payload)
            return [(TOPIC_LOG, log_message(now, "warning", f"abort: {abort.reason or '(no reason)'}"))]
        if key.startswith(_AGENT):
            st = wire.AgentState.from_bytes(payload)
            mode = st.mode.value
            if self._modes.get(st.cell) == mode:
                return []
            self._modes[st.cell] = mode
            level = "warning" if mode in ("deadman", "aborted") else "info"
            err = "" if st.error is None else f", tracking error {st.error:.3f} m"
            return [(TOPIC_LOG, log_message(now, level, f"agent {st.cell}: {mode} (plan {st.plan_id}{err})", name=f"agent{st.cell}"))]
        if key == keys.GATEWAY_STATUS:
            gs = wire.GatewayStatus.from_bytes(payload)
            state = gs.state.value
            if state == self._gateway:
                return []
            self._gateway = state
            level = "error" if state == "fault" else ("warning" if state in ("estop", "hold") else "info")
            return [(TOPIC_LOG, log_message(now, level, f"gateway: {state} {gs.message}".rstrip(), name="gateway"))]
        return []

    def on_pose_stamped(self, cell: int, payload: bytes, now: float) -> list[SceneMessage]:
        """A ROS 2 ``PoseStamped`` (CDR) of powered cell ``cell``."""
        from runtime.vehicle.ros2_profile import decode_pose_stamped

        try:
            p = decode_pose_stamped(payload)
        except BadInput:
            return []
        self.poses[cell] = (p.x, p.y, p.yaw)
        return self._frame(now)

    def _frame(self, now: float) -> list[SceneMessage]:
        if now - self._last_frame < 1.0 / self.settings.scene_hz:
            return []
        self._last_frame = now
        out: list[SceneMessage] = [(TOPIC_TF, cell_transforms(self.poses, now))]
        doc = self.doc
        if doc is None:
            return out
        from foxglove import messages as fm

        every = self.settings.static_every_s
        if every is not None and now - self._last_static >= every:
            self._last_static = now
            out.append((TOPIC_CORRIDOR, corridor_update(doc, now)))
        positions = {c: (x, y) for c, (x, y, _) in self.poses.items()}
        out.append((TOPIC_VEHICLE, fm.SceneUpdate(entities=[vehicle_entity(doc, positions, now)])))
        if self._sampler is not None and self.t_start is not None and self.armed == doc.id:
            ghost = vehicle_entity(doc, self._sampler.at(now - self.t_start), now, entity_id="desired", ghost=True)
            out.append((TOPIC_DESIRED, fm.SceneUpdate(entities=[ghost, markers_entity(self.setpoints, now)])))
        return out


__all__ = ["LiveScene", "SceneMessage", "SceneSettings"]
