"""A request's ``map``: the occupancy grid it names (inline or a file) and the corridor found on it.

Two steps, so that a service can check a map query cheaply where it receives it and do the
heavy work (decoding, routing, regions) where its memory and time are bounded:
``check_map_spec`` reads only what is bounded — the base64 text, the image's header (format and
declared size, ``planner.maps.image``), the path of a map in the service's maps folder — and
``corridor_from_spec`` decodes the map and finds the corridor. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.errors import BadInput, Infeasible, one_line
from planner.formats.tables import MapTable
from planner.model.corridor import region_from_table


def map_spec(value: Any) -> MapTable:
    """The request's ``map`` as a table (a bare string is its path)."""
    return value if isinstance(value, MapTable) else MapTable(path=str(value))


def _inline_bytes(spec: MapTable) -> bytes:
    import base64
    import binascii

    if abs(spec.origin[2]) > 1e-9:
        raise BadInput(f"map.origin: yaw {spec.origin[2]} rad: rotated maps are not supported (rotate the image)")
    if not spec.free_thresh < spec.occupied_thresh:
        raise BadInput(f"map: free_thresh {spec.free_thresh} must be below occupied_thresh {spec.occupied_thresh}")
    assert spec.image_base64 is not None
    try:
        return base64.b64decode(spec.image_base64, validate=True)
    except (binascii.Error, ValueError):
        raise BadInput("map.image_base64: not valid base64") from None


def check_map_spec(spec: MapTable, allow_paths: bool, map_dir: Path | None, base_dir: Path | None = None) -> None:
    """The cheap, bounded checks of a map (no decoding, no routing): an inline image's base64,
    format and declared size; a map path's place (``served_map_path`` for the service)."""
    from planner.maps.image import check_pixels, image_header
    from planner.maps.occupancy import INLINE_MAX_PIXELS

    if spec.image_base64 is not None:
        check_pixels(image_header(_inline_bytes(spec), "map.image_base64"), "map.image_base64", INLINE_MAX_PIXELS)
    else:
        map_file(spec, allow_paths, map_dir, base_dir)


def map_file(spec: MapTable, allow_paths: bool, map_dir: Path | None, base_dir: Path | None) -> Path:
    """The file of a map given by its path: inside ``map_dir`` for the service (``allow_paths``
    False), else relative to the request file's folder ``base_dir``."""
    assert spec.path is not None
    if "\x00" in spec.path:
        raise BadInput("map.path: the path contains a NUL character")
    if not allow_paths:
        if map_dir is None:
            raise BadInput("map.path: this planner service has no maps folder; send the image inline "
                           "(map.image_base64 with its resolution and origin)")
        return served_map_path(spec.path, map_dir)
    path = Path(spec.path)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    return path


def inline_grid(spec: MapTable) -> Any:
    """The occupancy grid of an inline map (``map.image_base64``)."""
    from planner.maps.image import decode_levels
    from planner.maps.occupancy import INLINE_MAX_PIXELS, grid_from_values

    decoded = decode_levels(_inline_bytes(spec), "map.image_base64", max_pixels=INLINE_MAX_PIXELS)
    assert spec.resolution is not None  # MapTable requires it with image_base64
    return grid_from_values(decoded.levels, spec.resolution, (spec.origin[0], spec.origin[1]), negate=spec.negate,
                            occupied_thresh=spec.occupied_thresh, free_thresh=spec.free_thresh, mode=spec.mode,
                            unknown=spec.unknown, digest=decoded.digest, source="(inline map)", scale=decoded.scale)


def corridor_from_spec(spec: MapTable, vehicle: Any, start: tuple[float, float], goal: tuple[float, float],
                       base_dir: Path | None, allow_paths: bool, map_dir: Path | None = None, poses: tuple[Any, Any] | None = None
                       ) -> tuple[list[Any], dict[str, Any], "MapSource"]:
    """The corridor tables found on the map from ``start`` to ``goal`` (translations, m), what
    the plan records of the map, and the map kept for the next route. ``poses``: the start and
    goal ``Pose``, checked against the map first (``planner.maps.poses``)."""
    from planner.constraints import narrowest_width
    from planner.maps.occupancy import load_any_map
    from planner.maps.regions import corridor_from_map, settings_for

    if spec.image_base64 is not None:
        grid = inline_grid(spec)
        path = None
    else:
        path = map_file(spec, allow_paths, map_dir, base_dir)
        grid = load_any_map(path, unknown=spec.unknown, root=None if allow_paths else map_dir)
    ends = None
    if poses is not None:
        from planner.maps.footprint import EndCells
        from planner.maps.poses import check_pose_on_map, pose_cells

        check_pose_on_map(grid, vehicle, poses[0], "start")
        check_pose_on_map(grid, vehicle, poses[1], "goal")
        ends = EndCells(pose_cells(vehicle, poses[0]), pose_cells(vehicle, poses[1]), vehicle.cell_radius + vehicle.limits.clearance)
    w_min = narrowest_width(vehicle, vehicle.limits.clearance)
    found = corridor_from_map(grid, start, goal, w_min, settings_for(vehicle), ends=ends)
    base: dict[str, Any] = {"path": spec.path or "(inline)"}
    if path is not None:
        base["file"] = str(path.resolve())  # where the plot finds it again
    base.update(digest=grid.digest, unknown=spec.unknown, min_width=w_min)
    source = MapSource(grid, start, goal, w_min, settings_for(vehicle), base, (found.route,), (found.bottleneck[1],), ends)
    return region_tables(found), source.record(found), source


def region_tables(found: Any) -> list[Any]:
    from planner.formats.tables import RegionTable

    return [RegionTable(tuple((float(x), float(y)) for x, y in r)) for r in found.regions]


@dataclass(frozen=True, eq=False)
class MapSource:
    """The map a request's corridor was found on, kept to find the next best route when the
    planner fails on the routes in ``routes`` (``planner.maps.regions``). ``base``: what the
    plan records of the map itself (path, file, digest, unknown, min_width)."""

    grid: Any  # planner.maps.occupancy.OccupancyGrid
    start: tuple[float, float]
    goal: tuple[float, float]
    w_min: float
    settings: Any  # planner.maps.regions.RegionSettings
    base: Mapping[str, Any]
    routes: tuple[np.ndarray, ...]
    bottlenecks: tuple[tuple[float, float], ...]  # per route, its narrowest place (m)
    ends: Any = None  # planner.maps.footprint.EndCells: the start's and goal's cells

    def record(self, found: Any) -> dict[str, Any]:
        """The plan's ``map`` record of corridor ``found`` (route ``len(routes) - 1``)."""
        return {**self.base, "bottleneck": {"width": found.bottleneck[0], "at": list(found.bottleneck[1])},
                "overlaps": list(found.overlaps), "route_length": float(np.linalg.norm(np.diff(found.route, axis=0), axis=1).sum()),
                "route_index": len(self.routes) - 1}

    def may_have_next_route(self) -> bool:
        """False when no next route can be offered (``next_route`` would give None): the start
        and goal are apart in the 8-connected free pixels with ``w_min / 2`` of clearance once
        the pixels within ``w_min`` of the narrowest place of each route tried are taken out (a
        route through one of those is refused, and one through less clearance has no
        corridor). Cheap (a clearance map and a labelling, no route search)."""
        from scipy import ndimage

        from planner.constraints import MIN_SLACK_M
        from planner.maps.regions import clearance_map

        grid = self.grid
        ok = clearance_map(grid) >= (self.w_min + MIN_SLACK_M) / 2
        h, w = grid.shape
        k = int(np.ceil(self.w_min / grid.resolution))
        for b in self.bottlenecks:
            br, bc = grid.pixel(*b)
            r0, c0 = max(0, br - k), max(0, bc - k)
            rows, cols = np.mgrid[r0:min(h, br + k + 1), c0:min(w, bc + k + 1)]
            ok[r0:r0 + rows.shape[0], c0:c0 + rows.shape[1]] &= np.hypot(rows - br, cols - bc) * grid.resolution > self.w_min
        ends = [grid.pixel(*self.start), grid.pixel(*self.goal)]
        for r, c in ends:
            ok[r, c] = True
        labels, _ = ndimage.label(ok, structure=np.ones((3, 3), bool))
        a, b = (labels[r, c] for r, c in ends)
        return bool(a) and a == b

    def next_route(self, request: Any) -> Any:
        """``request`` (a ``PlanRequest``) on the next best route, away from ``routes`` (None
        when there is none: no corridor, or one through the narrowest place of a route already
        tried: where the planner failed is most likely where the vehicle squeezes most, so a new
        route passes elsewhere)."""
        from planner.maps.regions import corridor_from_map

        try:
            found = corridor_from_map(self.grid, self.start, self.goal, self.w_min, self.settings, avoid=self.routes,
                                      ends=self.ends)
        except (BadInput, Infeasible):
            return None
        if any(float(np.min(np.linalg.norm(found.route - np.asarray(b), axis=1))) <= self.w_min for b in self.bottlenecks):
            return None  # through a narrowest place already tried
        source = replace(self, routes=(*self.routes, found.route), bottlenecks=(*self.bottlenecks, found.bottleneck[1]))
        corridor = tuple(region_from_table(r, k) for k, r in enumerate(region_tables(found)))
        return replace(request, corridor=corridor, map_info=source.record(found), map_source=source)


def served_map_path(name: str, map_dir: Path) -> Path:
    """The file ``name`` (relative, e.g. ``depot.yaml``) inside the service's maps folder
    ``map_dir``; BadInput naming ``map.path`` for an absolute name, one that leaves the folder,
    or one that is not there (listing the maps it has)."""
    if "\x00" in name:
        raise BadInput("map.path: the path contains a NUL character")
    shown = one_line(name)[:200]
    given = Path(name)
    root = Path(map_dir).resolve()
    if given.is_absolute():
        raise BadInput(f"map.path: '{shown}': give a map of the service's maps folder by its name, not an absolute path")
    path = (root / given).resolve()
    if root not in path.parents:
        raise BadInput(f"map.path: '{shown}' is outside the service's maps folder")
    if not path.is_file():
        have = sorted(p.name for p in root.iterdir() if p.suffix in (".yaml", ".yml", ".toml", ".json")) if root.is_dir() else []
        raise BadInput(f"map.path: '{shown}' is not in the service's maps folder (it has: {', '.join(have) or 'none'})")
    return path


__all__ = ["MapSource", "check_map_spec", "corridor_from_spec", "inline_grid", "map_file", "map_spec", "served_map_path"]
