"""Planning on a map: the map_server loader, the route and regions, the request's ``map`` key."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from planner.constraints import narrowest_width
from planner.errors import BadInput, Infeasible
from planner.maps.occupancy import grid_from_values, load_map
from planner.maps.regions import corridor_from_map
from planner.model.vehicle import load_vehicle
from planner.request.parse import load_request

ROOT = Path(__file__).resolve().parents[2]
MAPS = ROOT / "configs" / "maps"
FOUR = load_vehicle("four_cell")
W_FOUR = narrowest_width(FOUR, FOUR.limits.clearance)


def write_map(tmp: Path, pixels: np.ndarray, name: str = "m", suffix: str = "pgm", **yaml_keys) -> Path:
    Image.fromarray(pixels.astype(np.uint8)).save(tmp / f"{name}.{suffix}")
    keys = {"image": f"{name}.{suffix}", "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
            "occupied_thresh": 0.65, "free_thresh": 0.25, **yaml_keys}
    path = tmp / f"{name}.yaml"
    path.write_text("\n".join(f"{k}: {json.dumps(v)}" for k, v in keys.items()) + "\n")
    return path


# --- the loader -----------------------------------------------------------------------------


@pytest.mark.parametrize("name, shape, origin, free", [("depot", (307, 604), (0.0, 0.0), (0.95, 0.99)),
                                                       ("tb3_sandbox", (384, 384), (-10.0, -10.0), (0.03, 0.08))])
def test_shipped_maps_load(name, shape, origin, free):
    g = load_map(MAPS / f"{name}.yaml")
    assert g.shape == shape and g.resolution == 0.05 and g.origin == origin
    assert free[0] < (~g.occupied).mean() < free[1]
    assert len(g.digest) == 64
    # unknown pixels as free gives more free space on the mostly unknown sandbox
    assert (~load_map(MAPS / f"{name}.yaml", unknown="free").occupied).mean() >= (~g.occupied).mean()


def test_pixel_values_thresholds_negate_and_orientation(tmp_path):
    px = np.array([[0, 254, 205], [254, 254, 254]])  # occupied, free, unknown / free row below
    g = load_map(write_map(tmp_path, px, origin=[1.0, 2.0, 0.0], free_thresh=0.196))  # 205: p = 0.1961, unknown
    assert g.occupied.tolist() == [[True, False, True], [False, False, False]]
    # row 0 is the top of the image: the occupied pixel is at the top-left, above y = 2 + 0.05
    assert g.center(0, 0) == pytest.approx([1.025, 2.075]) and not g.is_free_at(1.02, 2.09)
    assert g.is_free_at(1.02, 2.01) and g.extent == pytest.approx((1.0, 2.0, 1.15, 2.1))
    neg = load_map(write_map(tmp_path, px, name="n", negate=1, free_thresh=0.196))  # 0 free, 254 occupied, 205 occupied
    assert neg.occupied.tolist() == [[False, True, True], [True, True, True]]
    free_unknown = load_map(write_map(tmp_path, px, name="u", free_thresh=0.196), unknown="free")
    assert not load_map(write_map(tmp_path, px, name="d")).occupied[0, 2]  # default free_thresh 0.25: 205 is free
    assert free_unknown.occupied.tolist() == [[True, False, False], [False, False, False]]


def test_png_and_raw_mode(tmp_path):
    px = np.array([[0, 100, 255], [30, 70, 0]])
    raw = load_map(write_map(tmp_path, px, suffix="png", mode="raw"))
    # raw: values are percent occupancy; > 65 occupied; > 100 unknown (blocked by default)
    assert raw.occupied.tolist() == [[False, True, True], [False, True, False]]
    rgb = np.stack([np.full((2, 2), 254)] * 3, axis=-1).astype(np.uint8)
    Image.fromarray(rgb).save(tmp_path / "c.png")
    (tmp_path / "c.yaml").write_text("image: c.png\nresolution: 0.1\norigin: [0, 0, 0]\n")
    assert not load_map(tmp_path / "c.yaml").occupied.any()


@pytest.mark.parametrize("setup, match", [
    (lambda t: (t / "m.yaml").write_text("image: nothere.pgm\nresolution: 0.05\n"), r"map .*m\.yaml\.image: cannot read .*nothere\.pgm"),
    (lambda t: ((t / "m.pgm").write_bytes(b"not an image"), (t / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\n")),
     r"m\.yaml\.image: .*m\.pgm is not a readable image"),
    (lambda t: (t / "m.yaml").write_text("image: m.pgm\nresolution: -1\n"), r"m\.yaml\.resolution: expected a number in \[0\.0001, 100\], got -1"),
    (lambda t: (t / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\ncolour: 3\n"), r"m\.yaml\.colour: unknown key \(allowed: image, resolution"),
    (lambda t: (t / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n"), r"origin: yaw 0\.5 rad: rotated maps are not supported"),
    (lambda t: (t / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\nmode: fancy\n"), r"mode: 'fancy' is not one of: trinary, scale, raw"),
    (lambda t: (t / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\nfree_thresh: 0.9\n"), r"free_thresh 0\.9 must be below occupied_thresh 0\.65"),
    (lambda t: (t / "m.yaml").write_text("{unbalanced\n"), r"m\.yaml: not valid YAML"),
    (lambda t: write_map(t, np.zeros((4, 4))), r"no free pixel"),
])
def test_bad_maps_are_refused_naming_the_key(tmp_path, setup, match):
    setup(tmp_path)
    with pytest.raises(BadInput, match=match):
        load_map(tmp_path / "m.yaml")


def test_an_inline_map_is_bounded_before_it_is_decoded():
    import base64
    import io

    from planner.request.parse import request_from_table

    buf = io.BytesIO()
    Image.new("L", (2500, 2000), 254).save(buf, format="PNG")  # 5 M pixels in a few kB
    table = {"vehicle": "four_cell", "goal": {"d": [1.0, 1.0]},
             "map": {"image_base64": base64.b64encode(buf.getvalue()).decode(), "resolution": 0.05}}
    with pytest.raises(BadInput, match=r"map\.image_base64: 2500 x 2000 pixels, more than 4000000"):
        request_from_table(table, allow_paths=False)


def test_map_grid_values_must_be_2d():
    with pytest.raises(BadInput, match=r"image must be a non-empty 2-D grid"):
        grid_from_values(np.zeros(3), 0.05, (0.0, 0.0))


# --- route and regions ----------------------------------------------------------------------


def blocked_union(grid):
    r, c = np.nonzero(grid.occupied)
    centres = grid.center(r, c)
    h = grid.resolution / 2
    return unary_union([box(x - h, y - h, x + h, y + h) for x, y in centres])


@pytest.mark.parametrize("start, goal", [((2.0, 7.5), (28.0, 7.5)), ((17.0, 1.2), (19.0, 9.2)), ((2.0, 2.0), (26.0, 13.0)),
                                         ((23.23, 12.93), (6.78, 8.83))])
@pytest.mark.parametrize("segments", [False, True], ids=["point-seeds", "segment-seeds"])
def test_depot_regions_are_free_and_overlap_by_the_minimum_width(start, goal, segments):
    """Both ways of seeding regions (a route point; a straight stretch of the route) give
    regions free of blocked pixels whose consecutive overlaps are at least the minimum width."""
    from dataclasses import replace

    from planner.maps.regions import settings_for

    grid = load_map(MAPS / "depot.yaml")
    # point seeds as they were: the start of each next region at the farthest route point inside
    settings = replace(settings_for(FOUR), segment_seeds=True) if segments else replace(
        settings_for(FOUR), segment_seeds=False, overlap_length_m=0.0)
    mc = corridor_from_map(grid, start, goal, W_FOUR, settings)
    blocked = blocked_union(grid)
    for k, reg in enumerate(mc.regions):
        poly = Polygon(reg)
        assert poly.is_valid and poly.area > 0
        assert poly.intersection(blocked).area < 1e-9, f"region {k} holds blocked pixels"
    assert Polygon(mc.regions[0]).contains(Polygon([start, start, start]).centroid)
    assert Polygon(mc.regions[-1]).buffer(1e-9).contains(Polygon([goal, goal, goal]).centroid)
    assert len(mc.overlaps) == len(mc.regions) - 1 and min(mc.overlaps) >= W_FOUR - 1e-9
    assert mc.bottleneck[0] >= W_FOUR


def test_a_gap_too_narrow_is_infeasible_naming_it(tmp_path):
    px = np.full((80, 120), 254)
    px[:, 58:62] = 0  # a wall across the room at x = 2.9-3.1 m
    px[30:45, 58:62] = 254  # a 0.75 m gap in it, narrower than the four-cell vehicle
    path = write_map(tmp_path, px)
    with pytest.raises(Infeasible, match=r"narrowest gap is 0\.750 m wide at \([23]\.\d\d, [12]\.\d\d\), the vehicle needs 1\.101 m"):
        corridor_from_map(load_map(path), (1.0, 2.0), (5.0, 2.0), W_FOUR)
    px[20:60, 58:62] = 254  # 2 m: passes
    mc = corridor_from_map(load_map(write_map(tmp_path, px, name="wide")), (1.0, 2.0), (5.0, 2.0), W_FOUR)
    assert mc.bottleneck[0] >= W_FOUR


def test_unreachable_goal_and_start_in_an_obstacle(tmp_path):
    px = np.full((40, 100), 254)
    px[:, 48:52] = 0  # a wall with no gap
    grid = load_map(write_map(tmp_path, px))
    with pytest.raises(Infeasible, match=r"the goal \(4\.00, 1\.00\) is not reachable from the start"):
        corridor_from_map(grid, (1.0, 1.0), (4.0, 1.0), W_FOUR)
    with pytest.raises(BadInput, match=r"start\.d \(2\.500, 1\.000\): inside the wall spanning x 2\.40-2\.60 m"):
        corridor_from_map(grid, (2.5, 1.0), (4.0, 1.0), W_FOUR)


# --- requests with a map --------------------------------------------------------------------


def test_request_with_a_map_gets_the_corridor_and_records_the_map():
    req = load_request(ROOT / "configs" / "scenarios" / "depot_crossing.toml")
    assert len(req.corridor) >= 3 and req.map_info is not None
    assert req.map_info["digest"] == load_map(MAPS / "depot.yaml").digest
    assert req.map_info["bottleneck"]["width"] >= req.map_info["min_width"]
    # the normalized request carries the corridor itself: it re-reads without the map
    assert "map" not in req.to_dict() and len(req.to_dict()["corridor"]) == len(req.corridor)


@pytest.mark.parametrize("extra, match", [
    ({"corridor": [{"vertices": [[0, 0], [1, 0], [1, 1]]}]}, r"map: give a map or a corridor, not both"),
    ({"goal": {"lambda1": 1.0, "lambda2": 1.0}}, r"goal\.d: required with a map"),
    ({"map": {"path": "depot.yaml", "unknown": "maybe"}}, r"map\.unknown: 'maybe' is not one of: free, obstacle$"),
    ({"map": {"unknown": "free"}}, r"map\.path: give the map's path or its image_base64 \(one of them\)"),
    ({"map": {"image_base64": "aGVsbG8="}}, r"map\.resolution: required with image_base64"),
    ({"map": {"image_base64": "not base64!", "resolution": 0.05}}, r"map\.image_base64: not valid base64"),
    ({"map": {"image_base64": "aGVsbG8=", "resolution": 0.05}}, r"map\.image_base64 is not a readable image"),
])
def test_map_request_errors(tmp_path, extra, match):
    from planner.request.parse import request_from_table

    table = {"vehicle": "four_cell", "map": str(MAPS / "depot.yaml"), "start": {"d": [2.0, 7.5]}, "goal": {"d": [28.0, 7.5]},
             **extra}
    with pytest.raises(BadInput, match=match):
        request_from_table(table, base_dir=tmp_path)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_depot_crossing_plans_verifies_and_stays_off_the_pixels(tmp_path):
    """End to end through the CLI: a plan, verified, whose sampled cell disks never touch a
    blocked pixel (checked against the pixels, not the regions)."""
    out = tmp_path / "plan.json"
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "plan", "depot_crossing", "-o", str(out)],
                          capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "verified    passed" in proc.stdout
    plan = json.loads(out.read_text())
    assert plan["map"]["digest"] == load_map(MAPS / "depot.yaml").digest
    from scipy.spatial import cKDTree

    grid = load_map(MAPS / "depot.yaml")
    rows, cols = np.nonzero(grid.occupied)
    centres = grid.center(rows, cols)
    tree = cKDTree(centres)
    pts = np.concatenate([np.asarray(p, float) for p in plan["samples"]["cells"].values()])
    _, near = tree.query(pts, k=8)
    gap = np.maximum(np.abs(pts[:, None, :] - centres[near]) - grid.resolution / 2, 0.0)  # to each square's edge
    worst = float(np.linalg.norm(gap, axis=2).min())
    r, clearance = plan["vehicle"]["cell_radius"], plan["limits"]["clearance"]
    assert worst >= r + clearance - 1e-6, f"a cell centre comes within {worst:.3f} m of a blocked pixel (r + clearance = {r + clearance} m)"


def test_bad_map_through_the_cli_is_one_line_exit_2(tmp_path):
    (tmp_path / "r.toml").write_text('vehicle = "four_cell"\nmap = "missing.yaml"\n[goal]\nd = [1.0, 1.0]\n')
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "plan", str(tmp_path / "r.toml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert len(lines) == 1 and "missing.yaml: cannot read" in lines[0], lines


# --- floor plans (polygons) -----------------------------------------------------------------


def test_floor_plan_is_rasterized_on_the_safe_side():
    from planner.formats.schema import load_table_file
    from planner.maps.occupancy import load_any_map

    path = MAPS / "two_rooms.toml"
    grid = load_any_map(path)
    table = load_table_file(path)
    obstacles = unary_union([Polygon(o["vertices"]) for o in table["obstacles"]])
    outer = Polygon(table["boundary"])
    r, c = np.nonzero(~grid.occupied)
    h = grid.resolution / 2
    free_squares = unary_union([box(x - h, y - h, x + h, y + h) for x, y in grid.center(r, c)])
    assert free_squares.intersection(obstacles).area < 1e-12  # no free pixel touches an obstacle
    assert outer.buffer(1e-9).contains(free_squares)  # and none leaves the walls
    assert grid.resolution == 0.05 and grid.origin == (0.0, 0.0) and len(grid.digest) == 64
    assert 0.8 < (~grid.occupied).mean() < 0.95


@pytest.mark.parametrize("text, match", [
    ('resolution = 0.05\n', r"two\.toml\.boundary: required"),
    ('boundary = [[0, 0], [4, 0], [4, 3], [0, 3]]\ncolour = 1\n', r"two\.toml\.colour: unknown key \(allowed: boundary, obstacles, resolution\)"),
    ('boundary = [[0, 0], [4, 0]]\n', r"polygons need at least three \[x, y\] vertices"),
    ('boundary = [[0, 0], [4, 0], [4, 3], [0, 3]]\n[[obstacles]]\nvertices = [[0, 0], [1, 1], [0, 1], [1, 0]]\n',
     r"obstacles\[0\]: not a simple polygon with an area"),
    ('boundary = [[0, 0], [4, 0], [4, 3], [0, 3]]\n[[obstacles]]\nvertices = [[-1, -1], [5, -1], [5, 4], [-1, 4]]\n',
     r"no free pixel inside the boundary"),
    ('boundary = [[0, 0], [4, 0], [4, 3], [0, 3]]\n[[obstacles]]\nvertices = [[1, 1], [2, 1], [2, 2]]\nheight = 1\n',
     r"obstacles\[0\]: expected a table with vertices only"),
    ('boundary = [[0, 0], [4, 0], [4, 3], [0, 3]]\nresolution = 0\n', r"resolution: expected a number in \[0\.0001, 100\], got 0"),
])
def test_bad_floor_plans(tmp_path, text, match):
    from planner.maps.occupancy import load_any_map

    (tmp_path / "two.toml").write_text(text)
    with pytest.raises(BadInput, match=match):
        load_any_map(tmp_path / "two.toml")


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_two_rooms_floor_plan_plans_and_verifies():
    from planner.api import Planner
    from planner.verification import verify_document

    req = load_request(ROOT / "configs" / "scenarios" / "two_rooms.toml")
    res = Planner().plan(req)
    assert res.plan is not None and res.status.value == "optimal", res.message
    assert verify_document(res.plan, req).passed
    assert res.plan["map"]["path"] == "../maps/two_rooms.toml"


def test_a_depot_pair_that_stalled_the_planner_on_point_seeded_regions_plans():
    """(23.23, 12.93) -> (6.78, 8.83) on the depot: with regions grown from single route points
    the convex planner stalled with corridor slack in a sliver region and IPOPT ran out of the
    10 s limit (bench/map_bench.py); regions grown from straight stretches of the route, sharing
    a vehicle's length of it, give a verified plan of the convex planner well within the limit."""
    from planner.api import Planner
    from planner.maps.regions import settings_for
    from planner.request.parse import request_from_table
    from planner.verification import verify_document

    grid = load_map(MAPS / "depot.yaml")
    start, goal = (23.23, 12.93), (6.78, 8.83)
    mc = corridor_from_map(grid, start, goal, W_FOUR, settings_for(FOUR))
    request = request_from_table({"vehicle": "four_cell", "start": {"d": list(start)}, "goal": {"d": list(goal)},
                                  "corridor": mc.to_tables()})
    result = Planner().plan(request)
    assert result.status.value == "optimal", result.message
    assert verify_document(result.plan, request).passed
    assert result.plan["solver"]["name"] == "scp-socp"  # the convex planner itself, not the fallback


def two_doors(tmp_path: Path) -> Path:
    """12 x 8 m at 5 cm: a wall at x = 5.8-6.2 m with a 2 m door at y = 1-3 m and another at
    y = 5-7 m."""
    px = np.full((160, 240), 254, dtype=float)
    px[:4], px[-4:], px[:, :4], px[:, -4:] = 0, 0, 0, 0
    px[:, 116:124] = 0
    px[160 - 60:160 - 20, 116:124] = 254  # y 1-3 m
    px[160 - 140:160 - 100, 116:124] = 254  # y 5-7 m
    return write_map(tmp_path, px, name="two_doors")


def test_the_next_route_avoids_the_routes_tried(tmp_path):
    """The first route takes the near door; the next best avoids it and takes the far one; a third
    would run along one of those and is not offered."""
    from planner.request.parse import request_from_table

    table = {"vehicle": "four_cell", "map": str(two_doors(tmp_path)), "start": {"d": [2.0, 2.0]}, "goal": {"d": [10.0, 2.5]}}
    first = request_from_table(table)
    assert first.map_info is not None and first.map_info["route_index"] == 0 and first.map_source is not None
    near = first.map_source.routes[0]
    assert near[np.abs(near[:, 0] - 6.0) < 0.2][:, 1].max() < 3.0  # through the door at y = 1-3 m
    second = first.map_source.next_route(first)
    assert second is not None and second.map_info is not None and second.map_info["route_index"] == 1
    far = second.map_source.routes[1]
    assert far[np.abs(far[:, 0] - 6.0) < 0.2][:, 1].min() > 5.0  # through the door at y = 5-7 m
    assert second.corridor != first.corridor and second.source == first.source  # the request as given stays
    assert second.map_source.next_route(second) is None
    # the cheap check the time limit is shared by: another route after the first, none after the second
    assert first.map_source.may_have_next_route() and not second.map_source.may_have_next_route()


def test_a_failure_on_the_first_route_plans_the_next(tmp_path, monkeypatch):
    """When the planner gives no verified plan on the first route, the next best route is planned
    (here the first result is made a failure; the second solve is the real planner): the first
    route, with another after it, gets an equal share of the limit; the last one all the time
    left; the plan records the route and what was tried, with the time each had."""
    import planner.solvers.solve as solve
    from planner.api import Planner
    from planner.documents.plan_file import PlanStatus
    from planner.documents.result import PlanResult
    from planner.request.parse import request_from_table
    from planner.verification import verify_document

    real = solve.plan_optimal
    calls: list[tuple[int, float]] = []

    def first_fails(request, **kw):
        calls.append((request.map_info["route_index"], kw["settings"].time_limit_s))
        if len(calls) == 1:
            return PlanResult(PlanStatus.FAILED, "made to fail for the test", None, {})
        return real(request, **kw)

    monkeypatch.setattr(solve, "plan_optimal", first_fails)
    table = {"vehicle": "four_cell", "map": str(two_doors(tmp_path)), "start": {"d": [2.0, 2.0]}, "goal": {"d": [10.0, 2.5]}}
    request = request_from_table(table)
    result = Planner().plan(request, time_limit_s=9.0)
    assert result.status is PlanStatus.OPTIMAL, result.message
    assert [k for k, _ in calls] == [0, 1]
    # route 0 shares with the routes that may follow (a third); route 1, the last, has all that is left
    assert 2.0 < calls[0][1] <= 3.0 and 6.0 < calls[1][1] <= 9.0
    assert result.plan["map"]["route_index"] == 1
    assert result.plan["map"]["routes_tried"] == [
        f"route 0 ({len(request.corridor)} regions, {calls[0][1]:.1f} s of the 9 s limit): failed", "route 1: optimal"]
    assert verify_document(result.plan).passed
