"""The demo's pieces: the MCAP run log over real Zenoh sessions, the track analysis and plot."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from conftest import free_port
from mcap.reader import make_reader

from planner.errors import BadInput
from runtime import keys
from runtime.demo import DemoSettings, settings_from_args
from runtime.observe.runlog import RunLogger, read_runlog
from runtime.observe.schemas import schema_for
from runtime.observe.track_plot import Tracks, plot_tracks, track_report
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow]


@pytest.mark.timeout(30)
def test_run_log_records_every_sample_with_schema_and_receive_time(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "log.mcap"
    with open_session(peer_settings(listen=[ep])) as a, open_session(peer_settings(connect=[ep])) as b:
        logger = RunLogger(a, path).start()
        # wait until the logger's subscriber is known to the publishing session
        pub = b.declare_publisher(keys.mocap_pose_key(3))
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        if pub.matching_status.matching:
            matched.set()
        assert matched.wait(5)
        t0 = time.time_ns()
        for k in range(20):
            pub.put(json.dumps({"t": 100.0 + k, "p": [k, 0.0], "yaw": 0.0}).encode())
        b.put(keys.CONTROL_ABORT, b'{"reason": "x"}')
        b.put("atugv/other/thing", b'{"a": 1}')
        b.put(keys.sim_command_key(1), b"\x00\x01 not json")
        # the last put is the marker that everything before it arrived (same session, in order)
        b.put(keys.CONTROL_ARM, b'{"plan_id": "end", "t_start": 1.0}')
        deadline = time.monotonic() + 5
        while logger.count < 23:
            assert time.monotonic() < deadline, logger.count
            time.sleep(0.01)  # polling the logger's counter
        assert not path.exists()  # written under a temporary name until closed
        listener.undeclare()
        pub.undeclare()
        logger.close()
    assert logger.count == 23 and logger.skipped == 1
    msgs = read_runlog(path)
    poses = msgs[keys.mocap_pose_key(3)]
    assert [m["p"][0] for _, m in poses] == list(range(20))
    assert all(t >= t0 for t, _ in poses)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        schemas = {ch.topic: summ.schemas[ch.schema_id] for ch in summ.channels.values()}
        assert schemas[keys.mocap_pose_key(3)].name == "atugv.MocapPose"
        assert schemas["atugv/other/thing"].name == "atugv.Json"
        assert all(s.encoding == "jsonschema" for t, s in schemas.items() if t.startswith("atugv/"))
        # the poses also drew the scene: the cell frames in Foxglove's schema (tests/runtime/test_foxglove.py checks the rest)
        assert (schemas["/tf"].name, schemas["/tf"].encoding) == ("foxglove.FrameTransforms", "protobuf")
        json.loads(schemas[keys.CONTROL_ABORT].data)
        # publish_time is the payload's own time
        first = next(m for _, ch, m in reader.iter_messages(topics=[keys.mocap_pose_key(3)]))
        assert first.publish_time == int(100.0 * 1e9)


def test_schema_table_covers_the_key_space():
    assert schema_for(keys.cell_setpoint_key(4))[0] == "atugv.CellSetpoint"
    assert schema_for(keys.agent_state_key(4))[0] == "atugv.AgentState"
    assert schema_for(keys.ELBOW_SETPOINTS)[0] == "atugv.ElbowSetpoints"
    assert schema_for(keys.ELBOW_STATE)[0] == "atugv.ElbowState"
    with pytest.raises(BadInput, match="file not found"):
        read_runlog("/nonexistent/x.mcap")


def _tracks(offset, corridor, cells=(1, 2)):
    """Straight-line plan of two cells 1 m apart along x; actual = desired + offset."""
    plan_t = np.linspace(0.0, 2.0, 101)
    plan_p = {c: np.stack([plan_t * 0.5, np.full_like(plan_t, float(k))], axis=1) for k, c in enumerate(cells)}
    t_start = 1000.0
    at = {c: t_start + np.linspace(-0.5, 2.5, 301) for c in cells}
    ap = {}
    for c in cells:
        tau = np.clip(at[c] - t_start, 0.0, 2.0)
        ap[c] = np.stack([tau * 0.5, np.full_like(tau, float(cells.index(c)))], axis=1) + np.asarray(offset[c])
    return Tracks(t_start, 2.0, at, ap, plan_t, plan_p, (1,), 0.2, corridor)


def test_track_report_numbers():
    box = (((-1.0, -1.0), (3.0, -1.0), (3.0, 1.5), (-1.0, 1.5)),)
    tr = _tracks({1: (0.03, 0.0), 2: (0.0, -0.04)}, box)
    rep = track_report(tr, tr.t_start + 2.5)
    e = {x.cell: x for x in rep.errors}
    assert e[1].max == pytest.approx(0.03) and e[1].rms == pytest.approx(0.03) and e[1].powered
    assert e[2].max == pytest.approx(0.04) and not e[2].powered
    assert e[1].samples == 201  # mocap samples inside [t_start, t_start + duration]
    assert rep.min_pair_distance == pytest.approx(np.hypot(0.03, 0.96))
    assert rep.min_pair == (1, 2)
    # cell 2 at y = 0.96 under the wall y = 1.5: clearance 0.54 - r
    assert rep.min_wall_clearance == pytest.approx(1.5 - 0.96 - 0.2)
    assert rep.min_wall_cell == 2
    assert "min wall clearance" in rep.table()


def test_wall_contact_is_negative_clearance(tmp_path):
    box = (((-1.0, -1.0), (3.0, -1.0), (3.0, 1.1), (-1.0, 1.1)),)
    tr = _tracks({1: (0.0, 0.0), 2: (0.0, 0.0)}, box)
    rep = track_report(tr, tr.t_start + 2.5)
    assert rep.min_wall_clearance == pytest.approx(1.1 - 1.0 - 0.2)
    assert rep.min_wall_clearance < 0
    png = plot_tracks(tr, tmp_path / "t.png").read_bytes()
    assert png[:4] == b"\x89PNG"


class _Args:
    scenario = "paper_simulation"
    out = None
    method = "linear"


def test_demo_settings_defaults_and_errors():
    s = settings_from_args(_Args())
    assert s.scenario.name == "paper_simulation.toml" and s.method == "linear"
    assert s.out.parent.name == "runs"
    with pytest.raises(BadInput, match="--method"):
        DemoSettings(scenario=s.scenario, out=s.out, method="magic")
    with pytest.raises(BadInput, match="start_in"):
        DemoSettings(scenario=s.scenario, out=s.out, start_in=-1.0)
    bad = _Args()
    bad.scenario = "nowhere"
    with pytest.raises(BadInput, match="neither a file nor a shipped scenario"):
        settings_from_args(bad)
