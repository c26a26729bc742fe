"""The world as last heard: a corridor update the running plan leaves stops it on its path in
time (or a verified replan takes over, tests/runtime/test_goto.py); one it fits is said and the run goes
on; one that reaches beyond the armed corridor is never routed in. The rig of tests/runtime/test_goto.py
(four-cell simulator in the test process, agents and gateway as processes)."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import shapely
from conftest import wait_until
from test_goto import NOTCHED, REQUEST, VEHICLE, SetpointLog, _box, plan_file, rig  # noqa: F401 (fixtures)

from planner.model.pose import Pose
from runtime import keys
from runtime.streaming.world import CorridorUpdate
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow, pytest.mark.realtime]
NEED = 0.25  # r + clearance of REQUEST's plan (m)


class Track:
    """The simulated cells' true positions every 10 ms while the run lasts."""

    def __init__(self, on_rig) -> None:
        self.rig, self.samples = on_rig, []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "Track":
        self._th.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._th.join()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.samples.append(self.rig.sim.positions())

    def clearance(self, regions) -> float:
        """The smallest signed distance (m) of a cell centre to the boundary of ``regions``."""
        free = shapely.union_all([shapely.Polygon(r["vertices"]) for r in regions])
        pts = np.array([p for s in self.samples for p in s.values()])
        d = shapely.distance(free.boundary, shapely.points(pts))
        return float(np.where(shapely.contains_xy(free, pts[:, 0], pts[:, 1]), d, -d).min())

    def max_x(self) -> float:
        return max(p[0] for s in self.samples for p in s.values())


def assert_within_limits(setpoints) -> None:
    """Every setpoint's speed and acceleration within the vehicle's limits, and the velocity
    between consecutive setpoints changing no faster than a_max (ticks may be skipped when late)."""
    lim = VEHICLE.limits
    sps = sorted(setpoints, key=lambda s: s.t_exec)
    assert len(sps) > 10
    for a, b in itertools.pairwise(sps):
        assert np.hypot(*b.v) <= lim.v_max * (1 + 1e-6), b
        assert np.hypot(*b.a) <= lim.a_max * (1 + 1e-3), b
        dv = float(np.hypot(b.v[0] - a.v[0], b.v[1] - a.v[1]))
        assert dv <= lim.a_max * (b.t_exec - a.t_exec) * 1.05 + 1e-3, (a, b)


def _publish_when_under_way(on_rig, log, plan_id: str, corridor: list) -> None:
    wait_until(lambda: any(s.plan_id == plan_id and s.seq >= 10 for s in log.setpoints), 60, "the plan under way")
    on_rig.hub.put(keys.PLAN_CORRIDOR, CorridorUpdate.from_bytes(json.dumps({"corridor": corridor}).encode()).to_bytes())


def test_a_corridor_update_the_plan_leaves_stops_it_on_its_path_before_it_exit_10(rig, plan_file, tmp_path):  # noqa: F811
    """`atugv stream` without --replan; the room's corner is taken 0.2 s into the run, the plan
    would pass 0.196 m from it at t = 1.43 s (0.25 m needed): the streamer brakes on the planned
    path within the limits, comes to rest before that point, aborts (confirmed) and exits 10."""
    doc = json.loads(plan_file.read_text())
    rig.reset(tmp_path, Pose())
    log = SetpointLog(rig.hub, VEHICLE.powered_ids[0])
    try:
        with Track(rig) as track:
            proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "stream", str(plan_file), *rig.conn()],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            _publish_when_under_way(rig, log, doc["id"], NOTCHED)
            _, err = proc.communicate(timeout=60)
    finally:
        log.close()
    assert proc.returncode == 10, err[-3000:]
    assert f"corridor_stop: plan {doc['id']}" in err and "stopped at rest at t = " in err, err[-3000:]
    assert "abort confirmed by 4 of 4" in err, err[-3000:]
    assert "corridor update 1 checked against plan" in err and "the plan leaves it at t = 1.43 s (cell 2)" in err, err
    stopped_at = float(err.split("stopped at rest at t = ")[1].split(" s")[0])
    assert stopped_at <= 1.43
    assert_within_limits(log.setpoints)  # braking on the path within the limits
    final = max(log.setpoints, key=lambda s: s.t_exec)
    assert final.last and final.v == (0.0, 0.0)
    assert track.clearance(NOTCHED) >= NEED - 0.03, track.clearance(NOTCHED)  # tracking error ~2 cm


def test_a_corridor_update_the_plan_fits_is_said_and_the_run_completes(rig, plan_file, tmp_path):  # noqa: F811
    from planner.documents.plan_document import read_plan
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.streamer import Streamer

    doc = read_plan(plan_file)
    rig.reset(tmp_path, Pose())
    log = SetpointLog(rig.hub, VEHICLE.powered_ids[0])
    box: dict = {}
    try:
        with open_session(peer_settings(connect=[rig.endpoint])) as s2:
            streamer = Streamer(s2, doc, StreamSettings(start_in=0.5, alive_timeout=5.0, lead=0.1))
            th = threading.Thread(target=lambda: box.setdefault("result", streamer.run()))
            th.start()
            _publish_when_under_way(rig, log, doc.id, [_box(-2.2, 2.2, -2.2, 2.2)])
            th.join(60)
            assert not th.is_alive()
    finally:
        log.close()
    result = box["result"]
    assert result.outcome is StreamOutcome.COMPLETED, result
    assert [c["fits"] for c in result.corridors] == [True] and result.corridors[0]["beyond_armed"] is None
    assert result.replans == ()


def test_a_wider_corridor_update_is_never_routed_in(rig, plan_file, tmp_path):  # noqa: F811
    """Issue 21: a corridor out to x = 10 m in a +-2.5 m room (and cutting the running plan)
    with --replan and a 3 s lead: refused for re-routing (named), the plan stops before its exit
    instead, and no cell ever leaves the armed corridor."""
    from planner.documents.plan_document import read_plan
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.replanning import ReplanSettings
    from runtime.streaming.streamer import Streamer

    doc = read_plan(plan_file)
    rig.reset(tmp_path, Pose())
    forged = [NOTCHED[0], _box(-2.2, 10.0, -0.3, 2.2)]
    log = SetpointLog(rig.hub, VEHICLE.powered_ids[0])
    box: dict = {}
    try:
        with Track(rig) as track, open_session(peer_settings(connect=[rig.endpoint])) as s2:
            streamer = Streamer(s2, doc, StreamSettings(start_in=0.5, alive_timeout=5.0, lead=0.1,
                                                        replan=ReplanSettings(lead_s=3.0, nice=0)))
            th = threading.Thread(target=lambda: box.setdefault("result", streamer.run()))
            th.start()
            _publish_when_under_way(rig, log, doc.id, forged)
            th.join(60)
            assert not th.is_alive()
    finally:
        log.close()
    result = box["result"]
    assert result.outcome is StreamOutcome.CORRIDOR_STOP, result
    assert "refused for replanning" in result.message and "outside the corridor the plan was armed with" in result.message
    assert not [r for r in result.replans if r["outcome"] == "switched"]
    assert result.corridors[0]["beyond_armed"] is not None
    assert track.max_x() < 2.5 - NEED + 0.03
    assert REQUEST["corridor"][0]["vertices"][1][0] == 2.5  # the armed room's edge
