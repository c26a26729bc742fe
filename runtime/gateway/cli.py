"""``atugv gateway``: the servo gateway between Zenoh elbow setpoints and the ESP32-C3 nodes."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from planner.errors import BadInput


def _default_map() -> str:
    from planner.configs import config_dir

    return str(config_dir() / "servo_map.toml")


EMULATED_LINES = ("tcp", "pty")
EMULATED_NODES = ("model", "micropython")
GATEWAY_RETRIES = 5  # resends of a request before a node counts as lost (docs/firmware_protocol.md, section 6)


def register(subparsers) -> None:
    from planner.cli_options import add_alias
    from planner.logs import add_log_arguments
    from runtime.zenoh_bridge import add_zenoh_arguments

    p = subparsers.add_parser(
        "gateway", help="forward elbow setpoints to the servo controllers (serial)",
        description="Subscribe to the elbow setpoints over Zenoh, send SET_ANGLES to the "
                    "ESP32-C3 elbow controllers, publish measured elbow angles and status "
                    "(docs/firmware_protocol.md, 'Servo gateway'), until SIGTERM or Ctrl-C. Exit 0 stopped, "
                    "2 bad flags, servo map or serial device, 69 no Zenoh router reached.")
    src = p.add_mutually_exclusive_group(required=True)
    port = src.add_argument("--serial-port", dest="port", action="append", metavar="[NODE=]DEVICE",
                            help="serial device of a node (e.g. /dev/ttyACM0); NODE= may be omitted for a "
                                 "one-node vehicle; repeat for several nodes")
    add_alias(src, port, "--port", command="gateway")
    src.add_argument("--emulate", nargs="?", const="model", choices=EMULATED_NODES, default=None,
                     help="emulated nodes instead of real ports: 'model' (the CPython model of the "
                          "firmware, default) or 'micropython' (the reference firmware of "
                          "firmware/esp32c3 under the micropython interpreter, loopback TCP only); "
                          "see --emulate-line")
    default_map = _default_map()
    p.add_argument("--map", default=default_map, metavar="SERVO_MAP.toml", help=f"servo map file (default: the shipped {default_map})")
    p.add_argument("--vehicle", default=None, metavar="NAME", help="vehicle table of the map (default: its default_vehicle)")
    from firmware_iface.serial_port import DEFAULT_BAUDRATE
    from runtime.gateway.core import GatewayConfig

    d = GatewayConfig()  # the only source of the defaults
    p.add_argument("--period", type=float, default=d.period_s, metavar="SECONDS",
                   help="setpoint stream period: a setpoint later than this is dropped")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUDRATE, metavar="N", help="serial baud rate")
    p.add_argument("--emulate-line", choices=EMULATED_LINES, default="tcp",
                   help="with --emulate: the line to each emulated node: 'tcp' (loopback TCP through "
                        "pyserial's socket:// handler, default: holds on a busy machine) or 'pty' (a "
                        "pseudo-terminal like a real port, whose kernel worker a busy machine can "
                        "stall for seconds)")
    p.add_argument("--emulate-corrupt", type=float, default=0.0, metavar="FRACTION",
                   help="with --emulate: fraction of line bytes corrupted (testing)")
    add_zenoh_arguments(p)
    add_log_arguments(p)
    from runtime.priority import PrioritySettings, add_priority_arguments, run_as

    add_priority_arguments(p, PrioritySettings(), "realtime")
    p.set_defaults(handler=run_as(run_gateway_command))


def parse_ports(specs: list[str], nodes: tuple[int, ...]) -> dict[int, str]:
    """``[NODE=]DEVICE`` specs to {node: device}; ``BadInput`` naming the spec."""
    out: dict[int, str] = {}
    for spec in specs:
        node_s, sep, device = spec.rpartition("=")
        if not sep:
            if len(nodes) != 1 or len(specs) != 1:
                raise BadInput(f"--serial-port {spec}: give NODE=DEVICE, the map has nodes "
                               f"{', '.join(map(str, nodes))}")
            out[nodes[0]] = spec
            continue
        if not node_s.isdigit() or int(node_s) not in nodes:
            raise BadInput(f"--serial-port {spec}: node {node_s!r} not in the map (nodes "
                           f"{', '.join(map(str, nodes))})")
        if int(node_s) in out:
            raise BadInput(f"--serial-port {spec}: node {node_s} given twice")
        if not device:
            raise BadInput(f"--serial-port {spec}: empty device")
        out[int(node_s)] = device
    missing = [n for n in nodes if n not in out]
    if missing:
        raise BadInput(f"--serial-port: no device for node {missing[0]}")
    return out


def run_gateway_command(args: argparse.Namespace) -> int:
    import contextlib
    import signal
    import tempfile
    import threading
    from pathlib import Path

    from firmware_iface.driver import NodeDriver
    from firmware_iface.emulator import PtyEmulator, SocketEmulator
    from firmware_iface.firmware_model import FirmwareNode
    from firmware_iface.serial_port import serial_factory
    from firmware_iface.servo_map import load_servo_map
    from runtime.gateway.core import GatewayConfig
    from runtime.gateway.serve import serve_gateway
    from runtime.zenoh_bridge import open_session, settings_from_args, trust_note

    if args.emulate == "micropython" and args.emulate_line != "tcp":
        raise BadInput(f"--emulate-line {args.emulate_line}: --emulate micropython runs on 'tcp' only")
    if not 0.0 <= args.emulate_corrupt < 1.0:
        raise BadInput(f"--emulate-corrupt {args.emulate_corrupt}: must be in [0, 1)")
    if not 0.0 < args.period <= 1.0:
        raise BadInput(f"--period {args.period}: must be in (0, 1] s")
    if args.baud <= 0:
        raise BadInput(f"--baud {args.baud}: must be positive")
    servo_map = load_servo_map(args.map, args.vehicle)
    zsettings = settings_from_args(args)
    config = zsettings.to_config()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    last: dict[str, Any] = {}

    def log_status(status: dict) -> None:
        key = (status["state"], status["message"])
        if last.get("key") != key:
            last["key"] = key
            print(f"atugv gateway: {status['state']}: {status['message']}", file=sys.stderr, flush=True)

    with contextlib.ExitStack() as stack:
        if args.emulate:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="atugv-emu-")))
            ports = {}
            for node in servo_map.nodes:
                firmware = FirmwareNode(node, len(servo_map.channels(node)), seed=node)
                emu: Any
                if args.emulate == "micropython":
                    emu = _micropython_node(firmware, args.emulate_corrupt)
                elif args.emulate_line == "pty":
                    emu = PtyEmulator(str(tmp / f"ttyELBOW{node}"), firmware, corrupt=args.emulate_corrupt, seed=node)
                else:
                    emu = SocketEmulator(firmware, corrupt=args.emulate_corrupt, seed=node)
                stack.enter_context(emu)
                ports[node] = emu.path
                pid = getattr(emu, "pid", None)
                print(f"atugv gateway: emulating node {node} on {emu.path}"
                      + (f" (micropython pid {pid})" if pid is not None else ""), file=sys.stderr, flush=True)
        else:
            ports = parse_ports(args.port, servo_map.nodes)
        drivers = {}
        for node, device in ports.items():
            drivers[node] = stack.enter_context(
                NodeDriver(serial_factory(device, args.baud), node, servo_map.calibrations(node),
                           retries=GATEWAY_RETRIES))
        session = stack.enter_context(open_session(config))
        print(f"atugv gateway: {trust_note(zsettings)}", file=sys.stderr, flush=True)
        serve_gateway(session, servo_map, drivers, stop, on_status=log_status,
                      config=GatewayConfig(period_s=args.period))
    return 0


def _micropython_node(firmware: Any, corrupt: float) -> Any:
    """A ``MicroPythonEmulator`` of ``firmware``'s node; ``BadInput`` when micropython is missing."""
    from firmware_iface.micropython_emulator import MicroPythonEmulator, MicroPythonMissing

    try:
        # direct: the host connects to the firmware process itself (holds on a busy machine);
        # line corruption needs the bridged line
        return MicroPythonEmulator(firmware, corrupt=corrupt, seed=firmware.node_id, observe=False,
                                   direct=corrupt == 0.0)
    except MicroPythonMissing as exc:
        raise BadInput(f"--emulate micropython: {exc}") from None
