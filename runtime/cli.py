"""The runtime's subcommands: serve, stream, abort (runtime.service.server/streamer) and agent, sim,
demo (runtime.vehicle.agent/sim/demo). Handlers import their module lazily, so ``atugv --help`` stays
fast and a missing module only breaks its own command. Exit codes: docs/runtime.md."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from planner.logs import add_log_arguments
from runtime import abort_cli, keys
from runtime.priority import PrioritySettings, add_priority_arguments, run_as
from runtime.zenoh_bridge import add_zenoh_arguments


def _serve(args: argparse.Namespace) -> int:
    from runtime.service.serve_cli import run_serve

    return run_serve(args)


def _stream(args: argparse.Namespace) -> int:
    from runtime.streaming.cli import run_stream

    return run_stream(args)


def _goto(args: argparse.Namespace) -> int:
    from runtime.streaming.goto import run_goto

    return run_goto(args)


def _check(args: argparse.Namespace) -> int:
    from runtime.streaming.cli import run_check

    return run_check(args)


def _preflight_arguments(p: argparse.ArgumentParser, s: Any, pf: Any) -> None:
    p.add_argument("--alive-timeout", type=float, default=s.alive_timeout, metavar="SECONDS",
                   help=f"how long to wait for the agents' liveliness and states (default {s.alive_timeout})")
    p.add_argument("--start-tolerance", type=float, default=pf.start_tolerance_m, metavar="METRES",
                   help=f"largest distance of a cell from the plan's start (default {pf.start_tolerance_m} m)")


# exit codes every Zenoh command shares (the Zenoh flags: --connect-timeout, --insecure)
ZENOH_EXITS = "69 no Zenoh router reached within --connect-timeout"


def _agent(args: argparse.Namespace) -> int:
    from runtime.vehicle.agent import run_agent

    return run_agent(args)


def _sim(args: argparse.Namespace) -> int:
    from runtime.simulator.sim import run_sim

    return run_sim(args)


def _view(args: argparse.Namespace) -> int:
    from runtime.observe.view import run_view

    return run_view(args)


def _record(args: argparse.Namespace) -> int:
    from runtime.observe.record import run_record

    return run_record(args)


def _demo(args: argparse.Namespace) -> int:
    from runtime.demo import run_demo

    return run_demo(args)


def register(subparsers: Any) -> None:
    """The live subcommands, in the order ``atugv --help`` lists them."""
    pr = PrioritySettings()  # the only source of the priority defaults
    _register_serve(subparsers, pr)
    _register_stream(subparsers, pr)
    _register_goto_abort(subparsers, pr)
    _register_vehicle(subparsers, pr)
    _register_observers(subparsers, pr)
    _register_demo(subparsers, pr)


def _register_serve(subparsers: Any, pr: PrioritySettings) -> None:
    """The planner service."""
    p = subparsers.add_parser("serve", help="planner service over Zenoh (plans, verifies, archives)",
                              description="Answer plan, verify and archive queries over Zenoh (runtime/service/server.py, "
                                          "docs/runtime.md, 'Planner service') until SIGTERM or Ctrl-C; every request "
                                          "is validated before it is queued; with --scheduler the solves run on a Dask cluster. Exit 0 "
                                          "stopped, 2 bad flags, archive, Zenoh endpoints or Dask scheduler, " + ZENOH_EXITS + ".")
    from runtime.service.server import ServiceSettings

    d = ServiceSettings()  # the only source of the defaults
    p.add_argument("--archive", type=Path, default=None, metavar="PATH.sqlite",
                   help=f"SQLite plan archive (default {d.archive})")
    p.add_argument("--workers", type=int, default=d.workers, metavar="N", help=f"solver processes; unused with --scheduler (default {d.workers})")
    p.add_argument("--max-request-bytes", type=int, default=d.max_request_bytes, metavar="N",
                   help=f"refuse (bad_request) query payloads longer than this (default {d.max_request_bytes})")
    p.add_argument("--max-solve-s", type=float, default=d.max_solve_s, metavar="SECONDS",
                   help=f"stop a solve running longer than this, answering 'failed' (default {d.max_solve_s:g})")
    p.add_argument("--max-queue", type=int, default=d.max_queue, metavar="N",
                   help=f"plan queries queued or solving at once; more are answered 'busy' (default {d.max_queue})")
    p.add_argument("--max-per-client", type=int, default=d.max_per_client, metavar="N",
                   help=f"of those, per client id (default {d.max_per_client})")
    p.add_argument("--max-reply-bytes", type=int, default=d.max_reply_bytes, metavar="N",
                   help=f"largest plan served (default {d.max_reply_bytes})")
    p.add_argument("--worker-memory-mb", type=int, default=d.worker_memory_mb, metavar="MB",
                   help=f"address-space limit of each solver process, 0 for none (default {d.worker_memory_mb})")
    p.add_argument("--worker-nice", type=int, default=d.worker_nice, metavar="N",
                   help=f"niceness added to each solver process (0-19), so solves yield to the real-time "
                        f"processes on the same machine (default {d.worker_nice})")
    p.add_argument("--archive-max-rows", type=int, default=d.archive_max_rows, metavar="N",
                   help=f"archive quota in plans; the oldest go first (default {d.archive_max_rows})")
    p.add_argument("--archive-max-bytes", type=int, default=d.archive_max_bytes, metavar="N",
                   help=f"archive quota in bytes (default {d.archive_max_bytes})")
    p.add_argument("--maps", type=Path, default=d.maps, metavar="DIR",
                   help=f"the folder whose maps requests may name, e.g. map = \"depot.yaml\" (default {d.maps_dir()})")
    g = p.add_argument_group("solves on a Dask cluster (docs/runtime.md, 'On a Dask cluster')")
    g.add_argument("--scheduler", default=d.scheduler, metavar="ADDRESS",
                   help="send the solves to this Dask scheduler instead of the local workers (tcp://127.0.0.1:8786; "
                        "tls://HOST:PORT with --tls-*; tcp:// beyond loopback only with --insecure); its workers need the "
                        "product installed and one thread each (dask worker --nthreads 1) (default: none, the local workers)")
    g.add_argument("--tls-ca", default=None, metavar="CA.pem", help="with --scheduler: CA of the scheduler's and workers' certificates (tls://; default none)")
    g.add_argument("--tls-cert", default=None, metavar="CERT.pem", help="with --scheduler: this client's certificate (tls://; default none)")
    g.add_argument("--tls-key", default=None, metavar="KEY.pem", help="with --scheduler: its private key (tls://; default none)")
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "service")
    p.set_defaults(handler=run_as(_serve))


def _register_stream(subparsers: Any, pr: PrioritySettings) -> None:
    """Streaming a plan and checking the vehicle for it."""
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.preflight import PreflightSettings
    from runtime.streaming.time_scaling import ScalingSettings

    s, pf = StreamSettings(), PreflightSettings()  # the only source of the defaults
    p = subparsers.add_parser("stream", help="stream a verified plan's setpoints to the agents",
                              description="Pre-flight, arm and stream one verified plan's setpoints to the agents and the "
                                          "gateway (docs/runtime.md, 'Streamer'). Exit 0 completed, 2 bad plan or "
                                          "pre-flight refused, 4 own Zenoh link lost, 5 an agent or the gateway missing, "
                                          "lost or not confirming the arm, 6 preempted by another plan, 7 stopped by an operator's abort, 8 fell behind, "
                                          "10 stopped for a corridor update the plan leaves, 69 no Zenoh router reached, 130 "
                                          "Ctrl-C/SIGTERM (an abort was published).")
    p.add_argument("plan", metavar="PLAN.json|PLAN_ID", help="plan file, or the id of a plan in the service's archive")
    p.add_argument("--start-in", type=float, default=s.start_in, metavar="SECONDS",
                   help=f"common start time t_start = now + SECONDS (default {s.start_in})")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="publish rate (default: the plan's rate; other rates interpolate the samples)")
    p.add_argument("--lead", type=float, default=None, metavar="SECONDS",
                   help="publish each sample this long before its t_exec (default one period)")
    _preflight_arguments(p, s, pf)
    sc = ScalingSettings()
    p.add_argument("--time-scaling", action="store_true",
                   help=f"slow the plan's clock (same path, same shape) while a cell lags: from a worst tracking "
                        f"error of {sc.error_start_m} m down to {sc.s_min} x speed at {sc.error_full_m} m")
    from runtime.streaming.replanning import ReplanSettings

    rp = ReplanSettings()
    p.add_argument("--replan", action="store_true",
                   help=f"replan while moving when a cell's tracking error exceeds --replan-error or a corridor update on "
                        f"{keys.PLAN_CORRIDOR} is one the running plan leaves; switches without a stop --replan-lead ahead")
    p.add_argument("--replan-error", type=float, default=rp.error_m, metavar="METRES",
                   help=f"with --replan: the tracking error that triggers a replan (default {rp.error_m})")
    p.add_argument("--replan-lead", type=float, default=rp.lead_s, metavar="SECONDS",
                   help=f"with --replan: switch this far ahead of the tick being published: the solve's budget (default: "
                        f"{rp.lead_factor:g} x the slowest replan measured in this run, from the warm-up on, plus the "
                        "transfer; at least 0.5 s)")
    p.add_argument("--replan-allow-wider", action="store_true",
                   help="with --replan: replan in a corridor update even where it reaches beyond the corridor the plan was armed with "
                        "(default: such an update is still checked against the plan, but never re-routed in)")
    p.add_argument("--replan-max", type=int, default=rp.max_replans, metavar="N",
                   help=f"with --replan: at most N switches per run (default {rp.max_replans})")
    p.add_argument("--replan-from-plan", action="store_true",
                   help="with --replan: a tracking-error replan starts on the running plan, not at the measured pose")
    p.add_argument("--no-preflight", action="store_true",
                   help="arm without checking poses, start distance, limits and the gateway's links (not advised)")
    p.add_argument("--confirm-timeout", type=float, default=s.abort_confirm_s, metavar="SECONDS",
                   help=f"how long the streamer's own abort waits for every agent's and the gateway's confirmation "
                        f"(default {s.abort_confirm_s:g})")
    p.add_argument("--arm-timeout", type=float, default=s.arm_confirm_s, metavar="SECONDS",
                   help=f"how long the streamer repeats its arm (the first and each replan's switch) until every agent "
                        f"and the gateway confirm it; then it aborts, exit 5 (default {s.arm_confirm_s:g})")
    add_zenoh_arguments(p, one_shot=True)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(_stream))

    p = subparsers.add_parser("check", help="pre-flight only: is the live vehicle ready for this plan? (arms nothing)",
                              description="Verify the plan and run the streamer's pre-flight on the live vehicle (agents "
                                          "alive, poses, start distance, the gateway's links; docs/runtime.md, "
                                          "'Streamer'); arms nothing. Exit 0 ready, 2 bad plan or not ready (every cause "
                                          "named), 5 a required agent is not alive, 69 no Zenoh router reached.")
    p.add_argument("plan", metavar="PLAN.json|PLAN_ID", help="plan file, or the id of a plan in the service's archive")
    _preflight_arguments(p, s, pf)
    add_zenoh_arguments(p, one_shot=True)
    p.set_defaults(handler=_check)


def _register_goto_abort(subparsers: Any, pr: PrioritySettings) -> None:
    """Moving the live vehicle to a pose, and the operator's abort."""
    from planner.cli_options import add_output
    from planner.settings import DEFAULT_METHOD, METHOD_HELP, METHODS, PLAN_RATE_HZ
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.preflight import PreflightSettings
    from runtime.vehicle.measured_state import MeasureSettings

    s, pf = StreamSettings(), PreflightSettings()  # the only source of the defaults
    p = subparsers.add_parser(
        "goto", help="bring the live vehicle from where it is to a pose or a plan's start (plan, verify, stream)",
        description="Home the elbows (with a servo gateway), fit the vehicle's pose to its motion capture at rest "
                    "(2 s windows, thresholds from the measured noise), plan from there to TARGET with the planner "
                    "service, and stream the plan (with the pre-flight). TARGET: a plan file (its start), a "
                    "request or scenario file (its start) or a pose file (needs --corridor). What goto armed "
                    "itself and no stream took over is disarmed on the way out by an abort naming the reason. "
                    "Exit 0 arrived (or already there), 2 bad target or pre-flight refused, 3 infeasible, 4 failed, "
                    "5 an agent missing, 7 an operator's abort, 9 the disarming abort not confirmed, 69 no Zenoh router "
                    "reached, 75 the planner service busy, 130 Ctrl-C.")
    p.add_argument("target", metavar="PLAN.json|REQUEST|POSE", help="where to go: a plan's or request's start, or a pose file")
    p.add_argument("--corridor", default=None, metavar="REQUEST",
                   help="request file whose vehicle, limits and corridor to move in (default: TARGET's own)")
    p.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD, help=METHOD_HELP)
    p.add_argument("--rate", type=float, default=PLAN_RATE_HZ, metavar="HZ", help="plan sample rate")
    p.add_argument("--max-residual", type=float, default=MeasureSettings().max_residual_m, metavar="METRES",
                   help=f"refuse when a cell is farther than this (plus 5 standard errors of its measured mean) from "
                        f"the affine fit of the measured cells (default {MeasureSettings().max_residual_m})")
    p.add_argument("--plan-timeout", type=float, default=120.0, metavar="SECONDS",
                   help="how long to wait for the planner service (default 120)")
    p.add_argument("--start-in", type=float, default=s.start_in, metavar="SECONDS",
                   help=f"common start time t_start = now + SECONDS (default {s.start_in})")
    add_output(p, "goto", "PLAN.json", help="also write the plan goto made here (atomically)", old=("--plan-out",), dest="plan_out")
    _preflight_arguments(p, s, pf)
    add_zenoh_arguments(p, one_shot=True)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(_goto))

    abort_cli.register(subparsers, pr)


def _register_vehicle(subparsers: Any, pr: PrioritySettings) -> None:
    """The parties on the vehicle's side: agents and the simulator."""
    from planner.configs import RIG_VEHICLE_HELP, rig_vehicle
    from runtime.vehicle.agent import DEFAULT_MAX_POSE_AGE_S
    from runtime.vehicle.tracker import AgentSettings

    p = subparsers.add_parser("agent", help="robot agent of one powered cell",
                              description="Drive one powered cell: follow the armed plan's setpoints with the measured pose "
                                          "(runtime/vehicle/agent.py), stop on its deadman, an abort or a lost stream, until "
                                          "SIGTERM or Ctrl-C. Exit 0 stopped (a zero command sent), 2 bad flags or Zenoh "
                                          "endpoints (also a cell that is not a powered cell of the vehicle), " + ZENOH_EXITS + ".")
    p.add_argument("--cell", type=int, required=True, metavar="ID", help="the powered cell this agent drives (required)")
    p.add_argument("--vehicle", default=None, metavar="NAME",
                   help=f"vehicle name or file (default {rig_vehicle()}: the {RIG_VEHICLE_HELP}; pass the plan's vehicle, "
                        "e.g. seven_cell for the door scenario)")
    from runtime.vehicle.ros2_profile import add_ros2_arguments

    p.add_argument("--profile", choices=("native", "ros2"), default="native",
                   help="I/O: the simulator's JSON (native) or ROS 2 Twist/PoseStamped on /<ns>/cmd_vel, /<ns>/pose "
                        "(ros2, docs/ros2.md) (default native)")
    add_ros2_arguments(p)
    p.add_argument("--alpha", type=float, default=None, metavar="1/s",
                   help=f"tracking gain (default {AgentSettings.__dataclass_fields__['alpha'].default})")
    p.add_argument("--max-pose-age", type=float, default=DEFAULT_MAX_POSE_AGE_S, metavar="SECONDS",
                   help=f"drop poses stamped longer ago than this on arrival (default {DEFAULT_MAX_POSE_AGE_S}; 0 = off; "
                        "needs synchronised clocks)")
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(_agent))

    p = subparsers.add_parser("sim", help="simulated vehicle (robots, servos, motion capture)",
                              description="Simulate the vehicle's robots, elbows and motion capture over Zenoh "
                                          "(runtime/simulator/sim.py) until SIGTERM or Ctrl-C; with --reset, put the running "
                                          "simulator's vehicle somewhere and exit. Exit 0 stopped (or reset and measured "
                                          "there), 2 bad flags, pose or Zenoh endpoints, 4 --reset: no simulator answered "
                                          "or the vehicle was not measured there, " + ZENOH_EXITS + ".")
    p.add_argument("--vehicle", default=None, metavar="NAME",
                   help="vehicle name or file to simulate (default: --scenario's vehicle; one of the two is needed)")
    p.add_argument("--reset", default=None, metavar="SCENARIO|POSE",
                   help="do not simulate: put the running simulator's vehicle at rest at this scenario's start "
                        "(or at the pose of a pose file) and exit; as a client it gives up connecting after "
                        "--connect-timeout (default 10 s with --reset)")
    p.add_argument("--scenario", default=None, metavar="SPEC",
                   help="start at this scenario's start pose (default: the reference shape at the origin)")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="motion-capture noise seed (default 0)")
    p.add_argument("--profile", choices=("native", "ros2"), default="native",
                   help="robots' I/O: JSON on atugv/sim/cmd (native) or, like a ROSMASTER X3, Twist in on /<ns>/cmd_vel and "
                        "PoseStamped out on /<ns>/pose (ros2); motion capture of every cell is published either way (default native)")
    add_ros2_arguments(p)
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(_sim))


def _register_observers(subparsers: Any, pr: PrioritySettings) -> None:
    """The observers: live view and recorder."""
    from planner.cli_options import add_alias, add_output
    from runtime.observe.view import ViewSettings
    from runtime.vehicle.ros2_profile import add_ros2_arguments

    v = ViewSettings()  # the only source of the defaults
    p = subparsers.add_parser("view", help="serve the run's 3D scene live to Foxglove (WebSocket)",
                              description="Serve the scene of the Zenoh traffic (plan, motion capture, setpoints, agent states) "
                                          "live over the Foxglove WebSocket protocol; in Foxglove: Open connection > "
                                          "Foxglove WebSocket > ws://HOST:PORT (docs/foxglove.md). Exit 0 stopped (Ctrl-C/SIGTERM), "
                                          "2 port not servable, bad flags or plan, 69 no Zenoh router reached.")
    p.add_argument("--host", default=v.host, help=f"address to serve on (default {v.host}: this machine only)")
    port = p.add_argument("--view-port", dest="port", type=int, default=v.port, metavar="PORT",
                          help=f"TCP port of the live view's WebSocket (default {v.port}, Foxglove's)")
    add_alias(p, port, "--port", command="view")
    p.add_argument("--plan", type=Path, default=None, metavar="PLAN.json",
                   help="the plan to draw (default: an armed plan is fetched from the service's archive)")
    p.add_argument("--ros2", action="store_true", help="also the robots' ROS 2 topics (cmd_vel, pose)")
    add_ros2_arguments(p)
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "observer")
    p.set_defaults(handler=run_as(_view))

    p = subparsers.add_parser("record", help="record any run's Zenoh traffic and scene to MCAP until Ctrl-C",
                              description="Record every atugv/** message and the Foxglove scene to an MCAP file until "
                                          "Ctrl-C or SIGTERM (runtime/observe/record.py, docs/foxglove.md), renamed into "
                                          "place on stop. Exit 0 recorded (or recovered), 2 output not writable, bad flags or "
                                          "plan, a failed write (what was kept is said) or nothing to recover, 69 no Zenoh "
                                          "router reached.")
    add_output(p, "record", "RUN.mcap", required=True, type=Path, old=("--out",), dest="out",
               help="the MCAP file to write (renamed into place on stop)")
    p.add_argument("--plan", type=Path, default=None, metavar="PLAN.json",
                   help="the plan to draw (default: an armed plan is fetched from the service's archive)")
    p.add_argument("--key-expr", default="atugv/**", metavar="KEYEXPR", help="what to record (default atugv/**)")
    p.add_argument("--ros2", action="store_true", help="also the robots' ROS 2 topics (CDR, ros2msg schemas)")
    p.add_argument("--recover", action="store_true",
                   help="record nothing: finish the partial file a killed or full-disk recording of -o left, then exit")
    add_ros2_arguments(p)
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "observer")
    p.set_defaults(handler=run_as(_record))


def _register_demo(subparsers: Any, pr: PrioritySettings) -> None:
    """The one-machine demo."""
    from planner.cli_options import add_alias, add_output
    from planner.settings import METHOD_HELP, METHODS
    from runtime.observe.view import ViewSettings

    v = ViewSettings()  # the only source of the defaults
    from runtime.demo import DEFAULT_SCENARIO, DemoSettings

    dd = DemoSettings.__dataclass_fields__  # the only source of the defaults
    p = subparsers.add_parser("demo", help="end-to-end demo: service, simulator, agents, streamer",
                              description="One whole run on this machine (runtime/demo.py): start the planner service, the "
                                          "simulator, one agent per powered cell and (with unpowered cells) the emulated servo "
                                          "gateway, plan the scenario, stream it, and write run.mcap, plan.json, tracks.png, "
                                          "summary.json and the children's logs into -o. Exit 0 streamed to completion, 2 bad "
                                          "input, 3 infeasible, 4 the plan failed or a child or readiness failed, 130 "
                                          "Ctrl-C/SIGTERM (an abort was published).")
    p.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO", help=f"scenario name or file (default {DEFAULT_SCENARIO})")
    add_output(p, "demo", "DIR", type=Path, old=("--out",), dest="out", help="results folder (default runs/<YYYYmmdd-HHMMSS>)")
    p.add_argument("--method", choices=METHODS, default=None, help=f"{METHOD_HELP} (default {dd['method'].default})")
    p.add_argument("--seed", type=int, default=None, metavar="N", help=f"simulator noise seed (default {dd['seed'].default})")
    p.add_argument("--start-in", type=float, default=None, metavar="SECONDS",
                   help=f"delay before the plan starts (default {dd['start_in'].default})")
    p.add_argument("--settle-s", type=float, default=None, metavar="SECONDS",
                   help=f"logging after the plan ends (default {dd['settle_s'].default})")
    p.add_argument("--live", action="store_true", help=f"also serve the scene live to Foxglove on ws://{v.host}:PORT (--view-port)")
    port = p.add_argument("--view-port", dest="live_port", type=int, default=v.port, metavar="PORT",
                          help=f"with --live: TCP port of the live view's WebSocket (default {v.port})")
    add_alias(p, port, "--live-port", command="demo")
    p.add_argument("--emulate", choices=("model", "micropython"), default=None,
                   help="the servo gateway's emulated nodes: 'model' (CPython model) or 'micropython' (the reference "
                        f"firmware under the micropython interpreter) (default {dd['emulate'].default})")
    add_zenoh_arguments(p)
    add_log_arguments(p)
    add_priority_arguments(p, pr, "realtime")
    p.set_defaults(handler=run_as(_demo))
