"""Maps with tight doorways (issue 23): the generated two-rooms map, the region through the
doorway, the time limit on a map, and start/goal poses checked against the map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon, box

import atugv_cli
from planner.errors import BadInput, Infeasible
from planner.maps.examples import TwoRooms, two_rooms_pixels, write_two_rooms
from planner.maps.occupancy import load_map
from planner.request.parse import request_from_table

ROOT = Path(__file__).resolve().parents[2]
DEPOT = ROOT / "configs" / "maps" / "depot.yaml"
TABLE = TwoRooms().tables[0]  # (2.6, 3.9, 3.8, 4.7)


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory) -> Path:
    """The 10 x 6 m two-rooms map at 5 cm with the 1.3 m doorway and a table (PNG + YAML)."""
    return write_two_rooms(tmp_path_factory.mktemp("maps"), "two_rooms_door130")


def request(map_path: Path, start, goal) -> dict:
    return {"vehicle": "four_cell", "map": str(map_path), "start": start, "goal": goal}


def test_the_generated_map_is_the_one_described(two_rooms):
    grid = load_map(two_rooms)
    assert grid.shape == (120, 200) and grid.resolution == 0.05
    px = two_rooms_pixels()
    col = 101  # inside the inner wall (x = 5.05 m)
    free_rows = np.flatnonzero(px[:, col] == 254)
    assert len(free_rows) == 26  # the doorway: 26 pixels = 1.3 m
    y = grid.center(free_rows, np.full_like(free_rows, col))[:, 1]
    assert y.min() == pytest.approx(2.375) and y.max() == pytest.approx(3.625)
    assert not grid.is_free_at(3.0, 4.2) and grid.is_free_at(3.0, 3.8)  # the table


def test_a_region_spans_the_doorway_and_its_approach(two_rooms):
    """One region holds the doorway's whole width (y 2.35-3.65 m) across the 0.2 m wall and
    reaches at least a vehicle length (1.5 m) into each room."""
    req = request_from_table(request(two_rooms, {"d": [1.5, 1.5]}, {"d": [9.3, 5.3]}))
    strip = box(5.0 - 1.5, 2.35 + 1e-6, 5.2 + 1.5, 3.65 - 1e-6)
    assert any(Polygon(r.vertices).buffer(1e-6).contains(strip) for r in req.corridor), [r.vertices for r in req.corridor]


@pytest.mark.parametrize("goal", [(9.3, 5.3), (9.3, 0.7)])
def test_the_doorway_map_plans_and_verifies(two_rooms, goal):
    """The four-cell vehicle (1.10 m) from the left room through the 1.3 m doorway to a far
    corner of the right room: a verified plan (before: the convex planner stalled on the
    north-east corner, issue 23)."""
    from planner.api import Planner
    from planner.documents.plan_file import PlanStatus
    from planner.verification import verify_document

    req = request_from_table(request(two_rooms, {"d": [1.5, 1.5]}, {"d": list(goal)}))
    result = Planner().plan(req, time_limit_s=30.0)
    assert result.status is PlanStatus.OPTIMAL, result.message
    assert verify_document(result.plan, req).passed
    cells = np.asarray(result.plan["samples"]["cells"]["4"])
    assert cells[0] == pytest.approx([1.5, 1.5], abs=1e-6) and cells[-1] == pytest.approx(goal, abs=1e-6)


def test_the_cli_plans_the_doorway_map(two_rooms, tmp_path):
    spec = tmp_path / "door.toml"
    spec.write_text(f'vehicle = "four_cell"\nmap = "{two_rooms}"\n[start]\nd = [1.5, 1.5]\n[goal]\nd = [9.3, 5.3]\n')
    assert atugv_cli.main(["plan", str(spec), "-o", str(tmp_path / "plan.json")]) == 0


def test_one_route_gets_the_whole_limit_and_messages_name_it(two_rooms, monkeypatch):
    """With no other route (one doorway), the route gets all of the limit; a failure says the
    limit that route really had."""
    import planner.solvers.solve as solve
    from planner.api import Planner

    limits: list[float] = []
    real = solve.plan_optimal

    def recorded(req, **kw):
        limits.append(kw["settings"].time_limit_s)
        return real(req, **kw)

    monkeypatch.setattr(solve, "plan_optimal", recorded)
    req = request_from_table(request(two_rooms, {"d": [1.5, 1.5]}, {"d": [9.3, 5.3]}))
    assert req.map_source is not None and not req.map_source.may_have_next_route()
    assert req.map_source.next_route(req) is None  # the check agrees with the route search
    Planner().plan(req, time_limit_s=30.0)
    assert len(limits) == 1 and 29.0 < limits[0] <= 30.0
    # a route's share of the limit that runs out is named as such (the convex planner has no
    # time for a single solve in 1 ms)
    from planner.settings import PlannerSettings

    result = real(req, settings=PlannerSettings(time_limit_s=0.001), limit_of_s=30.0)
    assert result.status.value == "failed" and "(0.0 s of the 30 s time limit reached)" in result.message, result.message
    result = real(req, settings=PlannerSettings(time_limit_s=0.001))
    assert "(time limit 0.001 s reached)" in result.message, result.message


# --- start and goal poses against the map (exit 2 naming the cell, the obstacle, by how much) --

_TABLE_WORDS = r"the obstacle spanning x 2\.60-3\.80 m, y 3\.90-4\.70 m"


@pytest.mark.parametrize("start, goal, error, match", [
    ({"d": [3.0, 4.2]}, {"d": [9.3, 5.3]}, BadInput, r"^start\.d \(3\.000, 4\.200\): inside " + _TABLE_WORDS),
    ({"d": [12.0, 1.0]}, {"d": [9.3, 5.3]}, BadInput, r"^start\.d \(12\.000, 1\.000\): outside the map .* \(x 0\.00-10\.00 m, y 0\.00-6\.00 m\)"),
    ({"d": [1.5, 1.5]}, {"d": [3.0, 4.5]}, BadInput, r"^goal\.d \(3\.000, 4\.500\): inside " + _TABLE_WORDS),
    # centre free, cell 3 (0.577 m above it) 0.123 m below the table: its disk overlaps by 0.077 m
    ({"d": [3.2, 3.2]}, {"d": [9.3, 5.3]}, BadInput, r"^start: cell 3 at \(3\.200, 3\.777\) overlaps " + _TABLE_WORDS + r" by 0\.077 m"),
    # cell 3's centre in the table
    ({"d": [3.2, 3.5]}, {"d": [9.3, 5.3]}, BadInput, r"^start: cell 3 at \(3\.200, 4\.077\) overlaps " + _TABLE_WORDS + r" by at least 0\.200 m"),
    # a wall of the map (cell 1 sits 0.5 m left of the centre)
    ({"d": [0.65, 3.0]}, {"d": [9.3, 5.3]}, BadInput, r"^start: cell 1 at \(0\.150, 2\.711\) overlaps the wall spanning x 0\.00-10\.00 m, y 0\.00-6\.00 m by 0\.150 m"),
    # a complete goal beside the table
    ({"d": [1.5, 1.5]}, {"d": [3.2, 3.2], "lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0}, BadInput,
     r"^goal: cell 3 at \(3\.200, 3\.777\) overlaps " + _TABLE_WORDS + r" by 0\.077 m"),
    # free but within the clearance (0.05 m): infeasible, exit 3
    ({"d": [3.2, 3.1]}, {"d": [9.3, 5.3]}, Infeasible, r"^start: cell 3 at \(3\.200, 3\.677\) is 0\.023 m from " + _TABLE_WORDS
     + r"; the clearance is 0\.050 m"),
])
def test_start_and_goal_are_checked_against_the_map(two_rooms, start, goal, error, match):
    with pytest.raises(error, match=match):
        request_from_table(request(two_rooms, start, goal))


def test_a_depot_start_overlapping_a_box_is_bad_input_naming_it(capsys, tmp_path):
    """Issue 23: the depot start whose centre is free but whose cell 1 lies in a box was answered
    'the best route's narrowest gap is ...' (exit 3); now exit 2 naming the cell and the box."""
    spec = tmp_path / "r.toml"
    spec.write_text(f'vehicle = "four_cell"\nmap = "{DEPOT}"\n[start]\nd = [8.0, 4.0]\n[goal]\nd = [19.0, 9.2]\n')
    assert atugv_cli.main(["plan", str(spec)]) == 2
    err = capsys.readouterr().err
    assert "start: cell 1 at (7.500, 3.711) overlaps the obstacle spanning x 7.35-7.90 m, y 3.70-4.25 m" in err
    assert "narrowest gap" not in err


def test_a_passage_replaces_regions_only_when_its_overlaps_are_no_narrower():
    """``with_passages``: the passage goes after the earliest region it overlaps by the need and
    before the latest, the regions between dropped; not when an overlap would be narrower than
    the narrowest it replaces, nor when it joins one region only."""
    from planner.maps.passages import with_passages
    from planner.maps.regions import _overlap_width

    def rect(x0, y0, x1, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)

    a, b, c = rect(0, 0, 4, 4), rect(2.5, 1, 7.5, 2.5), rect(6, 0, 10, 4)  # b: a 1.5 m strip joining a and c by 1.5 m
    wide = rect(2, 0.5, 8, 3.0)  # a 2.5 m strip: overlaps a and c by 2 m
    assert [r.tolist() for r in with_passages([a, b, c], [wide], 1.1, _overlap_width)] == [a.tolist(), wide.tolist(), c.tolist()]
    thin = rect(2, 1.0, 8, 2.2)  # 1.2 m: narrower than b's 1.5 m overlaps
    assert [r.tolist() for r in with_passages([a, b, c], [thin], 1.1, _overlap_width)] == [a.tolist(), b.tolist(), c.tolist()]
    lone = rect(8, 0.5, 9.5, 3.5)  # inside c only
    assert len(with_passages([a, b, c], [lone], 1.1, _overlap_width)) == 3


def test_a_start_beside_the_table_gets_a_first_region_around_its_cells(two_rooms, monkeypatch):
    """(4.04, 3.23): every disk keeps its clearance, but the region grown from the translation cut
    cell 3's disk ('start: cell 3 is outside corridor[0] by 0.036 m', a corridor the user never
    gave); the region grown around the cells holds them, and the request passes the pre-checks."""
    import planner.maps.regions as regions
    from planner.request.feasibility import check_request

    table = request(two_rooms, {"d": [4.04, 3.23]}, {"d": [9.3, 5.3]})
    check_request(request_from_table(table))
    monkeypatch.setattr(regions, "_fit_end", lambda poly, *args: poly)  # the region from the translation only
    with pytest.raises(BadInput, match=r"start: cell 3 is outside corridor\[0\] by 0\.036 m"):
        check_request(request_from_table(table))


def test_a_pose_no_convex_region_can_hold_is_infeasible_naming_the_obstacle(two_rooms):
    """(4.23, 3.66): each disk is clear, but the link from cell 1 to cell 3 passes 0.20 m from the
    table's corner; a convex region holding both disks (0.25 m with the clearance) would hold it."""
    with pytest.raises(Infeasible, match=r"^start: the cells' hull passes 0\.2\d\d m from " + _TABLE_WORDS
                       + r" \(each cell keeps clear, the links between them do not\): no convex corridor region"):
        request_from_table(request(two_rooms, {"d": [4.23, 3.66]}, {"d": [9.3, 5.3]}))


def test_a_cell_within_the_clearance_of_the_map_edge_is_infeasible(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((80, 120), 254, dtype=np.uint8)).save(tmp_path / "open.png")
    (tmp_path / "open.yaml").write_text("image: open.png\nresolution: 0.05\norigin: [0.0, 0.0, 0]\n")
    # cell 1 sits 0.5 m left of the translation: its disk (0.2 m) 0.02 m from the map's left edge
    with pytest.raises(Infeasible, match=r"^start: a cell is 0\.020 m from the edge of the map .* the clearance is 0\.050 m"):
        request_from_table(request(tmp_path / "open.yaml", {"d": [0.72, 2.0]}, {"d": [5.0, 2.0]}))
