"""Closed-loop benchmark: the door with one robot slowed by 30 %, with and without time scaling.

Writes its section ``time-scaling`` of bench/RESULTS.md (``bench/results_md.update_section``).

Rig: a listening peer session holding the simulator of the seven-cell vehicle (in process; 100 Hz
motion capture), four ``atugv agent`` processes and ``atugv gateway --emulate`` (loopback TCP
lines), the door plan (method ocp, solved once in process and verified). Before each run the
simulator is reset to the plan's start and the elbows are homed (``runtime.vehicle.homing``). Runs, one
after the other in the same rig:

- ``nominal``: every robot as commanded, the plan's own timing (the baseline);
- ``slowed``: robot 1 moves at 0.7 x its command (``SimSettings.speed_factors``), the plan's
  own timing;
- ``slowed + scaling``: the same robot, the streamer's time scaling on
  (``StreamSettings(scaling=ScalingSettings())``);
- ``slowed + replan``: the same robot, replanning while moving on (``StreamSettings(replan=
  ReplanSettings())``: a tracking error above 10 cm replans from the measured pose, 1.0 s ahead);
- ``slowed + replan from plan``: the same, the replan starting on the running plan (no offset).

Replanning latency: from the trigger (the replan's submission to the solver process) to the
verified plan ready in the streamer (solve, encode, verify, schedule), per replan.

Reported per run: the stream's outcome, the largest tracking error reported by any agent (m),
the smallest true clearance of a cell from the walls (m, from the simulator's positions against
the corridor's union, cell radius subtracted) and of two cells from each other (m), the run's
time against the plan's duration, and the clock's slowest rate.

Usage: ``python bench/scaling_bench.py [--no-write]``.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402
from results_md import update_section  # noqa: E402
from shapely.geometry import Point, Polygon  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

from planner.api import Planner  # noqa: E402
from planner.request.parse import load_request  # noqa: E402
from planner.verification import verify_document  # noqa: E402
from runtime import keys  # noqa: E402
from runtime.demo import SERVO_MAP, Children, Readiness  # noqa: E402
from runtime.simulator.models import SimSettings  # noqa: E402
from runtime.simulator.sim import Simulator  # noqa: E402
from runtime.streaming.replanning import ReplanSettings  # noqa: E402
from runtime.streaming.streamer import Streamer, StreamSettings  # noqa: E402
from runtime.streaming.time_scaling import ScalingSettings  # noqa: E402
from runtime.vehicle.homing import ElbowWatch, home_elbows  # noqa: E402
from runtime.wire import AgentState, GatewayState, GatewayStatus  # noqa: E402
from runtime.zenoh_bridge import open_session, peer_settings  # noqa: E402

DOOR = ROOT / "configs" / "scenarios" / "door.toml"
SLOW = ((1, 0.7),)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """Largest reported tracking error; smallest wall clearance and pair distance (true positions)."""

    def __init__(self, session, sim: Simulator, corridor, radius: float) -> None:
        self.sim, self.radius = sim, radius
        self.walls = unary_union([Polygon(r["vertices"]) for r in corridor]).boundary
        self.max_error = 0.0
        self.min_wall = math.inf
        self.min_pair = math.inf
        self._plan_id = ""
        self._follow_since: float | None = None
        self._stop = threading.Event()
        self._sub = session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", self._on_state)
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def start(self, plan_id: str, follow: bool = False) -> None:
        """Watch the run of ``plan_id``; with ``follow``, of the replans that replace it too
        (any plan reported after now)."""
        self._plan_id = plan_id
        self._follow_since = time.time() if follow else None
        self.max_error, self.min_wall, self.min_pair = 0.0, math.inf, math.inf

    def _on_state(self, sample) -> None:
        try:
            st = AgentState.from_bytes(sample.payload.to_bytes())
        except Exception:
            return
        ours = st.plan_id == self._plan_id or (self._follow_since is not None and st.plan_id and st.t >= self._follow_since)
        if ours and st.error is not None:
            self.max_error = max(self.max_error, st.error)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            if not self._plan_id:
                continue
            pos = self.sim.positions()
            pts = np.array(list(pos.values()))
            d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(len(pts), 1)]
            self.min_pair = min(self.min_pair, float(d.min()) - 2 * self.radius)
            self.min_wall = min(self.min_wall, min(self.walls.distance(Point(p)) for p in pos.values()) - self.radius)

    def close(self) -> None:
        self._stop.set()
        self._th.join()
        self._sub.undeclare()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--only", default=None, help="run only the runs whose name contains this")
    args = ap.parse_args(argv)
    request = load_request(DOOR)
    vehicle = request.vehicle
    plan = Planner().plan(request, method="ocp").plan
    plan["verification"] = verify_document(plan, request).to_dict()
    assert plan["verification"]["passed"]
    start = {int(c): tuple(v[0]) for c, v in plan["samples"]["cells"].items()}
    from planner.documents.plan_document import PlanDocument

    motorized = PlanDocument.of(plan).vehicle.motorized_links
    first_elbows = {k: float(plan["samples"]["elbows"][k][0]) for k in motorized}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rows = []
    with ExitStack() as stack:
        import tempfile

        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="atugv-scaling-")))
        hub = stack.enter_context(open_session(peer_settings(listen=[endpoint])))
        settings = SimSettings()
        sim = stack.enter_context(Simulator(hub, vehicle, start, settings=settings))
        children = Children(tmp / "logs")
        stack.callback(children.stop, None, 5.0)
        ready = Readiness(hub)
        stack.callback(ready.close)
        vfile = tmp / "vehicle.json"
        import json

        vfile.write_text(json.dumps(request.to_dict()["vehicle"]))
        for c in vehicle.powered_ids:
            children.spawn(f"agent{c}", ["agent", "--cell", str(c), "--vehicle", str(vfile), "--connect", endpoint])
        children.spawn("gateway", ["gateway", "--emulate", "--map", str(SERVO_MAP), "--vehicle", vehicle.name,
                                   "--connect", endpoint])
        need = {keys.ALIVE_GATEWAY, *(keys.alive_agent_key(c) for c in vehicle.powered_ids)}
        ready.wait(lambda r: need <= r.alive, 60, children, "agents and gateway")
        gw_ready = threading.Event()

        def on_status(sample) -> None:
            try:
                if GatewayStatus.from_bytes(sample.payload.to_bytes()).state not in (GatewayState.STARTING, GatewayState.FAULT):
                    gw_ready.set()
            except Exception:
                pass

        status_sub = hub.declare_subscriber(keys.GATEWAY_STATUS, on_status)
        assert gw_ready.wait(30), "the gateway's nodes never became ready"
        status_sub.undeclare()
        elbows = stack.enter_context(ElbowWatch(hub))
        watch = Watch(hub, sim, plan["corridor"], vehicle.cell_radius)
        stack.callback(watch.close)
        latencies: list[float] = []
        for name, slow, scaling, replan in (("nominal", (), None, None), ("slowed", SLOW, None, None),
                                            ("slowed + scaling", SLOW, ScalingSettings(), None),
                                            ("slowed + replan", SLOW, None, ReplanSettings()),
                                            ("slowed + replan from plan", SLOW, None, ReplanSettings(measured_offset=False)),
                                            ("nominal + new corridor", (), None, ReplanSettings())):
            if args.only is not None and args.only not in name:
                continue
            sim.settings = SimSettings(speed_factors=())  # at the start at full speed
            sim.reset(start)
            home_elbows(hub, first_elbows, elbows.latest, label=f"bench-{name}", timeout_s=20.0)
            time.sleep(0.5)  # let the unpowered cells settle where the homed elbows put them
            sim.settings = SimSettings(speed_factors=slow)
            with open_session(peer_settings(connect=[endpoint])) as s2:
                streamer = Streamer(s2, plan, StreamSettings(start_in=1.0, alive_timeout=5.0, scaling=scaling, replan=replan))
                watch.start(plan["id"], follow=replan is not None)
                t0 = time.monotonic()
                if name.endswith("new corridor"):  # 3 s into the run: the door narrowed to 2.5 m
                    narrowed = [dict(r) for r in plan["request"]["corridor"]]
                    narrowed[1] = {"vertices": [[-1.25, -4.0], [1.25, -4.0], [1.25, 4.0], [-1.25, 4.0]]}
                    timer = threading.Timer(4.0, hub.put, (keys.PLAN_CORRIDOR, json.dumps({"corridor": narrowed})))
                    timer.start()
                result = streamer.run()
                wall = time.monotonic() - t0 - 1.0
            note = result.message
            if result.replans:
                outcomes = [r["outcome"] for r in result.replans]
                lat = [r["latency_s"] for r in result.replans if r["latency_s"] is not None]
                latencies += lat
                note = (f"{outcomes.count('switched')} replans switched of {len(outcomes)} "
                        f"({', '.join(sorted({o for o in outcomes if o != 'switched'})) or 'none'} otherwise)"
                        + (f"; latency median {np.median(lat):.3f} s, max {max(lat):.3f} s" if lat else ""))
            for r in result.replans:
                print(f"  replan: {r}", flush=True)
            rows.append((name, result.outcome.value, watch.max_error, watch.min_wall, watch.min_pair, wall, note))
            print(f"{name}: {result.outcome.value}, max error {watch.max_error:.3f} m, min wall {watch.min_wall:.3f} m, "
                  f"min pair gap {watch.min_pair:.3f} m, {wall:.1f} s ({note})", flush=True)
            time.sleep(1.0)
    lines = [
        "## Time scaling and replanning with a slowed robot (`bench/scaling_bench.py`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
        f"door plan {plan['id']} ({plan['duration']:.2f} s), seven-cell vehicle in the simulator, 4 agent processes, "
        "emulated gateway; robot 1 at 0.7 x its command in the slowed runs. Errors are the agents' reported "
        "tracking errors; clearances are true (simulator) distances, cell radius subtracted; the plan keeps "
        "5 cm from the walls.",
        "",
        "| run | outcome | max tracking error (m) | min wall clearance (m) | min gap between cells (m) | run time (s) | note |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, outcome, err, wall_c, pair, wall, msg in rows:
        lines.append(f"| {name} | {outcome} | {err:.3f} | {wall_c:.3f} | {pair:.3f} | {wall:.1f} | {msg or '-'} |")
    if latencies:
        q = np.percentile(latencies, [50, 90, 100])
        lines += ["", f"Replanning latency (trigger to verified plan ready in the streamer), {len(latencies)} replans of the "
                  f"door from a moving state (tracking-error replans warm-started from the running plan, the corridor "
                  f"replan cold): median {q[0] * 1000:.0f} ms, p90 {q[1] * 1000:.0f} ms, max {q[2] * 1000:.0f} ms (the "
                  f"switch itself is set {ReplanSettings().lead_s} s ahead of the trigger).",
                  "",
                  "Replanning does not rescue a robot that stays slower than its commands: from the running plan each "
                  "new plan asks it the same speeds; from the measured pose the vehicle with one lagging cell is not "
                  "affine (fits 0.2-0.3 m off, over the 5 cm limit), so no replan starts. Time scaling is the remedy "
                  "there. The new-corridor run narrows the door from 2.6 m to 2.5 m 4 s in; its wall clearance is "
                  "measured against the original walls."]
    if not args.no_write:
        print(update_section("time-scaling", "\n".join(lines)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
