#!/usr/bin/env python3
"""Coverage-guided fuzzing (atheris, libFuzzer) of the byte-level input surfaces, bounded.

    python scripts/fuzz_atheris.py TARGET [--runs N] [--seed S]
    python scripts/fuzz_atheris.py all --runs 20000

Targets: ``serial`` (firmware_iface.codec.StreamDecoder, fed in two chunks), ``wire`` (every
runtime.wire message and the planner query's PlanQuery, from bytes), ``agent`` (the agent's
setpoint/pose/arm/abort callbacks, then one control step: the command must be finite, within
v_max, and zero unless tracking), ``plan`` (a JSON plan document to the streamer's checks and
schedule), ``request`` (plan queries through the service's validation), ``map`` (bytes as a map
image and as a map's YAML), ``inline_map`` (bytes as a query's inline map, through the service's
validation and the worker's parse), ``export`` (``atugv export``'s --rate and --t0). The contract of each: a typed ``BadInput`` (or a counted drop) or a valid result,
never another exception. An input that breaks it is written to
``tests/regressions/atheris/<target>/<sha1>.bin`` (replayed by tests/planner/test_fuzz_regressions.py)
and the run stops with exit 1. atheris is optional (``pip install atheris``); the test suite
fuzzes the same surfaces with hypothesis and replays the corpus without it.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CORPUS = ROOT / "tests" / "regressions" / "atheris"


def target_serial(data: bytes) -> None:
    from firmware_iface.codec import StreamDecoder

    dec = StreamDecoder()
    cut = data[0] % (len(data) + 1) if data else 0
    out = dec.feed(data[:cut]) + dec.feed(data[cut:])
    assert dec.stats.frames + dec.stats.error_count == len(out)


def target_wire(data: bytes) -> None:
    from planner.errors import BadInput
    from runtime import wire

    for cls in (wire.CellSetpoint, wire.ElbowSetpoints, wire.Arm, wire.Abort, wire.ErrorReply, wire.PlanQuery):
        try:
            msg = cls.from_bytes(data)
        except BadInput:
            continue
        assert cls.from_bytes(msg.to_bytes()) == msg or cls is wire.PlanQuery
    try:
        wire.decode_plan_reply(data)
    except BadInput:
        pass


def target_agent(data: bytes) -> None:
    from runtime.vehicle.agent import Mode

    agent = _agent()
    handlers = (agent._on_setpoint, agent._on_pose, agent._on_arm, agent._on_abort)
    now, mono = time.time(), time.monotonic()
    for k, chunk in enumerate(data.split(b"\n")[:8]):
        if not chunk:
            continue
        handlers[chunk[0] % 4](_Sample(chunk[1:]))
        cmd = agent.tracker.step(now + 0.001 * k, mono + 0.001 * k)
        assert math.isfinite(cmd.vx) and math.isfinite(cmd.vy)
        assert math.hypot(cmd.vx, cmd.vy) <= agent.settings.v_max * (1 + 1e-9)
        assert cmd.mode is Mode.TRACKING or (cmd.vx, cmd.vy) == (0.0, 0.0)


def target_plan(data: bytes) -> None:
    import json

    from planner.errors import BadInput
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.streamer import Streamer

    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return
    try:
        Streamer(None, doc, StreamSettings(verify=False))
    except BadInput:
        pass


class _Sample:
    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._data = payload

    def to_bytes(self) -> bytes:
        return self._data


_AGENT: dict = {}


def _agent():
    """A fresh agent of cell 1 of the four-cell vehicle (callbacks and tracker only)."""
    from planner.model.vehicle import load_vehicle
    from runtime.vehicle.agent import RobotAgent

    if "vehicle" not in _AGENT:
        _AGENT["vehicle"] = load_vehicle("four_cell")
    return RobotAgent(None, 1, _AGENT["vehicle"])


def target_request(data: bytes) -> None:
    """Plan queries through the service's own validation (wire format, rate, request with its
    work bounds, vehicle names only): a ``BadInput`` or a valid query, never another error."""
    from planner.errors import BadInput
    from runtime.service.intake import validate_query

    try:
        validate_query(data)
    except BadInput:
        pass


def target_map(data: bytes) -> None:
    """Map bytes: as an image (``decode_levels``: header, format, decoding), and as the map's
    YAML naming a valid image beside it (``load_map``): a ``BadInput`` or a grid."""
    import tempfile
    from pathlib import Path

    from planner.errors import BadInput
    from planner.maps.image import decode_levels
    from planner.maps.occupancy import load_map

    try:
        decode_levels(data, "map")
    except BadInput:
        pass
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "m.pgm").write_bytes(b"P5\n4 4\n255\n" + bytes([254] * 16))
        (Path(d) / "m.yaml").write_bytes(data)
        try:
            load_map(Path(d) / "m.yaml")
        except BadInput:
            pass


def target_inline_map(data: bytes) -> None:
    """An inline map of a plan query: the bytes as the image, through the service's
    validation (``validate_query``) and the worker's parse (``request_from_table``)."""
    import base64

    from planner.errors import AtugvError
    from planner.request.parse import request_from_table
    from runtime.service.intake import validate_query
    from runtime.wire import PlanQuery

    request = {"vehicle": "four_cell", "start": {"d": [0.5, 0.5]}, "goal": {"d": [1.0, 0.5]},
               "map": {"image_base64": base64.b64encode(data).decode(), "resolution": 0.05}}
    for check in (lambda: validate_query(PlanQuery(request).to_bytes()), lambda: request_from_table(request, allow_paths=False)):
        try:
            check()
        except AtugvError:
            pass


def target_export(data: bytes) -> None:
    """``atugv export``'s --rate and --t0 as two doubles: refused naming the flag, or accepted."""
    import struct

    from planner.errors import BadInput
    from planner.views.scene_mcap import check_export_options

    rate, t0 = struct.unpack("<dd", (data + bytes(16))[:16])
    try:
        check_export_options(rate, t0)
    except BadInput as exc:
        assert str(exc).startswith(("--rate: ", "--t0: "))
        return
    assert 0 < rate <= 1000 and 0 <= t0 <= 4e9


TARGETS = {"serial": target_serial, "wire": target_wire, "agent": target_agent, "plan": target_plan, "request": target_request,
           "map": target_map, "inline_map": target_inline_map, "export": target_export}

SEEDS = {
    "serial": [b"\x00\x05\x01\x02\x05\x00", b"\x02\x01\x00"],
    "wire": [b'{"plan_id":"P","seq":0,"t_exec":1.0,"p":[0,0],"v":[0,0],"a":[0,0]}', b'{"reason":""}',
             b'{"plan_id":"P","t_start":1.5}', b'{"error":{"kind":"failed","message":"x"}}'],
    "agent": [b'\x02{"plan_id":"P","t_start":1.5}\n\x00{"plan_id":"P","seq":0,"t_exec":1.0,"p":[0,0],"v":[0,0],"a":[0,0]}',
              b'\x01{"t":1.0,"p":[0,0],"yaw":0}'],
    "plan": [b'{"id":"0123456789abcdef","status":"optimal","samples":{"t":[0,1],"rate_hz":1},"vehicle":{"cells":[]}}'],
    "request": [b'{"vehicle":"four_cell","goal":{"d":[1,0]},"corridor":[{"vertices":[[-2,-2],[2,-2],[2,2],[-2,2]]}],"method":"linear"}'],
    "map": [b"P5\n4 4\n255\n" + bytes([254] * 16), b"image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
            b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x04\x00\x00\x00\x04\x08\x00\x00\x00\x00"],
    "inline_map": [b"P5\n40 30\n255\n" + bytes([254] * 1200), b"P2\n2 2\n255\n254 254 254 254\n"],
    "export": [bytes(16), b"\x00\x00\x00\x00\x00\x004@" + bytes(8)],
}


def save(target: str, data: bytes) -> Path:
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{hashlib.sha1(data).hexdigest()}.bin"
    path.write_bytes(data)
    return path


def run(target: str, runs: int, seed: int) -> int:
    import atheris

    fn = TARGETS[target]

    def one(data: bytes) -> None:
        try:
            fn(data)
        except Exception:
            path = save(target, data)
            print(f"fuzz_atheris: {target}: input saved as {path.relative_to(ROOT)}", file=sys.stderr)
            raise

    with atheris.instrument_imports():
        import firmware_iface.codec  # noqa: F401
        import planner.maps.image  # noqa: F401
        import planner.maps.occupancy  # noqa: F401
        import runtime.streaming.streamer  # noqa: F401
        import runtime.vehicle.agent  # noqa: F401
        import runtime.wire  # noqa: F401
    import tempfile

    seeds_dir = Path(tempfile.mkdtemp(prefix=f"atugv-atheris-{target}-"))  # libFuzzer grows it
    for k, s in enumerate(SEEDS[target]):
        (seeds_dir / f"seed{k}").write_bytes(s)
    # libFuzzer writes its own artifacts (crash-*, slow-unit-*) into the working directory unless
    # told otherwise; ours are saved by save() above, so its go to the temporary folder
    argv = [sys.argv[0], f"-runs={runs}", f"-seed={seed}", "-max_len=512",
            f"-artifact_prefix={seeds_dir}/", str(seeds_dir)]
    atheris.Setup(argv, one)
    atheris.Fuzz()  # exits the process: 0 after -runs, 1 (via the exception) on a finding
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("target", choices=[*TARGETS, "all"])
    p.add_argument("--runs", type=int, default=20000)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    if args.target == "all":  # one process per target: atheris.Fuzz() never returns
        import subprocess

        worst = 0
        for t in TARGETS:
            rc = subprocess.call([sys.executable, __file__, t, "--runs", str(args.runs), "--seed", str(args.seed)])
            print(f"fuzz_atheris: {t}: exit {rc}", file=sys.stderr)
            worst = max(worst, rc)
        return worst
    return run(args.target, args.runs, args.seed)


if __name__ == "__main__":
    sys.exit(main())
