"""Batches without a cluster: the scheduler address policy, the batch form of ``atugv plan``
(its bad arguments, one output per request, skipping what is already planned), in this process."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

import atugv_cli
from planner.batch.address import TlsFiles, check_scheduler_address
from planner.errors import BadInput

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("address, tls, insecure, match", [
    ("tcp://10.1.2.3:8786", None, False, "beyond loopback without TLS"),
    ("tcp://example.org:8786", None, False, "beyond loopback without TLS"),
    ("tls://127.0.0.1:8786", None, False, "is TLS: give --tls-ca"),
    ("ucx://127.0.0.1:8786", None, False, "scheme 'ucx://' is not one of"),
    ("tcp://127.0.0.1:8786", TlsFiles(Path("a"), Path("b"), Path("c")), False, "use tls://127.0.0.1:8786"),
    ("tls://127.0.0.1:8786", TlsFiles(Path("/nope/ca.pem"), Path("b"), Path("c")), False, "--tls-ca: '/nope/ca.pem' is not a file"),
    ("not an address", None, False, "is not a scheduler address"),
])
def test_scheduler_addresses_refused(address, tls, insecure, match):
    with pytest.raises(BadInput, match=re.escape(match) if "'" in match else match):
        check_scheduler_address(address, tls, insecure)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tcp://localhost:8786", "tcp://[::1]:8786", "tcp://127.0.0.2:1"])
def test_loopback_schedulers_need_nothing(address, capsys):
    assert check_scheduler_address(address, None, False) is None
    assert capsys.readouterr().err == ""


def test_insecure_beyond_loopback_is_warned(capsys):
    assert check_scheduler_address("tcp://10.1.2.3:8786", None, True) is None
    assert "warning: --insecure" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["plan", "door", "paper_simulation"], "-o: several requests are planned into a folder"),
    (["plan", "door", "paper_simulation", "-o", "OUT", "--plot", "x"], "--plot/--warm-start: only for a single request"),
    (["plan", "door", "paper_simulation", "-o", "OUT", "--jobs", "0"], "--jobs: must be >= 1"),
    (["plan", "door", "paper_simulation", "-o", "OUT", "--insecure"], "only with --scheduler"),
    (["plan", "door", "paper_simulation", "-o", "OUT", "--scheduler", "tcp://10.0.0.1:8786"], "beyond loopback without TLS"),
    (["plan", "door", "paper_simulation", "-o", "OUT", "--scheduler", "tcp://127.0.0.1:8786", "--jobs", "2"], "a --scheduler has its own"),
    (["plan", "REQ", "REQ2", "-o", "OUT"], "would both be written to"),
    (["plan", "door", "--jobs", "2", "-o", "OUTFILE"], "names a file; give a folder"),
    (["verify", "PLANS", "--jobs", "0"], "--jobs: must be >= 1"),
])
def test_batch_bad_arguments_exit_2_in_one_line(tmp_path, capsys, argv, match):
    req = tmp_path / "a"
    req.mkdir()
    shutil.copy(ROOT / "configs/scenarios/door.toml", req / "door.toml")
    (tmp_path / "b").mkdir()
    shutil.copy(ROOT / "configs/scenarios/door.toml", tmp_path / "b" / "door.toml")
    plans = tmp_path / "plans"
    plans.mkdir()
    (plans / "p.json").write_text("{}")
    subst = {"OUT": str(tmp_path / "out"), "OUTFILE": str(tmp_path / "out" / "door.json"), "REQ": str(req), "REQ2": str(tmp_path / "b"), "PLANS": str(plans)}
    code = atugv_cli.main([subst.get(a, a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and re.search(re.escape(match), err), err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_batch_plan_in_process_writes_each_plan_and_skips_on_rerun(tmp_path, capsys):
    req = tmp_path / "req"
    req.mkdir()
    shutil.copy(ROOT / "configs/scenarios/paper_simulation.toml", req / "sim.toml")
    (req / "broken.toml").write_text("vehicle = [")
    out = tmp_path / "out"
    argv = ["plan", str(req), "paper_experiment", "-o", str(out), "--method", "linear", "--jobs", "1"]
    assert atugv_cli.main([*argv, "--report", str(tmp_path / "r.json")]) == 1
    text = capsys.readouterr().out
    assert "broken" in text and "bad_request" in text and "malformed toml" in text
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["schema"] == "atugv.plan-batch/1"
    assert {r["name"]: r["status"] for r in rep["requests"]} == {"broken": "bad_request", "sim": "planned",
                                                                  "paper_experiment": "planned"}
    assert sorted(p.name for p in out.iterdir()) == ["paper_experiment.json", "sim.json"]
    ids = {r["name"]: r["plan_id"] for r in rep["requests"]}
    assert atugv_cli.main(["verify", str(out)]) == 0
    capsys.readouterr()
    # re-run: skipped (same id); a plan edited since is planned again
    doc = json.loads((out / "sim.json").read_text())
    doc["samples"]["q"][3][5] += 0.01
    (out / "sim.json").write_text(json.dumps(doc))
    assert atugv_cli.main([*argv, "--report", str(tmp_path / "r2.json")]) == 1
    again = {r["name"]: (r["status"], r["plan_id"]) for r in json.loads((tmp_path / "r2.json").read_text())["requests"]}
    assert again["paper_experiment"] == ("skipped", None)
    assert again["sim"] == ("planned", ids["sim"])
    # the broken request fixed: exit 0, the others skipped
    (req / "broken.toml").unlink()
    assert atugv_cli.main(argv) == 0
    assert "2 already planned" in capsys.readouterr().out
