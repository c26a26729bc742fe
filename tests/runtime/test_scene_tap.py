"""The run's scene from its traffic (runtime.observe.scene_tap), fed samples directly: what each message
draws, the frame rate, a tap that joins a run in progress."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from planner.api import Planner
from planner.documents.plan_document import PlanDocument
from planner.views.scene import PlanSampler
from runtime import keys
from runtime.observe.scene_tap import LiveScene, SceneSettings
from runtime.wire import AgentState, Arm, CellSetpoint, MocapPose, Mode


@pytest.fixture(scope="module")
def doc():
    req = {"vehicle": "four_cell", "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [0.8, 0.0]},
           "corridor": [{"vertices": [[-2, -2], [3, -2], [3, 2], [-2, 2]]}]}
    return PlanDocument.of(Planner().plan(req, method="linear").plan)


def decoded(messages):
    """(topic, protobuf message) of each (topic, foxglove message): its bytes decoded with its schema."""
    out = []
    for topic, msg in messages:
        sch = type(msg).get_schema()
        decode = DecoderFactory().decoder_for("protobuf", Schema(id=1, name=sch.name, encoding=sch.encoding, data=bytes(sch.data)))
        out.append((topic, decode(msg.encode())))
    return out


def mocap(scene, t, offset=(0.0, 0.0)):
    """A round of poses: every cell at the plan's start shape shifted by ``offset``; the messages
    it causes (a frame is drawn at the round's first pose, with the other cells' last poses)."""
    out = []
    for c, (x, y) in PlanSampler(scene.doc).at(0.0).items():
        out += scene.on_sample(keys.mocap_pose_key(c), MocapPose(t, (x + offset[0], y + offset[1]), 0.0).to_bytes(), t)
    return decoded(out)


def test_what_each_message_draws(doc):
    scene = LiveScene(SceneSettings(scene_hz=10.0))
    t0 = 1000.0
    assert scene.on_sample(keys.mocap_pose_key(1), MocapPose(t0, (0.0, 0.0), 0.0).to_bytes(), t0)[0][0] == "/tf"  # no plan: frames only
    topics = [t for t, _ in scene.set_plan(doc, t0)]
    assert topics == ["/scene/corridor", "/log"]
    (_, log), = decoded(scene.on_sample(keys.CONTROL_ARM, Arm(doc.id, t0 + 1.0, t=t0 + 0.4).to_bytes(), t0 + 0.5))
    assert log.message.startswith(f"armed plan {doc.id}, starting in 0.50 s")
    assert scene.on_sample(keys.CONTROL_ARM, Arm(doc.id, t0 + 1.0, t=t0 + 0.4).to_bytes(), t0 + 0.6) == []  # its repeat
    mocap(scene, t0 + 2.9, offset=(0.01, 0.0))  # every cell has a pose
    out = dict(mocap(scene, t0 + 3.0, offset=(0.01, 0.0)))
    assert set(out) == {"/tf", "/scene/vehicle", "/scene/desired"}
    cyl = out["/scene/vehicle"].entities[0].cylinders
    want = PlanSampler(doc).at(0.0)
    np.testing.assert_allclose([(c.pose.position.x, c.pose.position.y) for c in cyl], [(x + 0.01, y) for x, y in want.values()])
    ghost = next(e for e in out["/scene/desired"].entities if e.id == "desired")
    np.testing.assert_allclose([(c.pose.position.x, c.pose.position.y) for c in ghost.cylinders],
                               list(PlanSampler(doc).at(2.0).values()))  # 2 s into the plan
    assert mocap(scene, t0 + 3.05) == []  # 10 Hz: the next frame 0.1 s later
    assert mocap(scene, t0 + 3.1)
    st = AgentState(t0, 1, Mode.DEADMAN, doc.id, 3, (0.0, 0.0), None, 0, 0)
    (_, warn), = decoded(scene.on_sample(keys.agent_state_key(1), st.to_bytes(), t0 + 4))
    assert "agent 1: deadman" in warn.message and warn.level == 3  # foxglove.Log.Level WARNING
    assert scene.on_sample(keys.agent_state_key(1), st.to_bytes(), t0 + 4.1) == []  # only changes
    assert scene.on_sample(keys.mocap_pose_key(1), b"not json", t0) == []  # undecodable: nothing drawn


def test_a_tap_that_joins_a_run_in_progress(doc):
    """No arm seen: the setpoints name the plan, two of them give its start time."""
    scene = LiveScene()
    t_start, period = 5000.0, 0.04  # e.g. streamed at 25 Hz, not the plan's rate
    out = []
    for seq in (40, 41):
        sp = CellSetpoint(doc.id, seq, t_start + seq * period, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
        out += decoded(scene.on_sample(keys.cell_setpoint_key(1), sp.to_bytes(), t_start + seq * period - 0.02))
    assert scene.wanted == doc.id and any("joined plan" in m.message for _, m in out)
    assert scene.t_start == pytest.approx(t_start)
    scene.set_plan(doc, t_start + 2.0)
    assert scene.wanted is None
    mocap(scene, t_start + 2.4)
    ghost = next(e for e in dict(mocap(scene, t_start + 2.5))["/scene/desired"].entities if e.id == "desired")
    np.testing.assert_allclose([(c.pose.position.x, c.pose.position.y) for c in ghost.cylinders],
                               list(PlanSampler(doc).at(2.5).values()))
