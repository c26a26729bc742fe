"""``atugv export PLAN.json -o PLAN.mcap [--rate HZ] [--t0 UNIX_SECONDS]``: a plan as a Foxglove scene
animation (``planner.views.scene_mcap``). Exit codes: 0 written, 2 bad input (an unreadable plan, a
bad flag, an unwritable output)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def _export(args: argparse.Namespace) -> int:
    import signal

    from planner.documents.plan_document import read_plan
    from planner.views.scene import frame_rate
    from planner.views.scene_mcap import check_export_options, export_plan

    check_export_options(args.rate, args.t0)  # before the plan is read
    # SIGTERM and SIGHUP end the export as Ctrl-C does: the temporary file is removed (exit 130)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.default_int_handler)
    doc = read_plan(args.plan)
    rate = frame_rate(doc, args.rate)
    n = export_plan(doc, args.out, rate_hz=args.rate, t0=args.t0)
    lowered = f", {rate:.3g} frames/s (at most {_frames(doc)} frames)" if rate < args.rate else ""
    print(f"atugv export: {n} messages, plan {doc.id} ({doc.duration:.2f} s){lowered} -> {args.out}", file=sys.stderr)
    return 0


def _frames(doc: Any) -> int:
    from planner.views.scene import MAX_CELL_FRAMES, MAX_FRAMES

    return min(MAX_FRAMES, MAX_CELL_FRAMES // max(1, len(doc.vehicle.ids)))


def register(subparsers: Any) -> None:
    from planner.cli_options import add_output
    from planner.views.scene_mcap import ExportSettings

    d = ExportSettings()  # the only source of the defaults
    p = subparsers.add_parser("export", help="a plan as a Foxglove 3D scene animation (MCAP)",
                              description="Write the plan's corridor, walls, paths and the vehicle over time as "
                                          "Foxglove SceneUpdate/FrameTransforms/Log messages (docs/foxglove.md, 'Files'). "
                                          "Exit 0 written, 2 bad input (an unreadable plan, a bad flag, an unwritable output).")
    p.add_argument("plan", type=Path, metavar="PLAN.json", help="the plan file to animate")
    add_output(p, "export", "PLAN.mcap", required=True, type=Path, old=("--out",), dest="out",
               help="the MCAP file to write (atomically)")
    p.add_argument("--rate", type=float, default=d.rate_hz, metavar="HZ", help=f"frames per second (default {d.rate_hz:g})")
    p.add_argument("--t0", type=float, default=d.t0, metavar="UNIX_SECONDS",
                   help=f"UNIX time of the plan's start (default {d.t0:g}: plan time)")
    p.set_defaults(handler=_export)
