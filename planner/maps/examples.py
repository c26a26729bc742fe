"""Generated example maps: two rooms joined by a doorway, a table near it (``map_server`` PNG + YAML).

``two_rooms_pixels`` draws a ``width_m`` x ``height_m`` floor at ``resolution`` (m/pixel):
outer walls ``wall_m`` thick, an inner wall of the same thickness at ``wall_x_m`` with a doorway
``door_m`` wide centred at ``door_y_m``, and tables (x0, y0, x1, y1) (m). Every edge lies on
the pixel grid (coordinates are rounded to whole pixels), so the doorway is exactly
``round(door_m / resolution)`` pixels wide. ``write_two_rooms`` writes ``NAME.png`` and
``NAME.yaml`` (atomically, ``planner.atomic``). Units: m.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FREE, BLOCKED = 254, 0


@dataclass(frozen=True)
class TwoRooms:
    """A floor of two rooms (see the module); the defaults are the 10 x 6 m map with a 1.3 m
    doorway of issue 23 (the four-cell vehicle needs 1.10 m)."""

    width_m: float = 10.0
    height_m: float = 6.0
    resolution: float = 0.05
    wall_m: float = 0.1
    wall_x_m: float = 5.0  # the inner wall's left face (m)
    door_m: float = 1.3
    door_y_m: float = 3.0  # the doorway's centre (m)
    tables: tuple[tuple[float, float, float, float], ...] = ((2.6, 3.9, 3.8, 4.7),)


def two_rooms_pixels(spec: TwoRooms = TwoRooms()) -> np.ndarray:
    """(H, W) uint8 grey levels, row 0 at the top (254 free, 0 blocked)."""
    res = spec.resolution

    def px(v: float) -> int:
        return int(round(v / res))

    w, h = px(spec.width_m), px(spec.height_m)
    img = np.full((h, w), FREE, dtype=np.uint8)
    t = max(1, px(spec.wall_m))

    def block(x0: float, y0: float, x1: float, y1: float) -> None:
        c0, c1 = max(0, px(x0)), min(w, px(x1))
        r0, r1 = max(0, h - px(y1)), min(h, h - px(y0))  # world y grows upwards, rows downwards
        img[r0:r1, c0:c1] = BLOCKED

    img[:t], img[-t:], img[:, :t], img[:, -t:] = BLOCKED, BLOCKED, BLOCKED, BLOCKED
    x0 = spec.wall_x_m
    d0 = px(spec.door_y_m - spec.door_m / 2) * res
    d1 = d0 + px(spec.door_m) * res
    block(x0, 0.0, x0 + spec.wall_m * 2, d0)  # the inner wall is twice the outer one (0.2 m)
    block(x0, d1, x0 + spec.wall_m * 2, spec.height_m)
    for tx0, ty0, tx1, ty1 in spec.tables:
        block(tx0, ty0, tx1, ty1)
    return img


def write_two_rooms(folder: Path, name: str, spec: TwoRooms = TwoRooms()) -> Path:
    """Write ``folder/NAME.png`` and ``folder/NAME.yaml`` (``map_server``, origin (0, 0)); the YAML's path."""
    from PIL import Image

    from planner.atomic import write_bytes_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    Image.fromarray(two_rooms_pixels(spec), mode="L").save(buf, format="PNG")
    write_bytes_atomic(folder / f"{name}.png", buf.getvalue())
    yaml_text = (f"image: {name}.png\nmode: trinary\nresolution: {spec.resolution:g}\norigin: [0.0, 0.0, 0]\n"
                 "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    path = folder / f"{name}.yaml"
    write_bytes_atomic(path, yaml_text.encode())
    return path


__all__ = ["TwoRooms", "two_rooms_pixels", "write_two_rooms"]
