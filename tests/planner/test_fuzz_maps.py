"""Property-based fuzzing (hypothesis, bounded) of the map and export surfaces (issue 21): map
files (the YAML and its image, byte edits of both), inline maps (a mutated ``map`` table, its
image bytes edited), ``atugv export``'s options. The contract, as for every surface
(tests/test_fuzz_inputs.py): a typed error (``BadInput`` -> exit 2 / ``bad_request``,
``Infeasible``) with a one-line message, or a valid result; never another exception."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz_inputs import FUZZ, FUZZ_SLOW, byte_edits, mutated

from planner.errors import AtugvError

# a 40 x 30 room with a wall in the middle and a door (5 cm pixels: 2 m x 1.5 m)
ROOM = np.full((30, 40), 254, np.uint8)
ROOM[:, 19:21] = 0
ROOM[10:20, 19:21] = 254
ROOM[[0, -1], :] = 0
ROOM[:, [0, -1]] = 0


def _png(px: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(px).save(buf, "PNG")
    return buf.getvalue()


IMAGES = {"png": _png(ROOM), "pgm": b"P5\n40 30\n255\n" + ROOM.tobytes()}
YAML = b"image: room.%s\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
TINY = {"cell_radius": 0.05, "arm_length": 0.3, "boundary": [[0.0, 0.0], [0.3, 0.0], [0.15, 0.26]],
        "cells": [{"id": 1, "powered": True}, {"id": 2, "powered": True}, {"id": 3, "powered": True}]}


def _request(map_value) -> dict:
    return {"vehicle": TINY, "map": map_value, "start": {"d": [0.5, 0.75]}, "goal": {"d": [1.5, 0.75]}}


def _typed(fn) -> None:
    try:
        fn()
    except AtugvError as exc:
        assert str(exc) and "\n" not in str(exc).strip(), "error messages are one line"


@pytest.mark.timeout(180)
@FUZZ_SLOW
@given(data=st.data(), kind=st.sampled_from(sorted(IMAGES)), edit=st.sampled_from(["yaml", "image", "both"]))
def test_fuzz_map_files(tmp_path_factory, data, kind, edit):
    """A map of the maps folder (the CLI's and the service's worker's read alike)."""
    from planner.maps.occupancy import load_map
    from planner.request.parse import request_from_table

    folder = tmp_path_factory.mktemp("maps")
    yaml = YAML % kind.encode()
    image = IMAGES[kind]
    if edit in ("yaml", "both"):
        yaml = data.draw(byte_edits(yaml))
    if edit in ("image", "both"):
        image = data.draw(byte_edits(image, max_edits=6))
    (folder / f"room.{kind}").write_bytes(image)
    (folder / "room.yaml").write_bytes(yaml)
    _typed(lambda: load_map(folder / "room.yaml"))
    _typed(lambda: request_from_table(_request("room.yaml"), allow_paths=False, map_dir=folder))


@pytest.mark.timeout(180)
@FUZZ_SLOW
@given(data=st.data(), kind=st.sampled_from(sorted(IMAGES)), edit_image=st.booleans())
def test_fuzz_inline_maps(data, kind, edit_image):
    """An inline map through the service's callback check, then the worker's parse."""
    from planner.request.parse import request_from_table
    from runtime.service.intake import validate_query
    from runtime.wire import PlanQuery

    image = data.draw(byte_edits(IMAGES[kind], max_edits=6)) if edit_image else IMAGES[kind]
    table = data.draw(mutated({"image_base64": base64.b64encode(image).decode(), "resolution": 0.05, "origin": [0.0, 0.0, 0.0],
                               "negate": False, "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary", "unknown": "obstacle"},
                              max_edits=2))
    request = _request(table)
    try:
        payload = PlanQuery(request).to_bytes()
    except (ValueError, AtugvError):
        return  # not JSON-encodable (NaN): a sender cannot put it on the wire as such
    _typed(lambda: validate_query(payload))
    _typed(lambda: request_from_table(request, allow_paths=False))


@pytest.fixture(scope="module")
def small_plan_doc():
    from conftest import scenario_table

    from planner.api import Planner
    from planner.documents.plan_document import PlanDocument

    return PlanDocument.of(Planner().plan(scenario_table("paper_experiment"), method="linear", rate_hz=10.0).plan)


NUMBER = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 1e308, 4e9, 4.0000001e9, 1000.0,
                                                                                    1000.0001, -1.0]),
                   st.integers(-(10**20), 10**20))


@pytest.mark.timeout(180)
@FUZZ
@given(rate=NUMBER, t0=NUMBER)
def test_fuzz_export_options(small_plan_doc, tmp_path_factory, rate, t0):
    """``atugv export --rate HZ --t0 UNIX_S``: refused naming the flag, or a file written."""
    from planner.views.scene_mcap import check_export_options, export_plan

    out = tmp_path_factory.mktemp("export") / "p.mcap"
    try:
        check_export_options(rate, t0)
    except AtugvError as exc:
        assert str(exc).startswith(("--rate: ", "--t0: ")) and "\n" not in str(exc)
        return
    if rate * small_plan_doc.duration > 2000:
        return  # valid, only long to write: the bound on frames is tested in tests/runtime/test_hardening_runtime.py
    assert export_plan(small_plan_doc, out, rate_hz=rate, t0=t0) > 0 and out.is_file()
