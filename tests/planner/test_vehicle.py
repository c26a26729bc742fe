"""Vehicle model: derived geometry of the shipped vehicles, the generator, and validation
errors that name the cell and the field."""

from __future__ import annotations

import copy
import math

import pytest

from planner.errors import BadInput
from planner.model.vehicle import load_vehicle, subdivided_vehicle, vehicle_from_table

SEVEN = {
    "name": "t",
    "cell_radius": 0.2,
    "arm_length": 0.8,
    "boundary": [[-1.5, -0.866025], [1.5, -0.866025], [0.0, 1.732051]],
    "cells": [
        {"id": 1, "powered": True},
        {"id": 2, "powered": True},
        {"id": 3, "powered": True},
        {"id": 4, "neighbors": [1, 2, 3], "powered": True},
        {"id": 5, "neighbors": [1, 2, 4], "powered": False, "motorized": [1, 2]},
        {"id": 6, "neighbors": [2, 3, 4], "powered": False, "motorized": [2, 3]},
        {"id": 7, "neighbors": [1, 3, 4], "powered": False, "motorized": [1, 3]},
    ],
}


def mutate(fn):
    t = copy.deepcopy(SEVEN)
    fn(t)
    return t


def cell(t, cid):
    return next(c for c in t["cells"] if c["id"] == cid)


def test_seven_cell_geometry_matches_the_paper():
    v = load_vehicle("seven_cell")
    assert v.ids == (1, 2, 3, 4, 5, 6, 7)
    assert [c.layer for c in v.cells] == [0, 0, 0, 1, 2, 2, 2]
    assert v.cell(4).reference == pytest.approx((0.0, 0.0), abs=1e-6)
    a5 = v.cell(5).reference
    assert a5 == pytest.approx(((-1.5 + 1.5 + 0) / 3, (-0.866025 * 2 + 0) / 3), abs=1e-6)
    assert v.d_min == pytest.approx(math.sqrt(3) / 3, rel=1e-5)  # cell 4 to cells 5, 6, 7
    assert v.lambda_min == pytest.approx(0.4 / v.d_min)
    assert len(v.links) == 12 and sum(l.motorized for l in v.links) == 6
    assert v.unpowered_ids == (5, 6, 7)


@pytest.mark.parametrize("levels,cells", [(1, 4), (2, 7), (3, 16), (4, 43), (5, 124)])
def test_generator_sizes_and_lambda_min(levels, cells):
    v = subdivided_vehicle(levels, lambda_min_target=0.7)
    assert len(v.cells) == cells
    assert v.lambda_min == pytest.approx(0.7)
    assert all(math.degrees(v.reference_elbow_angle(l)) == pytest.approx(100.0) for l in v.links)


ERRORS = [
    ("unknown key", lambda t: t.update(colour="red"), r"vehicle\.colour: unknown key \(allowed: cell_radius, name, arm_length"),
    ("two boundary cells", lambda t: cell(t, 3).update(neighbors=[1, 2, 4]), r"exactly three boundary cells"),
    ("four boundary cells", lambda t: cell(t, 4).pop("neighbors"), r"exactly three boundary cells"),
    ("two neighbours", lambda t: cell(t, 4).update(neighbors=[1, 2]), r"cell 4\.neighbors: .*exactly three distinct"),
    ("repeated neighbour", lambda t: cell(t, 5).update(neighbors=[1, 1, 4]), r"cell 5\.neighbors: .*exactly three distinct"),
    ("unknown neighbour", lambda t: cell(t, 5).update(neighbors=[1, 2, 9]), r"cell 5\.neighbors: unknown cell 9"),
    ("cycle", lambda t: cell(t, 4).update(neighbors=[1, 2, 5]), r"cycle"),
    ("duplicate id", lambda t: t["cells"].append({"id": 7, "powered": True, "neighbors": [1, 2, 3]}), r"cell 7: duplicate id"),
    ("one motorized", lambda t: cell(t, 6).update(motorized=[2]), r"cell 6\.motorized: an unpowered cell needs exactly two"),
    ("motorized not a neighbour", lambda t: cell(t, 6).update(motorized=[1, 2]), r"cell 6\.motorized: .*among its neighbours"),
    ("degenerate triangle", lambda t: t.update(boundary=[[0, 0], [1, 0], [2, 0]]), r"degenerate triangle"),
    ("overlap", lambda t: t.update(cell_radius=0.3), r"overlap in the reference configuration .*lambda_min = 1\.039 >= 1"),
    ("link beyond the elbow", lambda t: t.update(arm_length=0.2), r"link 4-1: reference length 1\.7321 m outside the elbow limits"),
    ("wrong type", lambda t: t.update(cell_radius="big"), r"vehicle\.cell_radius: expected float, got str"),
    ("negative limit", lambda t: t.update(limits={"v_max": -1}), r"vehicle\.limits\.v_max: expected float > 0\.0, got -1"),
    ("unknown limit", lambda t: t.update(limits={"speed": 1}), r"vehicle\.limits\.speed: unknown key \(allowed: v_max"),
    ("boundary unpowered", lambda t: cell(t, 1).update(powered=False), r"cell 1: boundary cells must be powered"),
    ("arm lengths count", lambda t: cell(t, 5).update(arm_lengths=[0.8]), r"cell 5\.arm_lengths: need one per neighbour"),
]


@pytest.mark.parametrize("name,change,message", ERRORS, ids=[e[0] for e in ERRORS])
def test_validation_errors_name_the_field(name, change, message):
    with pytest.raises(BadInput, match=message):
        vehicle_from_table(mutate(change))


def test_valid_table_loads():
    assert len(vehicle_from_table(SEVEN).cells) == 7


def test_unknown_vehicle_name_lists_known_ones():
    with pytest.raises(BadInput, match=r"neither a file nor a known vehicle \(four_cell, seven_cell\)"):
        load_vehicle("eight_cell")
