"""Occupancy grids: a ROS ``map_server`` map (YAML + PGM/PNG) as a boolean obstacle grid.

The YAML keys are those of ``map_server`` (ROS 2 Navigation): ``image`` (path relative to the
YAML file), ``resolution`` (m/pixel), ``origin`` [x, y, yaw] (m, m, rad: the lower-left
pixel's corner; a non-zero yaw is refused), ``negate``, ``occupied_thresh``, ``free_thresh``,
``mode`` (``trinary`` default, ``scale`` or ``raw``). As ``map_server`` does, a pixel's
occupancy is ``p = (255 - v) / 255`` (``v`` / 255 with ``negate``; colour pixels are averaged):
occupied when ``p > occupied_thresh``, free when ``p < free_thresh``, unknown otherwise; in
``raw`` mode the pixel value is the occupancy in percent (0-100) and anything else is unknown.
Unknown pixels are obstacles unless ``unknown="free"``. Row 0 of ``occupied`` is the image's
top row; world y grows upwards. Units: m.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from planner.errors import BadInput, one_line
from planner.settings import BOUNDS

INLINE_MAX_PIXELS = 4_000_000  # an inline map (a request to the service): 2000 x 2000 pixels
# (every map, inline or a file, also within settings.WorkBounds.max_map_pixels: the memory it takes to plan on)


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """``occupied`` (H, W) bool (row 0 at the top), ``resolution`` (m/pixel), ``origin`` (x, y)
    of the lower-left corner (m), the image's SHA-256 ``digest`` and where it came from."""

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float]
    digest: str
    source: str

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape[0], self.occupied.shape[1]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the map (m)."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, y0, x0 + w * self.resolution, y0 + h * self.resolution

    def center(self, row: np.ndarray | int, col: np.ndarray | int) -> np.ndarray:
        """World (x, y) (m) of pixel centres, shape (..., 2)."""
        h = self.shape[0]
        x = self.origin[0] + (np.asarray(col) + 0.5) * self.resolution
        y = self.origin[1] + (h - np.asarray(row) - 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def pixel(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the pixel holding world point (x, y); may be outside the grid."""
        h = self.shape[0]
        col = math.floor((x - self.origin[0]) / self.resolution)
        row = h - 1 - math.floor((y - self.origin[1]) / self.resolution)
        return row, col

    def is_free_at(self, x: float, y: float) -> bool:
        row, col = self.pixel(x, y)
        h, w = self.shape
        return 0 <= row < h and 0 <= col < w and not bool(self.occupied[row, col])


def _number(table: dict, key: str, where: str, lo: float, hi: float, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise BadInput(f"{where}.{key}: required")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise BadInput(f"{where}.{key}: expected a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


MAP_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode")


def load_map(path: str | Path, *, unknown: Literal["obstacle", "free"] = "obstacle", root: Path | None = None) -> OccupancyGrid:
    """Read a ``map_server`` YAML file and its image; ``BadInput`` naming the file and key.
    With ``root`` (the planner service's maps folder) the image must be a file inside it."""
    from planner.maps.image import decode_levels, read_map_file

    path = Path(path)
    where = f"map {path}"
    table = _yaml_table(read_map_file(path, where, BOUNDS.max_map_text_bytes), where)
    unknown_keys = sorted(set(table) - set(MAP_KEYS))
    if unknown_keys:
        raise BadInput(f"{where}.{one_line(str(unknown_keys[0]))}: unknown key (allowed: {', '.join(MAP_KEYS)})")
    if not isinstance(table.get("image"), str) or not table["image"]:
        raise BadInput(f"{where}.image: required, a path to a PGM or PNG image")
    resolution = _number(table, "resolution", where, 1e-4, 100.0)
    origin = table.get("origin", [0.0, 0.0, 0.0])
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(isinstance(o, (int, float)) and not isinstance(o, bool) and math.isfinite(o) for o in origin)):
        raise BadInput(f"{where}.origin: expected [x, y, yaw] numbers, got {one_line(repr(origin))[:80]}")
    if abs(origin[2]) > 1e-9:
        raise BadInput(f"{where}.origin: yaw {origin[2]} rad: rotated maps are not supported (rotate the image)")
    negate = table.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise BadInput(f"{where}.negate: expected 0 or 1, got {one_line(repr(negate))[:40]}")
    occ = _number(table, "occupied_thresh", where, 0.0, 1.0, 0.65)
    free = _number(table, "free_thresh", where, 0.0, 1.0, 0.25)
    if not free < occ:
        raise BadInput(f"{where}: free_thresh {free} must be below occupied_thresh {occ}")
    mode = table.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise BadInput(f"{where}.mode: '{one_line(str(mode))[:40]}' is not one of: trinary, scale, raw")
    image = _image_path(path, table["image"], f"{where}.image", root)
    decoded = decode_levels(read_map_file(image, f"{where}.image", BOUNDS.max_map_file_bytes), f"{where}.image: {image}")
    return grid_from_values(decoded.levels, resolution, (float(origin[0]), float(origin[1])), negate=bool(negate),
                            occupied_thresh=occ, free_thresh=free, mode=mode, unknown=unknown, digest=decoded.digest,
                            source=str(path), scale=decoded.scale)


def _yaml_table(data: bytes, where: str) -> dict:
    """The table of a map YAML file's bytes; ``BadInput`` for anything but a UTF-8 YAML table."""
    import yaml

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise BadInput(f"{where}: not a UTF-8 text file (a map is given by its YAML file, e.g. depot.yaml, not its image)") from None
    if "\x00" in text:
        raise BadInput(f"{where}: not a text file (it contains NUL bytes)")
    try:
        table = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BadInput(f"{where}: not valid YAML: {one_line(str(exc).splitlines()[0])[:120]}") from None
    except RecursionError:
        raise BadInput(f"{where}: not valid YAML: nested too deeply") from None
    if not isinstance(table, dict):
        raise BadInput(f"{where}: expected a table of {', '.join(MAP_KEYS)}")
    return table


def _image_path(yaml_path: Path, image: str, where: str, root: Path | None) -> Path:
    """The image file a map YAML names (relative to the YAML); with ``root``, it must lie inside
    that folder, and the refusal is the same whether or not the file exists."""
    if "\x00" in image:
        raise BadInput(f"{where}: the path contains a NUL character")
    path = yaml_path.parent / image
    if root is None:
        return path
    folder = Path(root).resolve()
    resolved = path.resolve()
    if folder not in resolved.parents:
        raise BadInput(f"{where}: '{one_line(image)[:200]}' is outside the service's maps folder; a map's image must be a file in it")
    return resolved


def decode_image(data: bytes, where: str, max_pixels: int | None = None) -> tuple[np.ndarray, str]:
    """(H, W) pixel values (colour: the channels' mean) of a PNG/PGM file's bytes, and their
    SHA-256; ``BadInput`` naming ``where`` for any other format or an image beyond
    ``max_pixels`` (and ``WorkBounds.max_map_pixels``), checked from the header before decoding."""
    from planner.maps.image import decode_levels

    decoded = decode_levels(data, where, max_pixels)
    return decoded.levels / float(decoded.scale), decoded.digest


def grid_from_values(values: np.ndarray, resolution: float, origin: tuple[float, float], *, negate: bool = False,
                     occupied_thresh: float = 0.65, free_thresh: float = 0.25, mode: str = "trinary",
                     unknown: str = "obstacle", digest: str = "", source: str = "", scale: int = 1) -> OccupancyGrid:
    """The grid of 8-bit pixel ``values`` (H, W) as ``map_server`` reads them (see the module).
    Integer ``values`` are levels whose value is ``values / scale`` (``planner.maps.image``): each
    level is classified once and the grid looked up (one byte per pixel, no float copy)."""
    v = np.asarray(values)
    if v.ndim != 2 or v.size == 0:
        raise BadInput(f"map {source}: image must be a non-empty 2-D grid, got shape {v.shape}")
    if v.dtype.kind == "u" and v.dtype.itemsize <= 2:
        lut = _blocked(np.arange(int(v.max()) + 1, dtype=float) / scale, negate, occupied_thresh, free_thresh, mode, unknown)
        blocked = lut[v]
    else:
        blocked = _blocked(v.astype(float, copy=False), negate, occupied_thresh, free_thresh, mode, unknown)
    if not (~blocked).any():
        raise BadInput(f"map {source}: no free pixel (thresholds occupied {occupied_thresh}, free {free_thresh}, "
                       f"unknown pixels {'blocked' if unknown == 'obstacle' else 'free'})")
    return OccupancyGrid(blocked, float(resolution), origin, digest, source)


def _blocked(v: np.ndarray, negate: bool, occupied_thresh: float, free_thresh: float, mode: str, unknown: str) -> np.ndarray:
    """Blocked pixels of the values ``v`` (any shape): occupied, or unknown unless ``unknown == "free"``."""
    if mode == "raw":
        occupied = v > occupied_thresh * 100.0
        is_unknown = v > 100.0
    else:
        p = v / 255.0 if negate else (255.0 - v) / 255.0
        occupied = p > occupied_thresh
        is_unknown = ~occupied & ~(p < free_thresh)
    return occupied | is_unknown if unknown == "obstacle" else occupied


def grid_from_polygons(boundary: Any, obstacles: Any, resolution: float = 0.05, *, digest: str = "",
                       source: str = "") -> OccupancyGrid:
    """Rasterize a floor plan: the free space inside the polygon ``boundary`` minus the polygons
    ``obstacles`` (vertices in m), at ``resolution`` (m/pixel), on the safe side: a pixel is
    blocked when its square may touch an obstacle or leave the boundary (each is grown by half
    a pixel's diagonal before the pixel centres are tested)."""
    import shapely
    from shapely.geometry import Polygon

    where = f"map {source}" if source else "map"
    if not (isinstance(resolution, (int, float)) and math.isfinite(resolution) and 1e-4 <= resolution <= 100):
        raise BadInput(f"{where}.resolution: expected a number in [0.0001, 100], got {resolution!r}")
    try:
        outer = Polygon(boundary)
        holes = [Polygon(o) for o in obstacles]
    except (ValueError, TypeError) as exc:
        raise BadInput(f"{where}: polygons need at least three [x, y] vertices ({exc})") from None
    if not outer.is_valid or outer.area <= 0:
        raise BadInput(f"{where}.boundary: not a simple polygon with an area")
    for k, h in enumerate(holes):
        if not h.is_valid or h.area <= 0:
            raise BadInput(f"{where}.obstacles[{k}]: not a simple polygon with an area")
    x0, y0, x1, y1 = outer.bounds
    if not all(math.isfinite(b) and abs(b) < 1e12 for b in outer.bounds):
        raise BadInput(f"{where}.boundary: vertices beyond 1e12 m or not finite")
    w, h = math.ceil((x1 - x0) / resolution), math.ceil((y1 - y0) / resolution)
    if w * h > BOUNDS.max_map_pixels:
        raise BadInput(f"{where}: {w} x {h} pixels at {resolution:g} m, more than {BOUNDS.max_map_pixels} "
                       f"(a map takes about {BOUNDS.map_bytes_per_pixel} bytes of memory per pixel to plan on)")
    grow = resolution * math.sqrt(0.5)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    xs = x0 + (cols + 0.5) * resolution
    ys = y0 + (h - rows - 0.5) * resolution
    inside = shapely.contains_xy(outer.buffer(-grow), xs, ys)
    blocked = ~inside
    if holes:
        blocked |= shapely.contains_xy(shapely.union_all(holes).buffer(grow), xs, ys)
    if not (~blocked).any():
        raise BadInput(f"{where}: no free pixel inside the boundary at {resolution:g} m")
    return OccupancyGrid(blocked, float(resolution), (float(x0), float(y0)), digest, source)


def load_polygon_map(path: str | Path) -> OccupancyGrid:
    """A floor-plan file (TOML or JSON): ``boundary`` (vertices, m), ``obstacles`` (each a
    table with ``vertices``, or a vertex list) and ``resolution`` (m/pixel, default 0.05);
    rasterized by ``grid_from_polygons``."""
    from planner.formats.schema import load_table_file
    from planner.maps.image import read_map_file

    path = Path(path)
    digest = hashlib.sha256(read_map_file(path, f"map {path}", BOUNDS.max_map_text_bytes)).hexdigest()
    table = load_table_file(path)
    allowed = ("boundary", "obstacles", "resolution")
    extra = sorted(set(table) - set(allowed))
    if extra:
        raise BadInput(f"map {path}.{extra[0]}: unknown key (allowed: {', '.join(allowed)})")
    if "boundary" not in table:
        raise BadInput(f"map {path}.boundary: required (the outer walls' vertices)")
    obstacles = []
    for k, ob in enumerate(table.get("obstacles", [])):
        if isinstance(ob, dict):  # [[obstacles]] vertices = [...] (TOML), or {"vertices": [...]}
            if set(ob) != {"vertices"}:
                raise BadInput(f"map {path}.obstacles[{k}]: expected a table with vertices only, got keys {sorted(ob)}")
            ob = ob["vertices"]
        obstacles.append(ob)
    return grid_from_polygons(table["boundary"], obstacles, table.get("resolution", 0.05), digest=digest, source=str(path))


def load_any_map(path: str | Path, *, unknown: Literal["obstacle", "free"] = "obstacle", root: Path | None = None) -> OccupancyGrid:
    """A map_server YAML file (``.yaml``/``.yml``) or a floor-plan file (``.toml``/``.json``);
    with ``root``, a YAML's image must be a file inside that folder."""
    if "\x00" in str(path):
        raise BadInput("map: the path contains a NUL character")
    suffix = Path(path).suffix.lower()
    if suffix in (".toml", ".json"):
        return load_polygon_map(path)
    return load_map(path, unknown=unknown, root=root)


def grid_summary(grid: OccupancyGrid) -> dict[str, Any]:
    h, w = grid.shape
    return {"source": grid.source, "digest": grid.digest, "pixels": [w, h], "resolution": grid.resolution,
            "origin": list(grid.origin), "free_fraction": float((~grid.occupied).mean())}


__all__ = ["MAP_KEYS", "OccupancyGrid", "decode_image", "grid_from_polygons", "grid_from_values", "grid_summary",
           "load_any_map", "load_map", "load_polygon_map"]
