"""Draw the Foxglove scene of an MCAP file (a run log or ``atugv export``) as a PNG picture.

    python scripts/render_scene.py RUN.mcap -o PICTURE.png [--at SECONDS] [--title TEXT]

``--at``: seconds after the file's first message (default: its middle). The README's picture
(docs/img/door_scene.png) is ``runs/<demo>/run.mcap`` of ``make run`` drawn this way.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from planner.errors import AtugvError
    from planner.views.scene_render import render_scene

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mcap", type=Path)
    from planner.cli_options import add_output

    add_output(p, "render_scene", "PNG", required=True, type=Path, old=("--out",), dest="out", help="the picture to write")
    p.add_argument("--at", type=float, default=None, metavar="SECONDS")
    p.add_argument("--title", default=None)
    args = p.parse_args()
    try:
        out = render_scene(args.mcap, args.out, args.at, title=args.title)
    except AtugvError as exc:
        print(f"render_scene: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
