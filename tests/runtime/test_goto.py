"""Plan from the measured state: start = "current" in the service, ``atugv sim --reset`` and
``atugv goto``, with real processes on loopback.

The rig (module scope): a listening peer session (the "hub") holding the simulator of the
four-cell vehicle (no gateway: its own servos track the elbow setpoints) and the planner
service (one worker); one ``atugv agent`` per powered cell as child processes. ``atugv goto``,
``atugv sim --reset`` and ``atugv stream`` run as subprocesses connected to the hub.
Measured-state checks without the simulator use a second session pair and hand-made poses.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
from conftest import free_port, wait_until

from planner.api import Planner
from planner.errors import BadInput
from planner.model.pose import Pose, pose_elbow_angles, pose_positions
from planner.model.vehicle import load_vehicle
from planner.request.parse import request_from_table
from planner.verification import verify_document
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.demo import SERVO_MAP, Children, Readiness
from runtime.service.server import PlannerService, ServiceSettings
from runtime.simulator.sim import Simulator
from runtime.vehicle.agent import AgentState, encode_mocap_pose
from runtime.vehicle.homing import ElbowWatch, home_elbows
from runtime.vehicle.measured_state import MeasureSettings, MocapCache, NoMeasuredState, measure_start
from runtime.wire import Mode, PlanQuery
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow, pytest.mark.realtime]

VEHICLE = load_vehicle("four_cell")
BOX = [{"vertices": [[-2.5, -2.5], [2.5, -2.5], [2.5, 2.5], [-2.5, 2.5]]}]
REQUEST = {
    "vehicle": "four_cell",
    "goal": {"lambda1": 0.95, "lambda2": 0.9, "sigma_r": 0.1, "sigma_d": 0.0, "d": [0.6, 0.3]},
    "objective": {"minimize": "effort", "duration": 5.0},
    "corridor": BOX,
}
DISPLACED = Pose(0.95, 0.85, 0.6, 0.2, (-0.9, 0.7))  # where a test leaves the vehicle before a goto


def cli(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "atugv_cli", *argv], capture_output=True, text=True, timeout=timeout)


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.stack = ExitStack()
        self.hub = self.stack.enter_context(open_session(peer_settings(listen=[self.endpoint])))
        self.sim = self.stack.enter_context(Simulator(self.hub, VEHICLE))
        self.service = self.stack.enter_context(PlannerService(self.hub, ServiceSettings(archive=":memory:", workers=1)))
        self.children = Children(tmp / "logs")
        self.stack.callback(self.children.stop, None, 5.0)
        ready = Readiness(self.hub)
        self.stack.callback(ready.close)
        for c in VEHICLE.powered_ids:
            self.children.spawn(f"agent{c}", ["agent", "--cell", str(c), "--vehicle", "four_cell", "--connect", self.endpoint])
        self.children.spawn("gateway", ["gateway", "--emulate", "--map", str(SERVO_MAP), "--vehicle", "four_cell",
                                        "--connect", self.endpoint])
        need = {keys.alive_agent_key(c) for c in VEHICLE.powered_ids} | {keys.ALIVE_GATEWAY}
        ready.wait(lambda r: need <= r.alive, 60, self.children, "agents")

    def conn(self) -> list[str]:
        return ["--connect", self.endpoint]

    def distance_to(self, pose: Pose, cells=VEHICLE.ids) -> float:
        want = pose_positions(VEHICLE, pose)
        have = self.sim.positions()
        return max(math.dist(want[c], have[c]) for c in cells)

    def reset(self, tmp: Path, pose: Pose, *, home: bool = True) -> None:
        """``atugv sim --reset`` to ``pose``; with ``home``, the elbows homed to its shape too
        (the simulator places the unpowered cells from the gateway's measured elbows)."""
        proc = cli("sim", "--reset", str(write_pose(tmp / "reset.json", pose)), *self.conn())
        assert proc.returncode == 0, proc.stderr
        if home:
            with ElbowWatch(self.hub) as elbows:
                assert home_elbows(self.hub, pose_elbow_angles(VEHICLE, pose), elbows.latest, label="test")
            wait_until(lambda: self.distance_to(pose) < 0.02, 10, "the elbows at the pose's shape")
            with MocapCache(self.hub) as cache:
                wait_until(lambda: self._measurable(cache), 10, "the vehicle measurable at rest")

    @staticmethod
    def _measurable(cache) -> bool:
        try:
            measure_start(cache, VEHICLE, MeasureSettings(wait_s=0.5))
        except BadInput:
            return False
        return True


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """The rig's hub, simulator and the tests' in-process streamers run in the class `atugv sim`
    and `atugv stream` take (runtime.priority: SCHED_RR where allowed), as on the rig itself."""
    from runtime.priority import PrioritySettings, role

    d = PrioritySettings()
    with role(d.realtime_priority, d.realtime_nice):
        r = Rig(tmp_path_factory.mktemp("goto"))
        try:
            yield r
        finally:
            r.stack.close()


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory) -> Path:
    doc = Planner().plan(REQUEST, method="linear").plan
    doc["verification"] = verify_document(doc, request_from_table(REQUEST)).to_dict()
    assert doc["verification"]["passed"]
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    path.write_text(json.dumps(doc))
    return path


def write_pose(path: Path, pose: Pose) -> Path:
    path.write_text(json.dumps(pose.to_dict()))
    return path


def test_sim_reset_command_moves_the_vehicle_and_refuses_a_bad_pose(rig, tmp_path):
    proc = cli("sim", "--reset", str(write_pose(tmp_path / "pose.json", DISPLACED)), *rig.conn())
    assert proc.returncode == 0, proc.stderr
    assert "elbows: gateway" in proc.stderr  # a gateway is alive: its measured angles place cell 4
    assert rig.distance_to(DISPLACED, VEHICLE.powered_ids) < 0.01  # the robots' process noise only
    (tmp_path / "bad.json").write_text(json.dumps({"lambda1": -1.0}))
    proc = cli("sim", "--reset", str(tmp_path / "bad.json"), *rig.conn())
    assert proc.returncode == 2 and "lambda1: expected float > 0.0, got -1.0" in proc.stderr, proc.stderr
    (tmp_path / "stretched.json").write_text(json.dumps({"lambda1": 1.2}))  # beyond the arms' reach
    proc = cli("sim", "--reset", str(tmp_path / "stretched.json"), *rig.conn())
    assert proc.returncode == 2 and "pose.lambda1: 1.2 outside the strain bounds" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_service_plans_from_the_current_pose(rig, tmp_path):
    rig.reset(tmp_path, DISPLACED)
    with open_session(peer_settings(connect=[rig.endpoint])) as client:
        assert wait_for_service(client, 10)
        plan = request_plan(client, PlanQuery({**REQUEST, "start": "current"}, "linear", 50.0), timeout=60)
        start = plan["request"]["start"]
        fitted = Pose(start["lambda1"], start["lambda2"], start["sigma_r"], start["sigma_d"], tuple(start["d"]))
        want, got = pose_positions(VEHICLE, DISPLACED), pose_positions(VEHICLE, fitted)
        assert max(math.dist(want[c], got[c]) for c in VEHICLE.ids) < 0.01  # mocap noise is ~1 mm
        assert plan["verification"]["passed"]
        # issue 21: at rest in the reference shape (lambda_max = 1) the fit's strain is just above 1:
        # clipped within the fit's tolerance (refused 13 of 13 times before)
        rig.reset(tmp_path, Pose())
        for _ in range(5):
            plan = request_plan(client, PlanQuery({**REQUEST, "start": "current"}, "linear", 50.0), timeout=60)
            start = plan["request"]["start"]
            assert start["lambda1"] <= 1.0 and start["lambda2"] <= 1.0
            fitted = Pose(start["lambda1"], start["lambda2"], start["sigma_r"], start["sigma_d"], tuple(start["d"]))
            want, got = pose_positions(VEHICLE, Pose()), pose_positions(VEHICLE, fitted)
            assert max(math.dist(want[c], got[c]) for c in VEHICLE.ids) < 0.01
        # a vehicle the rig does not have: its cells 5-7 have no motion capture
        with pytest.raises(BadInput, match=r'start = "current": cell 5: no motion capture on atugv/mocap/cell/5'):
            request_plan(client, PlanQuery({**REQUEST, "vehicle": "seven_cell", "start": "current",
                                            "goal": {"d": [0.5, 0.0]}}, "linear", 50.0), timeout=30)


def test_goto_brings_the_vehicle_to_a_plans_start_then_the_plan_runs(rig, plan_file, tmp_path):
    # the robots moved away; the elbows still where they were (goto homes them first)
    rig.reset(tmp_path, DISPLACED, home=False)
    # from there the plan's pre-flight refuses: the vehicle is not at its start
    proc = cli("check", str(plan_file), *rig.conn())
    assert proc.returncode == 2 and "from the plan's start" in proc.stderr, proc.stderr
    proc = cli("goto", str(plan_file), "--method", "linear", "-o", str(tmp_path / "goto.json"), *rig.conn())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "completed" in proc.stderr
    goto_plan = json.loads((tmp_path / "goto.json").read_text())
    assert goto_plan["verification"]["passed"]
    wait_until(lambda: rig.distance_to(Pose()) < 0.05, 10, "the vehicle at the plan's start")
    # already there: nothing planned, nothing streamed
    proc = cli("goto", str(plan_file), "--method", "linear", *rig.conn())
    assert proc.returncode == 0 and "already there" in proc.stderr, proc.stderr
    proc = cli("stream", str(plan_file), *rig.conn())
    assert proc.returncode == 0 and "completed" in proc.stderr, proc.stderr[-3000:]


def test_sim_reset_is_answered_every_time_and_the_vehicle_is_there(rig, tmp_path):
    """Issue 20: with the simulator running, ``atugv sim --reset`` got "no reply" once in 3 tries
    (a fresh session did not know the simulator's queryable yet) and once exited 0 while the
    next stream still saw a cell where the abort had left it. Every reset is answered, each one
    right after the other, and when it exits 0 the robots are at the pose."""
    poses = [DISPLACED, Pose(), Pose(0.9, 0.95, -0.4, 0.3, (0.8, -0.6))] * 3
    for k, pose in enumerate(poses):
        proc = cli("sim", "--reset", str(write_pose(tmp_path / f"pose{k}.json", pose)), *rig.conn())
        assert proc.returncode == 0, (k, proc.stderr)
        assert "elbows: gateway), measured there after" in proc.stderr, proc.stderr
        assert rig.distance_to(pose, VEHICLE.powered_ids) < 1e-6, k  # exactly there: a stopped robot does not creep
    # nobody simulating: exit 4 naming the simulator (not the planner service)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[endpoint])):
        proc = cli("sim", "--reset", "door", "--connect", endpoint)
    assert proc.returncode == 4, proc.stderr
    assert ("simulator: no reset queryable (atugv/sim/reset) seen within 5 s (is `atugv sim` running and reachable?)"
            in proc.stderr), proc.stderr


def test_a_goto_that_fails_leaves_nothing_armed(rig, tmp_path):
    """Issue 20: after a failed goto the gateway stayed armed (plan home-goto). A goto that
    homed the elbows and then fails (here: the planner refuses, the corridor does not hold
    the vehicle) disarms: agents aborted and gateway in estop, both with the reason."""
    from runtime.wire import GatewayStatus

    with ElbowWatch(rig.hub) as elbows:  # elbows away from DISPLACED's shape: the goto will home them
        assert home_elbows(rig.hub, pose_elbow_angles(VEHICLE, Pose(0.8, 0.8, 0.0, 0.0, (0.0, 0.0))), elbows.latest, label="test")
    rig.reset(tmp_path, DISPLACED, home=False)
    corridor = tmp_path / "corridor.json"
    corridor.write_text(json.dumps({**{k: v for k, v in REQUEST.items() if k != "goal"},
                                    "corridor": [{"vertices": [[0.4, 0.4], [2.2, 0.4], [2.2, 2.2], [0.4, 2.2]]}]}))
    target = write_pose(tmp_path / "target.json", Pose(1.0, 1.0, 0.0, 0.0, (1.3, 1.3)))
    states: dict[int, AgentState] = {}
    gateway: list = []

    def on_state(sample):
        st = AgentState.from_bytes(sample.payload.to_bytes())
        states[st.cell] = st

    subs = [rig.hub.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", on_state),
            rig.hub.declare_subscriber(keys.GATEWAY_STATUS, lambda s: gateway.append(GatewayStatus.from_bytes(s.payload.to_bytes())))]
    try:
        proc = cli("goto", str(target), "--corridor", str(corridor), *rig.conn())  # ocp: checks the start first
        assert proc.returncode == 2, proc.stderr
        assert "atugv goto: error: start: cell" in proc.stderr and "is outside corridor[0]" in proc.stderr, proc.stderr
        assert "atugv goto: plan home-goto disarmed, abort confirmed by 4 of 4" in proc.stderr, proc.stderr  # 3 agents, gateway
        assert "atugv goto failed: start: cell" in proc.stderr.split("disarmed, abort confirmed", 1)[1], proc.stderr
        wait_until(lambda: all(c in states and states[c].mode is Mode.ABORTED for c in VEHICLE.powered_ids), 10,
                   "every agent aborted")
        assert all("atugv goto failed: start: cell" in (states[c].abort_reason or "") for c in VEHICLE.powered_ids)
        wait_until(lambda: gateway and gateway[-1].state.value == "estop", 10, "the gateway in estop")
        assert "atugv goto failed: start: cell" in gateway[-1].message
    finally:
        for sub in subs:
            sub.undeclare()


def test_goto_to_a_pose_needs_a_corridor_and_stays_in_it(rig, tmp_path):
    pose = write_pose(tmp_path / "pose.json", Pose(1.0, 1.0, 0.0, 0.0, (0.3, -0.2)))
    proc = cli("goto", str(pose), *rig.conn())
    assert proc.returncode == 2 and "--corridor: required when TARGET" in proc.stderr, proc.stderr
    outside = write_pose(tmp_path / "far.json", Pose(1.0, 1.0, 0.0, 0.0, (30.0, 0.0)))
    corridor = tmp_path / "corridor.json"
    corridor.write_text(json.dumps({k: v for k, v in REQUEST.items() if k != "goal"}))
    proc = cli("goto", str(outside), "--corridor", str(corridor), "--method", "linear", *rig.conn())
    assert proc.returncode == 2 and "target: cell 1 at (29.500, -0.289) m is not inside any corridor region" in proc.stderr, proc.stderr


def test_time_scaling_slows_the_plan_for_a_slowed_robot_and_completes(rig, plan_file, tmp_path):
    """Robot 2 at 0.4 x its command: with time scaling the plan's clock slows down and the run
    completes; every setpoint stays within the agents' limits (none refused)."""
    from planner.documents.plan_document import read_plan
    from runtime.simulator.models import SimSettings
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.streamer import Streamer
    from runtime.streaming.time_scaling import ScalingSettings

    doc = read_plan(plan_file)
    rig.reset(tmp_path, Pose())  # the plan's start, elbows homed
    refused = []
    errors = []

    def on_state(sample):
        st = AgentState.from_bytes(sample.payload.to_bytes())
        if st.plan_id == doc.id:
            refused.append(st.refused)
            if st.error is not None:
                errors.append(st.error)

    sub = rig.hub.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", on_state)
    rig.sim.settings = SimSettings(speed_factors=((2, 0.4),))
    try:
        with open_session(peer_settings(connect=[rig.endpoint])) as s2:
            streamer = Streamer(s2, doc, StreamSettings(start_in=0.5, alive_timeout=5.0, scaling=ScalingSettings(),
                                                              lead=0.1))  # in-process beside the simulator
            result = streamer.run()
    finally:
        rig.sim.settings = SimSettings()
        sub.undeclare()
    assert result.outcome is StreamOutcome.COMPLETED, result
    assert result.message.startswith("time scaled: slowest clock rate 0."), result.message
    assert result.published > len(doc.samples.t)  # more ticks than the plan's samples: the clock slowed
    assert errors and max(errors) < 0.5  # never near the agents' cut-off
    assert refused and max(refused) == 0


# --- the measured state without the simulator --------------------------------------------


class FakeMocap:
    """Publishes the four-cell vehicle's poses at 100 Hz from ``positions()``."""

    def __init__(self, session, positions) -> None:
        self.positions = positions
        self.pubs = {c: session.declare_publisher(keys.mocap_pose_key(c)) for c in VEHICLE.ids}
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join()
        for p in self.pubs.values():
            p.undeclare()

    def _run(self):
        while not self._stop.wait(0.01):
            for c, (x, y) in self.positions().items():
                self.pubs[c].put(encode_mocap_pose(time.time(), x, y, 0.0))


@pytest.fixture
def pair():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[endpoint])) as a, open_session(peer_settings(connect=[endpoint])) as b:
        yield a, b


def _cells(moved=None, drop=None, drift=None):
    base = pose_positions(VEHICLE, Pose(1.0, 1.0, 0.2, 0.0, (0.5, 0.5)))
    t0 = time.monotonic()

    def positions():
        out = dict(base)
        if moved is not None:
            out[moved] = (out[moved][0] + 0.2, out[moved][1])
        if drift is not None:
            out[drift] = (out[drift][0] + 0.5 * (time.monotonic() - t0), out[drift][1])
        if drop is not None:
            out.pop(drop)
        return out
    return positions


@pytest.mark.parametrize("kind, match", [
    ("ok", None),
    ("moved", r"cell 4: 0\.1\d\d m from the best affine fit"),
    ("drop", r"cell 3: no motion capture on atugv/mocap/cell/3 within 2\.\d s"),  # 0.5 s + what the window lacked
    ("drift", r"cell 2: moving at 0\.[45]\d\d m/s over the last [12]\.\d\d s \(at rest: <= 0\.005 m/s \+ 5 standard errors = "
              r"0\.00\d m/s; noise 1\.0 mm\); planning from the current state needs the vehicle stopped"),
])
def test_measure_start_refuses_naming_the_cell(pair, kind, match):
    a, b = pair
    positions = _cells(moved=4 if kind == "moved" else None, drop=3 if kind == "drop" else None,
                       drift=2 if kind == "drift" else None)
    with MocapCache(b) as cache, FakeMocap(a, positions):
        wait_until(lambda: cache.latest(), 10, "first poses")
        settings = MeasureSettings(wait_s=0.5)
        if match is None:
            fit = measure_start(cache, VEHICLE, settings)
            assert fit.worst[1] < 1e-6 and fit.pose.d == pytest.approx((0.5, 0.5))
        else:
            with pytest.raises(BadInput, match=match) as err:
                measure_start(cache, VEHICLE, settings)
            assert isinstance(err.value, (NoMeasuredState, BadInput))


# --- replanning while moving (runtime.streaming.replanning) ------------------------------------------

# The switch this far ahead, the solver process not niced: under two busy loops a niced solver
# process got so little CPU that a replan was late at a 1 s lead (these tests are about the
# switch, not the priority; the 5 s plan leaves room for a switch 2 s after a trigger)
REPLAN_LEAD_S = 2.0


def _box(x0: float, x1: float, y0: float, y1: float) -> dict:
    return {"vertices": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]}


# The room with its bottom-right corner taken (x > 0.85, y < -0.3): start and goal fit (in the
# first and the last region), the plan of REQUEST does not: cell 2 cuts the corner (0.196 m from
# it, 0.25 m needed) at t = 1.43 s (linear plan, 4.46 s) or t = 2.81 s (the 10 s plan below).
NOTCHED = [_box(-2.2, 0.85, -2.2, 2.2), _box(-2.2, 2.2, -0.3, 2.2)]
SLOW_DURATION_S = 10.0  # REQUEST's motion in 10 s (convex planner): time for a replan under load


@pytest.fixture(scope="module")
def slow_plan_file(tmp_path_factory) -> Path:
    request = {**REQUEST, "objective": {"minimize": "effort", "duration": SLOW_DURATION_S}}
    doc = Planner().plan(request).plan
    doc["verification"] = verify_document(doc, request_from_table(request)).to_dict()
    assert doc["verification"]["passed"]
    path = tmp_path_factory.mktemp("slow_plan") / "plan.json"
    path.write_text(json.dumps(doc))
    return path


class SetpointLog:
    """Every setpoint of powered cell ``cell`` and every agent state heard on the hub."""

    def __init__(self, session, cell: int) -> None:
        from runtime.wire import CellSetpoint

        self.setpoints: list = []
        self.states: list = []
        self._subs = [
            session.declare_subscriber(keys.cell_setpoint_key(cell),
                                       lambda s: self.setpoints.append(CellSetpoint.from_bytes(s.payload.to_bytes()))),
            session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*",
                                       lambda s: self.states.append(AgentState.from_bytes(s.payload.to_bytes()))),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def assert_continuous(self, v_max: float, a_max: float, dt: float, skipped: int) -> tuple[str, ...]:
        """Setpoints in t_exec order: no gap but the ticks the streamer reports it skipped
        (``skipped``: late on a loaded machine, never sent late), no position jump beyond the
        limits' reach over the gap, speeds within v_max; the plan ids in the order they were followed."""
        sps = sorted(self.setpoints, key=lambda s: s.t_exec)
        assert len(sps) > 10
        missing = 0
        for a, b in itertools.pairwise(sps):
            gap = b.t_exec - a.t_exec
            missing += max(0, round(gap / dt) - 1)
            assert missing <= skipped, f"a {gap:.3f} s gap in the setpoints at plan {b.plan_id} seq {b.seq} " \
                                       f"({missing} ticks missing so far, the streamer skipped {skipped})"
            jump = math.dist(b.p, a.p)
            assert jump <= v_max * gap * 1.05 + 1e-6, f"position jump {jump:.4f} m at plan {b.plan_id} seq {b.seq}"
            assert math.hypot(*b.v) <= v_max * (1 + 1e-6)
            assert math.dist(b.v, a.v) <= a_max * gap * 1.05 + 1e-3, f"velocity jump at plan {b.plan_id} seq {b.seq}"
        ids: list[str] = []
        for s in sps:
            if not ids or ids[-1] != s.plan_id:
                ids.append(s.plan_id)
        return tuple(ids)


def assert_never_stopped(states) -> None:
    """Per cell, every agent state from its first ``tracking`` to its last is ``tracking``:
    nothing stopped during the run, across the switch included (what follows the last tracking state,
    ``done`` or, when the final sample came late on a loaded machine, ``deadman``, is after it)."""
    for cell in sorted({s.cell for s in states}):
        mine = [s for s in states if s.cell == cell]
        tracking = [i for i, s in enumerate(mine) if s.mode is Mode.TRACKING]
        assert tracking, (cell, [s.mode.value for s in mine])
        stops = [(s.mode.value, s.plan_id, s.seq) for s in mine[tracking[0]:tracking[-1] + 1] if s.mode is not Mode.TRACKING]
        assert not stops, (cell, stops[:5])


def test_a_new_corridor_replans_and_switches_without_a_stop(rig, slow_plan_file, tmp_path):
    """A corridor published on keys.PLAN_CORRIDOR mid-run: the streamer replans in it from the
    running plan's state, switches (Arm.replaces) and completes; the setpoints stay continuous
    in position and velocity across the switch and the agents never stop (TRACKING throughout)."""
    from planner.documents.plan_document import read_plan
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.replanning import ReplanSettings
    from runtime.streaming.streamer import Streamer
    from runtime.streaming.world import CorridorUpdate

    doc = read_plan(slow_plan_file)
    rig.reset(tmp_path, Pose())
    smaller = NOTCHED  # the running plan leaves it at t = 2.81 s (cell 2 cuts the notch's corner)
    log = SetpointLog(rig.hub, VEHICLE.powered_ids[0])
    box: dict = {}
    try:
        with open_session(peer_settings(connect=[rig.endpoint])) as s2:
            streamer = Streamer(s2, doc, StreamSettings(start_in=0.5, alive_timeout=5.0, lead=0.1,
                                                        replan=ReplanSettings(lead_s=REPLAN_LEAD_S, nice=0)))
            th = threading.Thread(target=lambda: box.setdefault("result", streamer.run()))
            th.start()
            wait_until(lambda: any(s.plan_id == doc.id and s.seq >= 10 for s in log.setpoints), 30, "the plan under way")
            rig.hub.put(keys.PLAN_CORRIDOR, CorridorUpdate.from_bytes(json.dumps({"corridor": smaller}).encode()).to_bytes())
            th.join(60)
            assert not th.is_alive()
    finally:
        log.close()
    result = box["result"]
    last = result.replans[-1] if result.replans else None
    if (result.outcome is StreamOutcome.CORRIDOR_STOP and last is not None and last["outcome"] == "failed"
            and "before braking must begin, a replan takes" in last["message"]
            and not any(r["outcome"] == "switched" for r in result.replans)):
        # this machine, under its present load, replans slower than the time left before braking
        # (measured by the streamer: its warm-up solves and any attempt that ran out of time), so
        # it stopped safely instead of trying again: the stop is what tests/runtime/test_corridor_updates.py
        # checks; the switch cannot be shown here
        assert "leaves the corridor update" in result.message, result.message
        pytest.skip(f"the machine is too loaded to replan in time here: {last['message']}")
    assert result.outcome is StreamOutcome.COMPLETED, result
    switched = [r for r in result.replans if r["outcome"] == "switched"]
    assert len(switched) == 1 and switched[0]["reason"] == "new corridor", result.replans
    new_id = switched[0]["plan_id"]
    assert streamer.document.id == new_id and [set(r.vertices) for r in streamer.document.corridor] == [
        {tuple(v) for v in region["vertices"]} for region in smaller]
    assert [c["fits"] for c in result.corridors] == [False, True]  # the running plan, then the replan, checked
    # the replan is in the service's archive (verified there again): `atugv check <new id>` finds it
    from planner.documents.plan_document import PlanDocument
    from runtime.client import fetch_plan_bytes

    assert switched[0]["archived"] == "archived", switched[0]
    assert PlanDocument.from_json(fetch_plan_bytes(rig.hub, new_id)).to_dict() == streamer.document.to_dict()
    lim = VEHICLE.limits
    assert log.assert_continuous(lim.v_max, lim.a_max, 1 / doc.samples.rate_hz, result.skipped) == (doc.id, new_id)
    assert_never_stopped([s for s in log.states if s.plan_id in (doc.id, new_id)])


@pytest.mark.parametrize("measured", [False, True], ids=["from-plan", "measured-offset"])
def test_a_tracking_error_replans_without_a_stop(rig, plan_file, tmp_path, measured):
    """Robot 2 at 0.4 x its command: its tracking error passes 5 cm and the streamer replans,
    switching at least once; the run completes and the agents never stop. From the running
    plan the setpoints stay continuous; from the measured pose they move toward the vehicle,
    by no more than the error that triggered the replan (plus one period's travel)."""
    from planner.documents.plan_document import read_plan
    from runtime.simulator.models import SimSettings
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.replanning import ReplanSettings
    from runtime.streaming.streamer import Streamer

    doc = read_plan(plan_file)
    rig.reset(tmp_path, Pose())
    log = SetpointLog(rig.hub, 2)
    rig.sim.settings = SimSettings(speed_factors=((2, 0.4),))
    try:
        with open_session(peer_settings(connect=[rig.endpoint])) as s2:
            streamer = Streamer(s2, doc, StreamSettings(start_in=0.5, alive_timeout=5.0, lead=0.1, replan=ReplanSettings(
                error_m=0.05, lead_s=REPLAN_LEAD_S, nice=0, measured_offset=measured)))
            result = streamer.run()
    finally:
        rig.sim.settings = SimSettings()
        log.close()
    assert result.outcome is StreamOutcome.COMPLETED, result
    switched = [r for r in result.replans if r["outcome"] == "switched"]
    assert switched and all(r["reason"].startswith("tracking error") for r in switched), result.replans
    lim, dt = VEHICLE.limits, 1 / doc.samples.rate_hz
    if not measured:
        ids = log.assert_continuous(lim.v_max, lim.a_max, dt, result.skipped)
        assert ids == (doc.id, *(r["plan_id"] for r in switched))
    else:
        sps = sorted(log.setpoints, key=lambda s: s.t_exec)
        worst = max(float(r["reason"].split()[2]) for r in switched)  # "tracking error 0.061 m > 0.05 m"
        jumps = [math.dist(a.p, b.p) for a, b in itertools.pairwise(sps) if a.plan_id != b.plan_id]
        assert len(jumps) == len(switched) and max(jumps) <= worst + lim.v_max * dt * 2, (jumps, worst)
    mine = [s for s in log.states if s.cell == 2 and s.plan_id in {doc.id, *(r["plan_id"] for r in switched)}]
    assert_never_stopped(mine)
    errors = [s.error for s in mine if s.error is not None]
    assert errors and max(errors) < 0.5
