"""``atugv goto``'s corridor: the regions from the one holding the vehicle to the one holding the
target (runtime.streaming.goto.corridor_between), without a rig."""

from __future__ import annotations

import pytest
from conftest import ROOT

from planner.model.pose import Pose
from planner.request.parse import load_request
from runtime.streaming.goto import corridor_between

DOOR = load_request(ROOT / "configs" / "scenarios" / "door.toml")  # rooms [0] and [2], the door [1] between
START = DOOR.start  # d = (0, -5): room 0 only
FAR_SIDE = Pose(1.0, 1.0, 0.0, 0.0, (0.0, 5.0))  # the goal: room 2 only
IN_THE_DOOR = Pose(0.7, 1.0, 0.0, 0.0, (0.0, -2.5))  # squeezed, in room 0 and in the door's extension


@pytest.mark.parametrize("start, target, order", [
    (START, FAR_SIDE, [0, 1, 2]),  # the plan's own way
    (FAR_SIDE, START, [2, 1, 0]),  # goto back through the door: the regions reversed
    (START, START, [0]),
    (FAR_SIDE, FAR_SIDE, [2]),
    (IN_THE_DOOR, FAR_SIDE, [1, 2]),  # held by two regions: the one nearer the target in the chain
    (IN_THE_DOOR, START, [0]),
])
def test_the_regions_from_the_vehicles_to_the_targets(start, target, order):
    assert corridor_between(DOOR, start, target) == order


def test_a_vehicle_no_single_region_holds_leaves_the_corridor_as_it_is():
    # wider than the door, half through the wall: no region holds every cell; the planner names one
    assert corridor_between(DOOR, Pose(1.0, 1.0, 0.0, 0.0, (0.0, 0.0)), START) is None
