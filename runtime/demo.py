"""``atugv demo [SCENARIO] [-o DIR] [--method ocp|ipopt|linear]``: one whole run on one machine.

The demo opens the listening session (embedded default: a peer on tcp/127.0.0.1:7447) and
starts, as child processes connected to it: the planner service (``atugv serve``), the
simulator (``atugv sim``), one agent per powered cell (``atugv agent``) and, when the vehicle
has unpowered cells, the servo gateway on emulated hardware
(``atugv gateway --emulate``; the simulator then takes the elbow angles the gateway measures).
It waits (events, with a timeout) for the service, agents and gateway liveliness and for the
motion capture of every cell, asks the service for the scenario's plan, moves the elbows to the
plan's start (a short "home" arm, only with a gateway: its emulated servos start at 90 deg),
streams the plan in-process (``runtime.streaming.streamer.Streamer``) while logging every message to MCAP
(``runtime.observe.runlog``), lets the vehicle settle, stops every child (SIGTERM, then SIGKILL after a
timeout) and writes into ``-o/--output`` (default ``runs/<timestamp>/``):

- ``run.mcap`` (opens in Foxglove: the 3D scene, the raw messages; ``runtime.observe.runlog``), ``plan.json``, ``tracks.png`` (desired vs actual paths),
- ``summary.json`` (atomic): tracking errors per cell (max, RMS), min pairwise cell distance,
  min wall clearance, plan id, duration, stream outcome, agent counters,
- ``logs/<child>.log``: each child's output.

With ``--live`` the same scene is served to Foxglove while the demo runs (``runtime.observe.view``,
``ws://127.0.0.1:8765`` or ``--view-port``).

Exit code: 0 when the plan was streamed to completion, 130 on Ctrl-C/SIGTERM (the streamer
publishes an abort), the typed error's code when the service refuses the plan (2, 3, 4) or a
child or readiness fails (4).
"""

from __future__ import annotations

import datetime as _dt
import json
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from planner.atomic import write_json_atomic
from planner.documents.plan_document import PlanDocument
from planner.documents.plan_file import write_plan
from planner.errors import AtugvError, BadInput, SolverFailure
from planner.model.vehicle import CONFIG_DIR
from planner.request.parse import PlanRequest, load_request
from planner.settings import DEFAULT_METHOD, METHODS, PLAN_RATE_HZ
from runtime import keys
from runtime.observe.runlog import RunLogger, read_runlog
from runtime.observe.track_plot import plot_tracks, track_report, tracks_from_log
from runtime.observe.view import ViewSettings
from runtime.simulator.sim import resolve_scenario
from runtime.termination import sleep_unless, stop_on_signals
from runtime.wire import PlanQuery

DEFAULT_SCENARIO = "door"
SERVO_MAP = CONFIG_DIR / "servo_map.toml"


class DemoFailed(SolverFailure):
    """The demo could not run (a child died, something never became ready). Exit code 4."""


@dataclass(frozen=True)
class DemoSettings:
    """What to run: the scenario file, output directory, planning method and rate (Hz), the
    simulator's seed, the stream's start delay (s), how long to log after the plan (s), and the
    timeouts (s) for start-up, planning and stopping children."""

    scenario: Path
    out: Path
    method: str = DEFAULT_METHOD
    rate_hz: float = PLAN_RATE_HZ
    seed: int = 0
    start_in: float = 1.0
    settle_s: float = 1.0
    startup_timeout: float = 60.0
    plan_timeout: float = 300.0
    stop_timeout: float = 5.0
    gateway: bool | None = None  # None: when the vehicle has unpowered cells and the gateway exists
    live: bool = False  # also serve the scene to Foxglove (runtime.observe.view) on 127.0.0.1:live_port
    live_port: int = ViewSettings.port
    emulate: str = "model"  # the gateway's emulated nodes: "model" or "micropython" (the firmware)
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise BadInput(f"--method: '{self.method}' is not one of: {', '.join(METHODS)}")
        if self.emulate not in ("model", "micropython"):
            raise BadInput(f"--emulate: '{self.emulate}' is not one of: model, micropython")
        for name in ("rate_hz", "startup_timeout", "plan_timeout", "stop_timeout"):
            if not getattr(self, name) > 0:
                raise BadInput(f"demo: {name} must be > 0, got {getattr(self, name)}")
        for name in ("start_in", "settle_s"):
            if not getattr(self, name) >= 0:
                raise BadInput(f"demo: {name} must be >= 0 s, got {getattr(self, name)}")


def settings_from_args(args: Any) -> DemoSettings:
    notes: list[str] = []
    scenario = resolve_scenario(getattr(args, "scenario", None) or DEFAULT_SCENARIO)
    method = getattr(args, "method", None) or DEFAULT_METHOD
    out = getattr(args, "out", None)
    if out is None:
        out = Path("runs") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    extra = {k: getattr(args, k) for k in ("seed", "start_in", "settle_s", "live", "live_port", "emulate")
             if getattr(args, k, None) is not None}
    return DemoSettings(scenario=scenario, out=Path(out), method=method, notes=tuple(notes), **extra)


# Children -----------------------------------------------------------------------------------
class Children:
    """Child processes (``python -m atugv_cli ...``), each with its output in ``logs/``."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, Any] = {}
        self.finished: dict[str, dict[str, int]] = {}  # name -> {"pid", "exit_code"} once reaped

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "wb")
        self._logs[name] = log
        proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def check(self) -> None:
        """Raise ``DemoFailed`` naming the first child that has exited."""
        for name, proc in self.procs.items():
            rc = proc.poll()
            if rc is not None:
                raise DemoFailed(f"child '{name}' exited with code {rc}: {self.tail(name)}")

    def tail(self, name: str, n: int = 400) -> str:
        try:
            self._logs[name].flush()
            text = (self.log_dir / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""
        return text[-n:].strip().replace("\n", " | ")

    def stop(self, names: list[str] | None, timeout: float) -> dict[str, int]:
        """SIGTERM ``names`` (all when None), wait up to ``timeout`` s, then SIGKILL; exit codes."""
        chosen = [n for n in (names if names is not None else list(self.procs)) if n in self.procs]
        for n in chosen:
            if self.procs[n].poll() is None:
                self.procs[n].terminate()
        deadline = time.monotonic() + timeout
        codes: dict[str, int] = {}
        for n in chosen:
            p = self.procs[n]
            try:
                codes[n] = p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[n] = p.wait()
        for n in chosen:
            self._logs.pop(n).close()
            self.finished[n] = {"pid": self.procs.pop(n).pid, "exit_code": codes[n]}
        return codes


# Readiness ----------------------------------------------------------------------------------
class Readiness:
    """Liveliness tokens and first mocap poses seen so far (event-driven)."""

    def __init__(self, session: Any) -> None:
        import zenoh

        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.poses: set[str] = set()
        self.elbows: dict[str, float] = {}

        def on_alive(sample: Any) -> None:
            with self._cond:
                k = str(sample.key_expr)
                if sample.kind == zenoh.SampleKind.PUT:
                    self.alive.add(k)
                else:
                    self.alive.discard(k)
                self._cond.notify_all()

        def on_pose(sample: Any) -> None:
            with self._cond:
                self.poses.add(str(sample.key_expr))
                self._cond.notify_all()

        def on_elbows(sample: Any) -> None:
            try:
                msg = json.loads(sample.payload.to_bytes())
                angles = {str(k): float(v) for k, v in msg["angles"].items()}
            except (ValueError, KeyError, TypeError, AttributeError):
                return
            with self._cond:
                self.elbows = angles
                self._cond.notify_all()

        self._decls = [
            session.liveliness().declare_subscriber(f"{keys.ALIVE_PREFIX}/**", on_alive, history=True),
            session.declare_subscriber("atugv/mocap/cell/*", on_pose),
            session.declare_subscriber(keys.ELBOW_STATE, on_elbows),
        ]

    def wait(self, pred, timeout: float, children: Children, what: str) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DemoFailed(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(min(left, 0.25))
                children.check()

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()


def _home_elbows(session: Any, plan: PlanDocument | Mapping[str, Any], ready: Readiness, children: Children, stop: threading.Event,
                 timeout: float) -> None:
    """Home the elbows to the plan's first angles (``runtime.vehicle.homing``), so the vehicle starts
    in the plan's start configuration."""
    from runtime.vehicle.homing import HomingFailed, home_elbows

    doc = PlanDocument.of(plan)
    target = {name: float(doc.samples.elbows[name][0]) for name in doc.vehicle.motorized_links}

    def measured() -> dict[str, float]:
        with ready._cond:
            return dict(ready.elbows)

    try:
        home_elbows(session, target, measured, label=doc.id, stop=stop, timeout_s=timeout, check=children.check)
    except HomingFailed as exc:
        raise DemoFailed(f"elbows did not reach the plan's start: {exc}") from None


# The run ------------------------------------------------------------------------------------
def _vehicle_table(request: PlanRequest) -> dict[str, Any]:
    return request.to_dict()["vehicle"]


def run(settings: DemoSettings, zenoh_settings: Any) -> tuple[int, dict[str, Any]]:
    """Run the demo; (exit code, summary). SIGINT/SIGTERM stop it cleanly while it runs."""
    from runtime.zenoh_bridge import open_session

    t_wall0 = time.monotonic()
    out = settings.out
    out.mkdir(parents=True, exist_ok=True)
    for note in settings.notes:
        print(f"atugv demo: note: {note}", file=sys.stderr, flush=True)
    request = load_request(settings.scenario)
    vehicle = request.vehicle
    vehicle_file = write_json_atomic(out / "vehicle.json", _vehicle_table(request))
    use_gateway = settings.gateway if settings.gateway is not None else bool(vehicle.unpowered_ids)
    notes = list(settings.notes)
    if vehicle.unpowered_ids and not use_gateway:
        notes.append("no servo gateway: the simulator's ideal servos track the elbow setpoints")
    stop = threading.Event()
    children = Children(out / "logs")
    summary: dict[str, Any] = {"scenario": str(settings.scenario), "method": settings.method, "notes": notes}
    code, plan, result = 0, None, None
    with stop_on_signals(stop):
        try:
            with open_session(zenoh_settings) as session:
                code, plan, result = _run_on(session, settings, zenoh_settings, request, vehicle_file, use_gateway,
                                             children, stop, summary)
        except KeyboardInterrupt:
            code = 130
            summary["outcome"] = "interrupted"
        except AtugvError as exc:
            summary["outcome"] = "error"
            summary["error"] = {"kind": exc.kind, "message": str(exc)}
            print(f"atugv demo: error: {exc}", file=sys.stderr, flush=True)
            code = exc.exit_code
        finally:
            children.stop(None, settings.stop_timeout)  # whatever is left, e.g. after a failure
    if plan is not None and result is not None and (out / "run.mcap").is_file():
        summary.update(analyze(out, plan, result.t_start, settings.settle_s))
    summary["children"] = children.finished
    summary["wall_time_s"] = time.monotonic() - t_wall0
    summary["exit_code"] = code
    write_json_atomic(out / "summary.json", summary)
    return code, summary


def _spawn_rig(children: Children, settings: DemoSettings, zenoh_settings: Any, vehicle: Any, vehicle_file: Path,
               use_gateway: bool) -> set[str]:
    """Start the service, the simulator, one agent per powered cell and the gateway as clients of
    this process's session; the liveliness tokens to wait for."""
    out = settings.out
    cargs = zenoh_settings.as_client_of().to_args()
    children.spawn("serve", ["serve", "--archive", str(out / "planner_archive.sqlite"), "--workers", "1", *cargs])
    children.spawn("sim", ["sim", "--vehicle", str(vehicle_file), "--scenario", str(settings.scenario),
                           "--seed", str(settings.seed), *cargs])
    for c in vehicle.powered_ids:
        children.spawn(f"agent{c}", ["agent", "--cell", str(c), "--vehicle", str(vehicle_file), *cargs])
    need_alive = {keys.ALIVE_PLANNER, *(keys.alive_agent_key(c) for c in vehicle.powered_ids)}
    if use_gateway:
        children.spawn("gateway", ["gateway", "--emulate", settings.emulate, "--map", str(SERVO_MAP), "--vehicle", vehicle.name, *cargs])
        need_alive.add(keys.ALIVE_GATEWAY)
    return need_alive


def _run_on(session: Any, settings: DemoSettings, zenoh_settings: Any, request: Any, vehicle_file: Path, use_gateway: bool,
            children: Children, stop: threading.Event, summary: dict[str, Any]) -> tuple[int, dict[str, Any] | None, Any]:
    """On the demo's open session: record, view, start the rig, plan, home, stream; (exit code,
    plan, stream result). The children are stopped here (agents first) whatever happens."""
    from runtime.client import request_plan
    from runtime.streaming.cli import OUTCOME_EXIT_CODES
    from runtime.streaming.outcome import StreamOutcome, StreamSettings
    from runtime.streaming.streamer import Streamer

    vehicle, out = request.vehicle, settings.out
    ready = Readiness(session)
    logger = RunLogger(session, out / "run.mcap").start()
    view = None
    plan: dict[str, Any] | None = None
    try:
        if settings.live:
            from runtime.observe.view import LiveView

            view = LiveView(session, ViewSettings(port=settings.live_port)).start()
            print(f"atugv demo: live scene on {view.url} (Foxglove: Open connection > Foxglove WebSocket)",
                  file=sys.stderr, flush=True)
        need_alive = _spawn_rig(children, settings, zenoh_settings, vehicle, vehicle_file, use_gateway)
        need_poses = {keys.mocap_pose_key(c) for c in vehicle.ids}
        ready.wait(lambda r: stop.is_set() or (need_alive <= r.alive and need_poses <= r.poses),
                   settings.startup_timeout, children, "service, agents, gateway and motion capture")
        if stop.is_set():
            raise KeyboardInterrupt
        print(f"atugv demo: {len(children.procs)} children ready; planning {settings.scenario.name} "
              f"with {settings.method}", file=sys.stderr, flush=True)
        query = PlanQuery(request.to_dict(), settings.method, settings.rate_hz)
        plan = _interruptible(lambda: request_plan(session, query, timeout=settings.plan_timeout), stop)
        write_plan(out / "plan.json", plan)
        logger.set_plan(plan)  # the scene's corridor, walls and desired shape
        if view is not None:
            view.set_plan(plan)
        summary.update(plan_id=plan["id"], duration_s=plan["duration"])
        if use_gateway:
            _home_elbows(session, plan, ready, children, stop, timeout=10.0)
        streamer = Streamer(session, plan, StreamSettings(start_in=settings.start_in, alive_timeout=5.0))
        print(f"atugv demo: streaming plan {plan['id']} ({plan['duration']:.2f} s)", file=sys.stderr, flush=True)
        result = streamer.run(stop)
        summary.update(outcome=result.outcome.value, t_start=result.t_start, published=result.published, skipped=result.skipped)
        if result.outcome is StreamOutcome.COMPLETED:
            sleep_unless(stop, settings.settle_s)
        code = OUTCOME_EXIT_CODES[result.outcome]
        return (130 if stop.is_set() and code == 0 else code), plan, result
    finally:
        # agents first (each publishes a final zero command), then the rest
        children.stop([n for n in list(children.procs) if n.startswith("agent")], settings.stop_timeout)
        children.stop(None, settings.stop_timeout)
        ready.close()
        if view is not None:
            view.close()
        logger.close()


def _interruptible(fn, stop: threading.Event):
    """Run ``fn`` on a helper thread so Ctrl-C is noticed while it blocks."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:
            box["error"] = exc

    th = threading.Thread(target=target, daemon=True, name="demo-plan")
    th.start()
    while th.is_alive():
        th.join(0.1)
        if stop.is_set():
            raise KeyboardInterrupt
    if "error" in box:
        raise box["error"]
    return box["value"]


def analyze(out: Path, plan: Mapping[str, Any], t_start: float, settle_s: float) -> dict[str, Any]:
    """Tracking errors, separation, clearance from the run log; writes ``tracks.png``."""
    messages = read_runlog(out / "run.mcap")
    tracks = tracks_from_log(messages, plan, t_start)
    t_end = t_start + float(plan["duration"]) + settle_s  # before the demo shuts everything down
    report = track_report(tracks, t_end)
    plot_tracks(tracks, out / "tracks.png", f"{plan['id']} ({plan.get('method')}): actual (solid) vs desired (dashed)")
    print(report.table(), flush=True)
    agents = {}
    for c in tracks.powered:
        rows = messages.get(keys.agent_state_key(c), [])
        if rows:
            last = rows[-1][1]
            agents[str(c)] = {"dropped": last["dropped"], "ignored": last["ignored"], "last_mode": last["mode"]}
    powered_max = max((e.max for e in report.errors if e.powered), default=float("nan"))
    status = [m for _, m in messages.get(keys.GATEWAY_STATUS, []) if m.get("t", 0.0) <= t_end]
    return {
        **report.to_dict(),
        "t_end": t_end,  # UNIX s: separation, clearance and the gateway's last state are of [t_start, t_end]
        "max_powered_error_m": powered_max,
        "agents": agents,
        "gateway_last_state": status[-1].get("state") if status else None,
        "messages_logged": sum(len(v) for v in messages.values()),
        "files": {"log": "run.mcap", "plot": "tracks.png", "plan": "plan.json"},
    }


def run_demo(args: Any) -> int:
    """The ``atugv demo`` handler."""
    from runtime.zenoh_bridge import settings_from_args as zenoh_settings_from_args

    settings = settings_from_args(args)
    code, summary = run(settings, zenoh_settings_from_args(args))
    print(f"atugv demo: {summary.get('outcome')}; results in {settings.out}", file=sys.stderr, flush=True)
    return code


__all__ = ["DemoFailed", "DemoSettings", "analyze", "run", "run_demo", "settings_from_args"]
