#!/usr/bin/env python3
"""Write the generated two-rooms map of issue 23 (PNG + YAML, ``map_server`` format) and a request on it.

    python scripts/two_rooms_map.py OUT_DIR [--door 1.3] [--no-table]
    atugv regions OUT_DIR/two_rooms_door130.yaml --start 1.5,1.5 --goal 9.3,5.3
    atugv plan OUT_DIR/two_rooms_door130.toml

A 10 x 6 m floor at 5 cm, two rooms joined by a doorway (default 1.3 m) in a 0.2 m wall at
x = 5 m, a table in the left room (``planner.maps.examples``); the request takes the four-cell
vehicle from (1.5, 1.5) to the right room's far corner (9.3, 5.3).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planner.atomic import write_bytes_atomic  # noqa: E402
from planner.maps.examples import TwoRooms, write_two_rooms  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--door", type=float, default=TwoRooms.door_m, help="doorway width (m), whole 5 cm pixels")
    ap.add_argument("--no-table", action="store_true")
    args = ap.parse_args(argv)
    spec = TwoRooms(door_m=args.door, tables=() if args.no_table else TwoRooms.tables)
    name = f"two_rooms_door{round(args.door * 100)}"
    yaml_path = write_two_rooms(args.out, name, spec)
    request = (f'vehicle = "four_cell"\nmap = "{yaml_path.name}"\n\n[start]\nd = [1.5, 1.5]\n\n[goal]\nd = [9.3, 5.3]\n')
    req_path = write_bytes_atomic(args.out / f"{name}.toml", request.encode())
    print(yaml_path)
    print(req_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
