"""``atugv verify`` as a subprocess: a batch of generated plans with corrupt files, exit codes."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest
from test_verify_support import ROOT, plan_scenario, set_everywhere

pytestmark = [pytest.mark.slow]

N_VALID, N_WALL, N_GOAL = 190, 12, 8  # 210 generated plans


@pytest.fixture(scope="module")
def base() -> dict:
    return plan_scenario("paper_experiment", "linear")


def translated(doc: dict, off: np.ndarray) -> dict:
    """The same plan moved rigidly by ``off`` (m): consistent cells, q, start and goal."""
    out = copy.deepcopy(doc)
    s = out["samples"]
    for row in s["q"]:
        row[4] += off[0]
        row[5] += off[1]
    for cid, series in s["cells"].items():
        s["cells"][cid] = (np.asarray(series) + off).tolist()
    start = {**out["start"], "d": (np.asarray(out["start"].get("d", [0.0, 0.0])) + off).tolist()}
    goal = {**out["goal"], "d": (np.asarray(out["goal"]["d"]) + off).tolist()}
    set_everywhere(out, "start", start)
    set_everywhere(out, "goal", goal)
    return out


def atugv(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "atugv_cli", "verify", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def batch(tmp_path_factory, base) -> dict:
    root = tmp_path_factory.mktemp("plans")
    rng = np.random.default_rng(7)
    (root / "a" / "b").mkdir(parents=True)
    for k in range(N_VALID):
        sub = root / ("a/b" if k % 3 == 0 else "a" if k % 3 == 1 else ".")
        (sub / f"valid_{k:03d}.json").write_text(json.dumps(translated(base, rng.uniform(-0.3, 0.3, 2))))
    for k in range(N_WALL):  # 1.5 m toward +x: the vehicle leaves the 5 m room
        (root / f"wall_{k:02d}.json").write_text(json.dumps(translated(base, np.array([1.5 + 0.01 * k, 0.0]))))
    for k in range(N_GOAL):
        doc = translated(base, rng.uniform(-0.3, 0.3, 2))
        goal = doc["goal"]
        set_everywhere(doc, "goal", {**goal, "sigma_r": goal["sigma_r"] + 0.05})
        (root / f"goal_{k:02d}.json").write_text(json.dumps(doc))
    text = json.dumps(base)
    (root / "truncated.json").write_text(text[: len(text) // 2])
    (root / "random.json").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    (root / "not_a_plan.json").write_text(json.dumps({"hello": "world"}))
    wrong = copy.deepcopy(base)
    wrong["schema"] = "atugv.plan/9"
    (root / "wrong_schema.json").write_text(json.dumps(wrong))
    (root / "notes.txt").write_text("not a plan and not *.json: ignored when a directory is given")
    return {"root": root, "unreadable": {"truncated.json", "random.json", "not_a_plan.json", "wrong_schema.json"}}


@pytest.mark.timeout(300)
def test_batch_with_two_jobs(batch, tmp_path):
    report_path = tmp_path / "report.json"
    proc = atugv(str(batch["root"]), "--jobs", "2", "--report", str(report_path))
    assert proc.returncode == 1, proc.stderr[-2000:]
    report = json.loads(report_path.read_text())
    total = N_VALID + N_WALL + N_GOAL + len(batch["unreadable"])
    assert report["summary"] == {
        "plans": total,
        "passed": N_VALID,
        "failed": N_WALL + N_GOAL,
        "unreadable": len(batch["unreadable"]),
        "failed_by_check": {"corridor": N_WALL, "goal": N_GOAL},
    }
    by_name = {p["path"].rsplit("/", 1)[1]: p for p in report["plans"]}
    assert len(by_name) == total
    for name in batch["unreadable"]:
        assert by_name[name]["status"] == "unreadable" and by_name[name]["reason"]
    assert "schema" in by_name["wrong_schema.json"]["reason"]
    assert "not JSON" in by_name["truncated.json"]["reason"]
    assert by_name["wall_00.json"]["failed"] == ["corridor"]
    # stderr is not a terminal here: plain progress lines, one per plan
    assert proc.stderr.count("\n[") + proc.stderr.startswith("[") == total
    assert "plans checked" in proc.stdout and "failed corridor" in proc.stdout
    assert not list(tmp_path.glob(".*tmp"))


@pytest.mark.timeout(120)
def test_all_valid_batch_exits_zero_and_json_format(tmp_path, base):
    for k in range(5):
        (tmp_path / f"p{k}.json").write_text(json.dumps(translated(base, np.array([0.01 * k, 0.0]))))
    proc = atugv(str(tmp_path / "p*.json"), "--format", "json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout)
    assert doc["schema"] == "atugv.verify-batch/1"
    assert doc["summary"]["passed"] == 5 and doc["summary"]["plans"] == 5


@pytest.mark.timeout(120)
def test_request_override_from_the_command_line(tmp_path, base):
    (tmp_path / "p.json").write_text(json.dumps(base))
    assert atugv(str(tmp_path / "p.json"), "--request", "paper_experiment").returncode == 0
    proc = atugv(str(tmp_path / "p.json"), "--request", str(ROOT / "configs/scenarios/paper_simulation.toml"))
    assert proc.returncode == 1  # a four-cell plan against a seven-cell request
    assert "shapes" in proc.stdout


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "args, match",
    [
        (["/nonexistent/plans"], "no such file or directory"),
        (["{tmp}/*.nothing"], "no plan files"),
        (["{tmp}", "--jobs", "0"], "--jobs: must be >= 1"),
        (["{tmp}", "--request", "no_such_scenario"], "--request"),
        (["{tmp}", "--request", "{tmp}/bad.toml"], "corridor"),
        (["{tmp}", "--format", "yaml"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_two(tmp_path, base, args, match):
    (tmp_path / "p.json").write_text(json.dumps(base))
    (tmp_path / "bad.toml").write_text('vehicle = "four_cell"\ncorridor = []\n')
    proc = atugv(*[a.format(tmp=tmp_path) for a in args])
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    last = proc.stderr.strip().splitlines()[-1]  # argparse may print its usage first
    assert last.startswith("atugv verify: error:") and match in last, proc.stderr


def test_verify_skips_its_own_reports_in_the_folder(tmp_path, base, capsys):
    """Issue 14: a report written into the folder being verified is not read back as an
    unreadable plan — neither this run's --report nor an earlier one; a report named on its own
    is still checked (and is unreadable, naming the schema)."""
    import atugv_cli

    for k in range(2):
        (tmp_path / f"plan_{k}.json").write_text(json.dumps(base))
    report = tmp_path / "report.json"
    for _ in range(2):  # the second run finds the first run's report in the folder
        assert atugv_cli.main(["verify", str(tmp_path), "--report", str(report), "--format", "json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["summary"] == {"plans": 2, "passed": 2, "failed": 0, "unreadable": 0, "failed_by_check": {}}
    assert atugv_cli.main(["verify", str(tmp_path), "--report", str(tmp_path / "other.json")]) == 0
    err = capsys.readouterr().err
    assert f"skipped {report}: an atugv.verify-batch/1 document, not a plan" in err
    assert atugv_cli.main(["verify", str(report)]) == 1
    assert "schema: expected 'atugv.plan/1', got 'atugv.verify-batch/1'" in capsys.readouterr().out
