#!/usr/bin/env python3
"""Memory per pixel of planning on a map: where ``WorkBounds.map_bytes_per_pixel`` comes from.

For maze maps of several sizes (corridors of 2.7 m, walls of 0.3 m, 5 cm pixels: nearly every
pixel free, the worst case of the route graph), each measurement in a fresh process:

- **pipeline**: the peak RSS growth (``ru_maxrss``) of ``request_from_table`` on a request with
  the map inline (base64 decoding, PNG decoding, grid, clearance, route, regions), per pixel;
- **route graph**: the peak traced allocation (``tracemalloc``) of the route search alone, with
  the graph built as a COO matrix of the steps per direction and converted (the baseline, as it
  was) and built in place as CSR (``planner.maps.regions._step_graph``), per pixel.

Writes its section ``map_memory`` of bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import random
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

CELL, WALL, RES = 60, 6, 0.05  # pixels of a maze cell and of its walls, m/pixel


def maze_png(n: int, seed: int = 1) -> tuple[bytes, int]:
    """A maze of n x n pixels (a random spanning tree of CELL-pixel cells) as PNG bytes, and its cells per side."""
    import numpy as np
    from PIL import Image

    k = n // CELL
    px = np.zeros((n, n), np.uint8)
    rnd = random.Random(seed)
    seen, stack = {(0, 0)}, [(0, 0)]
    px[WALL:CELL, WALL:CELL] = 254
    while stack:
        i, j = stack[-1]
        nb = [(i + a, j + b) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1)) if 0 <= i + a < k and 0 <= j + b < k and (i + a, j + b) not in seen]
        if not nb:
            stack.pop()
            continue
        a, b = rnd.choice(nb)
        seen.add((a, b))
        px[min(i, a) * CELL + WALL:(max(i, a) + 1) * CELL, min(j, b) * CELL + WALL:(max(j, b) + 1) * CELL] = 254
        stack.append((a, b))
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, "PNG")
    return buf.getvalue(), k


def ends(n: int, k: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Start (the top-left cell) and goal (the bottom-right cell) centres (m)."""
    c = (CELL / 2 + WALL / 2) * RES
    top = n * RES
    return (c, top - c), ((k - 1) * CELL * RES + c, top - (k - 1) * CELL * RES - c)


def measure_pipeline(n: int) -> dict:
    import base64
    import resource

    # every module the pipeline loads, before the baseline (a small map's figure is otherwise theirs)
    import PIL.Image  # noqa: F401
    import PIL.PngImagePlugin  # noqa: F401
    import scipy.ndimage  # noqa: F401
    import scipy.sparse.csgraph  # noqa: F401
    import scipy.spatial  # noqa: F401
    import shapely  # noqa: F401

    import planner.maps.occupancy as occ
    import planner.maps.regions  # noqa: F401
    import planner.request.feasibility  # noqa: F401
    from planner.errors import AtugvError
    from planner.request.parse import request_from_table
    from planner.settings import BOUNDS

    data, k = maze_png(n)
    start, goal = ends(n, k)
    occ.INLINE_MAX_PIXELS = BOUNDS.max_map_pixels  # measure beyond the inline bound too
    table = {"vehicle": "four_cell", "start": {"d": list(start)}, "goal": {"d": list(goal)},
             "map": {"image_base64": base64.b64encode(data).decode(), "resolution": RES}}
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    try:
        outcome = f"{len(request_from_table(table, allow_paths=False).corridor)} regions"
    except AtugvError as exc:
        outcome = type(exc).__name__
    took = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"bytes_per_pixel": (peak - base) * 1024 / (n * n), "s": took, "outcome": outcome, "png_bytes": len(data)}


def _coo_route(grid, clearance, start, goal, w_min, settings):
    """The baseline: the route search with its graph built as COO and converted (as before)."""
    import math

    import numpy as np
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    h, w = grid.shape
    free = ~grid.occupied
    idx = -np.ones((h, w), dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    penalty = np.where(clearance < w_min / 2, settings.squeeze_penalty,
                       1.0 + np.clip((w_min - clearance) / w_min, 0.0, 1.0) * settings.prefer_clearance)
    rows, cols, costs = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        here = (slice(max(0, -dr), h - max(0, dr)), slice(max(0, -dc), w - max(0, dc)))
        there = (slice(max(0, dr), h + min(0, dr)), slice(max(0, dc), w + min(0, dc)))
        ia, ib = idx[here], idx[there]
        ok = (ia >= 0) & (ib >= 0)
        rows.append(ia[ok])
        cols.append(ib[ok])
        costs.append(math.hypot(dr, dc) * grid.resolution * 0.5 * (penalty[here][ok] + penalty[there][ok]))
    n = int(free.sum())
    graph = coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    sr, sc = grid.pixel(*start)
    gr, gc = grid.pixel(*goal)
    dist, _ = dijkstra(graph, directed=False, indices=int(idx[sr, sc]), return_predecessors=True)
    return dist[int(idx[gr, gc])]


def measure_route(n: int, variant: str) -> dict:
    import tracemalloc

    import numpy as np

    from planner.maps.image import decode_levels
    from planner.maps.occupancy import grid_from_values
    from planner.maps.regions import RegionSettings, clearance_map, route

    data, k = maze_png(n)
    start, goal = ends(n, k)
    d = decode_levels(data, "maze", max_pixels=n * n)
    grid = grid_from_values(d.levels, RES, (0.0, 0.0), scale=d.scale)
    clearance = clearance_map(grid)
    tracemalloc.start()
    t0 = time.perf_counter()
    if variant == "coo":
        _coo_route(grid, clearance, start, goal, 1.2, RegionSettings())
    else:
        route(grid, clearance, start, goal, 1.2, RegionSettings())
    took = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    del np
    return {"bytes_per_pixel": peak / (n * n), "s": took}


def child(kind: str, n: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, __file__, "--child", kind, str(n)], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 3000])
    p.add_argument("--child", nargs=2, metavar=("KIND", "N"), help=argparse.SUPPRESS)
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    if args.child:
        kind, n = args.child[0], int(args.child[1])
        print(json.dumps(measure_pipeline(n) if kind == "pipeline" else measure_route(n, kind)))
        return 0
    from planner.settings import BOUNDS

    load0 = os.getloadavg()[0]
    rows = []
    for n in args.sizes:
        pipe = child("pipeline", n)
        coo, csr = child("coo", n), child("csr", n)
        rows.append(f"| {n} x {n} | {pipe['png_bytes']} | {pipe['bytes_per_pixel']:.0f} | {pipe['s']:.2f} ({pipe['outcome']}) | "
                    f"{coo['bytes_per_pixel']:.0f} | {csr['bytes_per_pixel']:.0f} | x{coo['bytes_per_pixel'] / csr['bytes_per_pixel']:.2f} |")
        print(rows[-1], flush=True)
    md = "\n".join([
        "## Memory per pixel of planning on a map (`bench/map_memory_bench.py`)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; {time.strftime('%Y-%m-%d %H:%M')}; "
        f"load average at start {load0:.1f}, at end {os.getloadavg()[0]:.1f}. Maze maps (2.7 m corridors, 5 cm pixels), "
        "inline PNG; each figure from a fresh process.",
        "",
        "| map | PNG bytes | pipeline peak RSS B/pixel | pipeline s | route graph as COO (baseline) B/pixel | route graph built as CSR B/pixel | ratio |",
        "|---|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"The bound: `WorkBounds.map_bytes_per_pixel` = {BOUNDS.map_bytes_per_pixel} (the largest pipeline figure with a margin) "
        f"and `map_memory_mb` = {BOUNDS.map_memory_mb} give `max_map_pixels` = {BOUNDS.max_map_pixels:,} "
        "(checked from the image's header before decoding; inline maps also at most 4,000,000).",
    ])
    if not args.no_write:
        from results_md import update_section

        update_section("map_memory", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
