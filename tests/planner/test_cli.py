"""``atugv plan`` / ``atugv plot`` through the real entry point: exit codes, one-line errors
naming the field, nothing written on failure, plans and plots written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import atugv_cli

ROOT = Path(__file__).resolve().parents[2]
DOOR = (ROOT / "configs/scenarios/door.toml").read_text()

ROOM = """
vehicle = "four_cell"
[goal]
d = [1.0, 0.5]
[[corridor]]
vertices = [[-2.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-2.0, 2.0]]
"""

BAD = [
    ("malformed toml", "vehicle = [", r"malformed toml"),
    ("unknown key", "speed = 3\n" + ROOM, r"request\.speed: unknown key \(allowed: vehicle, start, start_velocity, goal, limits, corridor, map, objective\)"),
    ("wrong type", ROOM.replace('d = [1.0, 0.5]', 'd = ["x", 0.5]'), r"goal\.d\[0\]: expected float, got str"),
    ("non-convex region", ROOM.replace("[3.0, 2.0], [-2.0, 2.0]", "[0.0, 0.0], [3.0, 2.0], [-2.0, 2.0]"), r"corridor\[0\]: not convex"),
    ("start outside", ROOM + "\n[start]\nd = [-1.9, 0.0]\n", r"start: cell 1 is outside corridor\[0\] by"),
    ("negative limit", ROOM + "\n[limits]\na_max = -0.5\n", r"limits\.a_max: expected float > 0\.0, got -0\.5"),
    ("bad vehicle", ROOM.replace('vehicle = "four_cell"', 'vehicle = { name = "x", cell_radius = 0.2, arm_length = 0.1, boundary = [[0,0],[1,0],[2,0]], cells = [{id = 1, powered = true}, {id = 2, powered = true}, {id = 3, powered = true}] }'), r"degenerate triangle"),
    ("missing corridor", 'vehicle = "four_cell"\n', r"corridor: need at least one region"),
    ("effort without duration", ROOM + '\n[objective]\nminimize = "effort"\n', r"objective\.duration: required"),
    ("strain out of bounds", ROOM.replace("d = [1.0, 0.5]", "lambda1 = 0.5\nlambda2 = 0.9\nd = [1.0, 0.5]"), r"goal\.lambda1: 0\.5 outside the strain bounds"),
]


@pytest.mark.parametrize("name,text,message", BAD, ids=[b[0] for b in BAD])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, name, text, message):
    spec = tmp_path / "req.toml"
    spec.write_text(text)
    out = tmp_path / "out" / "plan.json"
    code = atugv_cli.main(["plan", str(spec), "-o", str(out), "--plot", str(tmp_path / "out" / "p")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert __import__("re").search(message, err), err
    assert not (tmp_path / "out").exists()


def test_missing_file_exits_2(tmp_path, capsys):
    assert atugv_cli.main(["plan", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_narrow_door_is_infeasible_before_any_solve(tmp_path, capsys):
    spec = tmp_path / "narrow.toml"
    spec.write_text(DOOR.replace("1.3", "1.0"))
    code = atugv_cli.main(["plan", str(spec), "-o", str(tmp_path / "plan.json")])
    out = capsys.readouterr().out
    assert code == 3
    assert "corridor[1] is 2.0000 m wide; the vehicle needs at least 2.3697 m" in out
    assert not (tmp_path / "plan.json").exists()


def test_plan_and_plot_write_verified_plan(tmp_path, capsys):
    spec = tmp_path / "room.toml"
    spec.write_text(ROOM)
    out = tmp_path / "plan.json"
    code = atugv_cli.main(["plan", str(spec), "-o", str(out), "--plot", str(tmp_path / "room")])
    text = capsys.readouterr().out
    assert code == 0, text
    doc = json.loads(out.read_text())
    assert doc["status"] == "optimal" and doc["verification"]["passed"] is True
    assert {p.name for p in tmp_path.glob("room_*.png")} == {"room_xy.png", "room_coordinates.png", "room_top.png"}
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind
    assert "status      optimal" in text and "iterations" in text
    assert atugv_cli.main(["plot", str(out), "--plot", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again_top.png").stat().st_size > 1000


def test_failed_verification_is_not_written_without_force(tmp_path, capsys):
    spec = tmp_path / "room.toml"
    spec.write_text(ROOM)
    out = tmp_path / "plan.json"
    # the baseline with a too-short t_f breaks the speed limit: verification fails
    code = atugv_cli.main(["plan", str(spec), "--method", "linear", "--duration", "1.0", "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 4
    assert "failed speed" in text and not out.exists()
    assert atugv_cli.main(["plan", str(spec), "--method", "linear", "--duration", "1.0", "-o", str(out), "--force"]) == 4
    assert json.loads(out.read_text())["status"] == "failed"


def test_plan_without_output_says_it_wrote_nothing(tmp_path, capsys, monkeypatch):
    """Issue 14: without -o the summary is printed and the user is told nothing was written
    (and how to write it); nothing appears in the working folder."""
    monkeypatch.chdir(tmp_path)
    code = atugv_cli.main(["plan", "paper_experiment", "--method", "linear"])
    out = capsys.readouterr().out
    assert code == 0
    assert "status      optimal" in out
    assert out.splitlines()[-1] == "not written (no -o given; `-o paper_experiment.json` writes the plan there)"
    assert list(tmp_path.iterdir()) == []


def test_a_linear_plan_summary_says_only_what_the_plan_says(capsys):
    """Issue 25: a linear plan printed `status optimal  ()` and `phases [None]`."""
    from planner.cli.commands import summary_lines

    assert atugv_cli.main(["plan", "paper_experiment", "--method", "linear"]) == 0
    out = capsys.readouterr().out
    lines = {line[:12].strip(): line[12:] for line in out.splitlines() if line[:1] != " "}
    assert lines["status"] == "optimal"
    assert "None" not in out and "()" not in out and "   " not in lines["solver"]
    assert lines["phases"] == "1: 0.00-9.50 s (no corridor region assigned: method linear)"
    plan = {"status": "failed", "message": "verification failed: corridor", "method": "ocp", "objective": "time",
            "duration": 2.0, "samples": {"t": [0.0, 1.0, 2.0], "rate_hz": 1.0}, "solver": {"name": "scp-socp"},
            "phases": [{"region": 0, "t0": 0.0, "t1": 1.0}, {"region": None, "t0": 1.0, "t1": 2.0}]}
    text = summary_lines(plan)
    assert text[0] == "status      failed  (verification failed: corridor)"
    assert text[-1] == "phases      [0] 0.00-1.00 s  [-] 1.00-2.00 s"


# options whose default is "not given" (an output not written, a flag off, a required value):
# every other option's help names its default
NO_DEFAULT = {"--output", "--plot", "--warm-start", "--start", "--goal", "--request", "--report", "--cell",
              "--vehicle@sim", "--reset", "--serial-port"}


def test_every_help_shows_the_defaults():
    """Issue 14: `atugv COMMAND --help` shows every option's default, from the settings."""
    import argparse

    parser = atugv_cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, command in sub.choices.items():
        fmt = command._get_formatter()
        for action in command._actions:
            if (not action.option_strings or isinstance(action, argparse._HelpAction) or action.default is False
                    or action.required  # a required option has no default to show
                    or action.help is argparse.SUPPRESS):  # an old spelling (planner.cli_options.add_alias)
                continue
            flag = action.option_strings[-1]
            if flag in NO_DEFAULT or f"{flag}@{name}" in NO_DEFAULT:
                continue
            text = fmt._expand_help(action) if action.help is not None else ""
            if "default" not in text:
                missing.append(f"atugv {name} {flag}")
    assert not missing, missing
    text = sub.choices["serve"].format_help()
    assert "(default 8)" in text.replace("\n", " ").replace("  ", " ")  # --max-queue, from ServiceSettings


def test_a_plan_written_as_the_binary_sibling_is_the_plan_written_as_json(tmp_path, capsys):
    """`atugv plan -o X.msgpack` writes from the planner's arrays: the same plan as `-o X.json`."""
    from planner.documents.plan_document import is_binary_plan, read_plan

    assert atugv_cli.main(["plan", "paper_experiment", "-o", str(tmp_path / "p.msgpack")]) == 0
    assert atugv_cli.main(["plan", "paper_experiment", "-o", str(tmp_path / "p.json")]) == 0
    assert is_binary_plan((tmp_path / "p.msgpack").read_bytes())
    b, j = read_plan(tmp_path / "p.msgpack"), read_plan(tmp_path / "p.json")
    assert b.id == j.id and b.verification is not None and b.verification["status"] == "passed"
    assert (b.samples.coordinates() == j.samples.coordinates()).all()
    assert atugv_cli.main(["verify", str(tmp_path / "p.msgpack")]) == 0
