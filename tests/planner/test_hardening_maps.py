"""Hardening, second round (issue 21), maps and requests: map queries checked cheaply where
they arrive (the heavy work is the workers'), PNG and PGM only, the pixel cap from the memory
the pipeline needs, typed errors for bad map files, a map's image inside the maps folder, one
validation before any planning method. Every case from the issue's review, with its inputs."""

from __future__ import annotations

import base64
import io
import json
import os
import random
import shutil
import struct
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from conftest import scenario_table as table
from PIL import Image

import atugv_cli
from planner.errors import BadInput
from planner.maps.image import decode_levels
from planner.maps.occupancy import load_map
from planner.request.parse import request_from_table
from planner.settings import BOUNDS
from runtime.service.intake import validate_query
from runtime.wire import PlanQuery

MAPS = ROOT / "configs" / "maps"
CELL, WALL, RES = 60, 6, 0.05  # a maze's cell and wall (pixels), m/pixel


def maze_png(n: int, seed: int = 1) -> bytes:
    """An n x n maze (a random spanning tree of CELL-pixel cells, corridors 2.7 m wide) as PNG bytes."""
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
    return png(px)


def png(px: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, "PNG")
    return buf.getvalue()


def png_header_only(width: int, height: int) -> bytes:
    """A PNG file whose IHDR declares ``width`` x ``height`` (8-bit grey) and whose data is one empty IDAT."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


def maze_query(data: bytes, client: str = "", start=(1.65, 98.35), goal=(2.2, 97.8)) -> PlanQuery:
    """A plan query of the four-cell vehicle on the inline map ``data`` (start and goal in the maze's first cell)."""
    return PlanQuery({"vehicle": "four_cell", "start": {"d": list(start)}, "goal": {"d": list(goal)},
                      "map": {"image_base64": base64.b64encode(data).decode(), "resolution": RES}}, "ocp", client=client)


def inline(data: bytes, **extra) -> dict:
    return {"vehicle": "four_cell", "start": {"d": [1.0, 1.0]}, "goal": {"d": [2.0, 1.0]},
            "map": {"image_base64": base64.b64encode(data).decode(), "resolution": 0.05, **extra}}


def traced_peak(fn) -> tuple[object, int]:
    """(what ``fn()`` returned or raised, the peak of its traced allocations in bytes)."""
    tracemalloc.start()
    try:
        try:
            out: object = fn()
        except BadInput as exc:
            out = exc
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# ---- 1. map queries: a cheap, bounded check where they arrive ---------------------------------
def test_a_maze_map_query_is_checked_without_decoding_it():
    """The service's callback check of a 2000 x 2000 maze query (what took 7.7 s and ~900 MB
    in the callback) reads the header only: no decoding, a few MB at most."""
    data = maze_png(2000)
    payload = maze_query(data, client="attacker-1").to_bytes()
    assert len(payload) < 20_000
    parsed, peak = traced_peak(lambda: validate_query(payload, map_dir=MAPS))
    assert isinstance(parsed.query, PlanQuery) and parsed.request.request is None, parsed  # the map left to the worker
    assert peak < 8 * len(payload) + (4 << 20), f"{peak / 1e6:.1f} MB traced"  # the payload's copies, never 4 M pixels
    # (the worker's parse decodes it and plans on it: tests/runtime/test_hardening_runtime.py)


# ---- 3. PNG and PGM only ---------------------------------------------------------------------
def _image_bytes(fmt: str) -> bytes:
    if fmt == "EPS":
        return b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 8 8\nnewpath 0 0 moveto 8 8 lineto stroke showpage\n%%EOF\n"
    mode = {"ICO": "RGBA", "DDS": "RGB", "PCX": "L", "SGI": "L", "TGA": "L", "PPM": "RGB", "WEBP": "RGB", "JPEG": "L"}.get(fmt, "L")
    buf = io.BytesIO()
    Image.new(mode, (16, 16), 200 if mode == "L" else (200, 200, 200)).save(buf, format=fmt)
    return buf.getvalue()


OTHER_FORMATS = ["BMP", "GIF", "TIFF", "JPEG", "WEBP", "ICO", "TGA", "PPM", "SGI", "PCX", "DDS", "EPS"]


@pytest.mark.parametrize("fmt", OTHER_FORMATS)
def test_only_png_and_pgm_are_decoded_inline_or_from_a_map_file(fmt, tmp_path, monkeypatch):
    from PIL import EpsImagePlugin

    def no_ghostscript(*args, **kwargs):
        raise AssertionError("Ghostscript was reached")

    monkeypatch.setattr(EpsImagePlugin, "Ghostscript", no_ghostscript)
    data = _image_bytes(fmt)
    name = {"TIFF": "TIFF", "JPEG": "JPEG", "EPS": "EPS", "PPM": "PPM"}.get(fmt, fmt)
    word = "an unknown format" if fmt == "TGA" and not data.endswith(b"TRUEVISION-XFILE.\x00") else name
    # over the service: the callback's own check refuses it, naming the format
    with pytest.raises(BadInput, match=rf"map\.image_base64 is not a readable image: .*{word}.*; a map image is a PNG or PGM file"):
        validate_query(PlanQuery(inline(data)).to_bytes())
    # a map file (the CLI, and the service's maps folder) alike
    (tmp_path / "m.img").write_bytes(data)
    (tmp_path / "m.yaml").write_text("image: m.img\nresolution: 0.05\n")
    with pytest.raises(BadInput, match=rf"m\.img is not a readable image: .*{word}"):
        load_map(tmp_path / "m.yaml")


def test_png_and_pgm_are_still_read_alike():
    px = np.array([[0, 254, 205], [254, 254, 100]], dtype=np.uint8)
    pgm = b"P5\n# a comment\n3 2\n255\n" + px.tobytes()
    plain = b"P2\n3 2\n255\n" + " ".join(str(v) for v in px.ravel()).encode()
    rgb = np.repeat(px[:, :, None], 3, axis=2)
    for data, scale in ((png(px), 1), (pgm, 1), (plain, 1), (png(rgb), 3)):
        d = decode_levels(data, "x")
        assert d.scale == scale and np.array_equal(d.levels / d.scale, px)


# ---- the pixel cap follows the memory the pipeline needs ------------------------------------
def test_a_62_kb_png_of_7000_by_7000_pixels_is_refused_from_its_header(tmp_path, capsys):
    """Inside the old 50 M-pixel cap, it took 7.5 GB and died with a MemoryError traceback."""
    data = png(np.full((7000, 7000), 254, np.uint8))
    assert len(data) < 70_000
    assert 7000 * 7000 > BOUNDS.max_map_pixels  # the bound: map_memory_mb / map_bytes_per_pixel
    match = rf"7000 x 7000 pixels, more than {BOUNDS.max_map_pixels} \(a map takes about {BOUNDS.map_bytes_per_pixel} bytes"
    (tmp_path / "big.png").write_bytes(data)
    (tmp_path / "big.yaml").write_text("image: big.png\nresolution: 0.05\n")
    out, peak = traced_peak(lambda: load_map(tmp_path / "big.yaml"))
    assert isinstance(out, BadInput) and __import__("re").search(match, str(out)), out
    assert peak < 2 * len(data) + (1 << 20)  # nothing decoded
    code = atugv_cli.main(["regions", str(tmp_path / "big.yaml"), "--start", "1,1", "--goal", "2,2"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and __import__("re").search(match, err), err
    # inline, it is over the inline bound (4 M pixels) too, refused by the service's callback
    with pytest.raises(BadInput, match=r"map\.image_base64: 7000 x 7000 pixels, more than 4000000"):
        validate_query(PlanQuery(inline(data)).to_bytes())


# ---- typed errors, one line, exit 2 ----------------------------------------------------------
def _maps_folder(tmp_path: Path) -> Path:
    maps = tmp_path / "maps"
    maps.mkdir()
    for f in ("depot.yaml", "depot.pgm"):
        shutil.copy(MAPS / f, maps / f)
    (maps / "binary.yaml").write_bytes(bytes(range(256)) * 8)
    (maps / "deep.yaml").write_text("[" * 100_000)
    (maps / "bomb.png").write_bytes(png_header_only(100_000, 100_000))
    (maps / "bomb.yaml").write_text("image: bomb.png\nresolution: 0.05\n")
    (maps / "tiny.yaml").write_text("image: depot.pgm\nresolution: 5.0e-324\n")
    return maps


def _map_request(name: str) -> dict:
    return {"vehicle": "four_cell", "map": name, "start": {"d": [2.0, 7.5]}, "goal": {"d": [28.0, 7.5]}}


TYPED = [
    pytest.param(_map_request("depot.pgm"), r"map .*depot\.pgm: not a UTF-8 text file \(a map is given by its YAML file", id="the image as the YAML"),
    pytest.param(_map_request("dep\x00ot.yaml"), r"map\.path: the path contains a NUL character", id="NUL in the path"),
    pytest.param(_map_request("bomb.yaml"), r"bomb\.png: 100000 x 100000 pixels, more than", id="header of 1e5 x 1e5"),
    pytest.param(_map_request("tiny.yaml"), r"tiny\.yaml\.resolution: expected a number in \[0\.0001, 100\], got 5e-324", id="resolution 5e-324"),
    pytest.param(_map_request("binary.yaml"), r"binary\.yaml: not a UTF-8 text file", id="a binary YAML"),
    pytest.param(_map_request("deep.yaml"), r"deep\.yaml: not valid YAML: nested too deeply", id="100 000 ["),
    pytest.param({**table("paper_experiment"), "corridor": [{"vertices": [[-1e300, -1e300], [1e300, -1e300], [1e300, 1e300], [-1e300, 1e300]]}]},
                 r"corridor\[0\]\.vertices\[0\]: \(-1e\+300, -1e\+300\) is 1\.414e\+300 m from the origin", id="corridor at 1e300"),
]


@pytest.mark.parametrize("request_table, match", TYPED)
def test_bad_map_files_and_values_are_typed_errors_from_the_cli_and_the_service(tmp_path, capsys, request_table, match):
    import re

    maps = _maps_folder(tmp_path)
    spec = maps / "request.json"
    spec.write_text(json.dumps(request_table))
    code = atugv_cli.main(["plan", str(spec), "-o", str(tmp_path / "p.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and re.search(match, err), err
    # the service: its callback check, then (for a map of its folder) the worker's parse
    with pytest.raises(BadInput, match=match):
        validate_query(PlanQuery(request_table).to_bytes(), map_dir=maps)
        request_from_table(request_table, allow_paths=False, map_dir=maps)


def test_an_inline_resolution_of_5e_324_is_refused():
    with pytest.raises(BadInput, match=r"map\.resolution: expected float >= 0\.0001"):
        validate_query(PlanQuery(inline(png(np.full((8, 8), 254, np.uint8)), resolution=5e-324)).to_bytes())


@pytest.mark.parametrize("t0", ["1e308", "inf", "nan", "-1"])
def test_export_t0_out_of_range_is_one_line(tmp_path, capsys, t0):
    code = atugv_cli.main(["export", str(tmp_path / "none.json"), "-o", str(tmp_path / "x.mcap"), "--t0", t0])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--t0: must be a UNIX time in [0, 4e+09] s" in err, err


# ---- a map's image stays inside the maps folder ------------------------------------------------
def test_a_map_image_outside_the_maps_folder_is_refused_and_reveals_nothing(tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    answers = []
    for k, image in enumerate(("/etc/shadow", "/no/such/file.pgm", "../outside.pgm", "/dev/zero")):
        (maps / f"m{k}.yaml").write_text(f"image: {image}\nresolution: 0.05\n")
        with pytest.raises(BadInput) as raised:
            request_from_table(_map_request(f"m{k}.yaml"), allow_paths=False, map_dir=maps)
        answers.append(str(raised.value).replace(f"m{k}.yaml", "M").replace(image, "I"))
    assert len(set(answers)) == 1 and "is outside the service's maps folder" in answers[0], answers


def test_map_files_are_regular_files_size_checked_before_reading(tmp_path):
    (tmp_path / "dev.yaml").write_text("image: /dev/zero\nresolution: 0.05\n")
    with pytest.raises(BadInput, match=r"dev\.yaml\.image: /dev/zero is not a regular file"):
        load_map(tmp_path / "dev.yaml")  # the CLI reads the user's own paths, regular files only
    (tmp_path / "zero.pgm").symlink_to("/dev/zero")
    (tmp_path / "link.yaml").write_text("image: zero.pgm\nresolution: 0.05\n")
    with pytest.raises(BadInput, match=r"zero\.pgm is not a regular file"):
        load_map(tmp_path / "link.yaml")
    with open(tmp_path / "huge.pgm", "wb") as f:  # sparse: no disk used
        f.truncate(BOUNDS.max_map_file_bytes + 1)
    (tmp_path / "huge.yaml").write_text("image: huge.pgm\nresolution: 0.05\n")
    out, peak = traced_peak(lambda: load_map(tmp_path / "huge.yaml"))
    assert isinstance(out, BadInput) and f"more than the {BOUNDS.max_map_file_bytes} a map file may have" in str(out), out
    assert peak < 1 << 20
    os.mkfifo(tmp_path / "fifo.yaml")
    with pytest.raises(BadInput, match=r"fifo\.yaml is not a regular file"):
        load_map(tmp_path / "fifo.yaml")  # never waits for a writer


# ---- one validation before any method ----------------------------------------------------------
@pytest.mark.parametrize("method", ["linear", "ocp"])
def test_a_start_outside_the_corridor_is_exit_2_whatever_the_method(tmp_path, capsys, method):
    t = table("paper_experiment")
    t["start"] = {"d": [50.0, 0.0]}
    spec = tmp_path / "r.json"
    spec.write_text(json.dumps(t))
    code = atugv_cli.main(["plan", str(spec), "--method", method])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "start: cell" in err and "is outside corridor[0] by" in err, err
