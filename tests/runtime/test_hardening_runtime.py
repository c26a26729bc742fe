"""Hardening, second round (issue 21), runtime side: map queries solved in the workers (the
service's process stays flat, a bad request is answered at once), multicast scouting as an
exposure, ``atugv record`` on a full disk, ``atugv export`` of the largest plan, the archive's
byte quota on disk. Real Zenoh sessions on 127.0.0.1, real processes, a real full file system."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, free_port, only_error, wait_until
from conftest import scenario_table as table
from test_hardening_maps import inline, maze_png, maze_query, png

from planner.errors import BadInput, SolverFailure
from runtime import keys
from runtime.client import request_plan, wait_for_service
from runtime.service.server import PlannerService, ServiceSettings
from runtime.wire import PlanQuery, decode_plan_reply
from runtime.zenoh_bridge import ZenohSettings, check_exposure, open_session, peer_settings

TIMEOUT = 120.0


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


class RssWatch:
    """The largest RSS (MB) of this process while it runs (sampled every 20 ms)."""

    def __init__(self) -> None:
        self.before = _rss_mb()
        self.peak = self.before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, _rss_mb())

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak - self.before


# ---- 1. map queries are the workers' work ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_map_queries_are_decoded_and_routed_in_the_workers(tmp_path, caplog):
    """Six queries, each with a 2000 x 2000 maze inline and its own client id: before, each
    was decoded and routed in the Zenoh callback one after another (46 s), a bad request sent
    then was answered after 45 s and the service's process grew from 69 MB to 1.2 GB. Now the
    callback answers them at once: the queue (3 here) admits three, the others are ``busy``;
    a bad request is answered while the three are solved (< 1 s by the service's own log
    line); the service's process stays flat; a map of the maps folder beyond the pixel cap is
    refused by the worker. Tolerant of a loaded machine: a solve may take minutes."""
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "big.png").write_bytes(png(np.full((7000, 7000), 254, np.uint8)))
    (maps / "big.yaml").write_text("image: big.png\nresolution: 0.05\n")
    maze = maze_png(2000)
    port = free_port()
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server, \
            open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
        settings = ServiceSettings(archive=tmp_path / "plans.sqlite", workers=2, worker_nice=0, maps=maps, max_queue=3,
                                   max_solve_s=600.0)
        with PlannerService(server, settings) as svc:
            assert wait_for_service(client, 60)
            watch = RssWatch()
            with caplog.at_level("INFO", logger="atugv.service"):
                attacks = [client.get(keys.PLANNER_PLAN, payload=maze_query(maze, client=f"attacker-{k}").to_bytes(), timeout=700)
                           for k in range(6)]
                replies = [next(iter(r)) for r in attacks[3:]]  # answered at once: the queue is full
                assert [decode_plan_reply(r.err.payload.to_bytes()).kind for r in replies] == ["busy"] * 3
                assert svc.in_flight == 3
                t0 = time.monotonic()
                gif = only_error(client.get(keys.PLANNER_PLAN, payload=PlanQuery(inline(_gif())).to_bytes(), timeout=30))
                took = time.monotonic() - t0
                assert gif.kind == "bad_request" and "a GIF file; a map image is a PNG or PGM file" in gif.message, gif.message
                assert svc.in_flight == 3, f"answered after a map query ({took:.2f} s): queued behind them?"
                line = wait_until(lambda: next((r.getMessage() for r in caplog.records if "GIF" in r.getMessage()), None), 10,
                                  "the service's log line of the bad request")
                assert float(re.search(r": bad_request in ([0-9.]+) s: ", line).group(1)) < 1.0, line
                outcomes = []
                for replies in attacks[:3]:
                    r = next(iter(replies), None)
                    outcomes.append("no reply" if r is None else "ok" if r.ok is not None
                                    else decode_plan_reply(r.err.payload.to_bytes()).message)
                assert outcomes == ["ok"] * 3, outcomes
                big = only_error(client.get(keys.PLANNER_PLAN, payload=PlanQuery(
                    {"vehicle": "four_cell", "map": "big.yaml", "start": {"d": [1.0, 1.0]}, "goal": {"d": [2.0, 1.0]}}).to_bytes(), timeout=300))
                assert big.kind == "bad_request" and "7000 x 7000 pixels, more than" in big.message, big.message
                assert request_plan(client, PlanQuery(table("paper_experiment"), "linear"), timeout=300)["status"] == "optimal"
            grew = watch.stop()
    assert grew < 150, f"the service's process grew by {grew:.0f} MB"


def _gif() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("L", (8, 8), 254).save(buf, format="GIF")
    return buf.getvalue()


# ---- multicast scouting is an exposure -----------------------------------------------------------
def test_a_loopback_configuration_without_a_scouting_key_is_refused(tmp_path, capsys):
    """Zenoh's default scouts by multicast (224.0.0.224:7446) on every interface: before, a
    configuration listening on loopback with no ``scouting`` key passed the exposure check."""
    import zenoh

    conf_file = tmp_path / "loopback.json5"
    conf_file.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:%d"] } }' % free_port())
    with pytest.raises(BadInput, match=r"zenoh: multicast scouting \(scouting/multicast/enabled is not false: Zenoh's default, UDP 224\.0\.0\.224:7446\)"):
        check_exposure(zenoh.Config.from_file(str(conf_file)), insecure=False)
    check_exposure(zenoh.Config.from_file(str(conf_file)), insecure=True)
    assert "warning: --insecure: multicast scouting" in capsys.readouterr().err
    code = __import__("atugv_cli").main(["abort", "--config", str(conf_file)])
    assert code == 2 and "multicast scouting" in capsys.readouterr().err
    # the embedded default and every plain shipped configuration switch it off
    check_exposure(ZenohSettings().to_config(), insecure=False)
    for name in ("peer_loopback", "router", "client"):
        check_exposure(zenoh.Config.from_file(str(ROOT / "configs" / "zenoh" / f"{name}.json5")), insecure=False)


# ---- atugv record on a full disk -----------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 256 kB tmpfs (root only); unmounted afterwards."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a small tmpfs")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_record_on_a_full_disk_says_so_stops_with_exit_2_and_keeps_a_readable_file(small_disk):
    """Before: the recording thread died silently at ENOSPC, Ctrl-C then gave a traceback and
    exit 1, and only a hidden temporary file was left."""
    from mcap.reader import make_reader

    out = small_disk / "run.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(peer_settings(listen=[ep])) as session:
        proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "record", "-o", str(out), "--connect", ep], cwd=ROOT,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert "recording" in proc.stderr.readline()
            pub = session.declare_publisher("atugv/test/fill")
            wait_until(lambda: pub.matching_status.matching, 20, "the recorder's subscription")
            payload = json.dumps({"t": 1.0, "pad": "x" * 2000}).encode()
            k = 0
            while proc.poll() is None and k < 20_000:  # ~40 MB offered to a 256 kB disk: it fills
                pub.put(payload)
                k += 1
                if k % 50 == 0:
                    time.sleep(0.01)  # let the recorder write (a flood would only queue)
            code = proc.wait(30)
            err = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    assert code == 2, err
    assert "Traceback" not in err
    assert re.search(r"atugv record: error: cannot write .*\.run\.mcap\.\d+\.tmp: No space left on device; stopping", err), err
    assert re.search(r"run\.mcap: cannot write \(No space left on device\); recording stopped, .* kept in .*run\.mcap", err), err
    with open(out, "rb") as f:  # a complete MCAP file: every message up to the full disk
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n > 20, err
    assert not list(small_disk.glob(".run.mcap*"))


@pytest.mark.timeout(60)
def test_record_recover_finishes_a_partial_file(tmp_path, capsys):
    import atugv_cli
    from runtime.observe.runlog import McapSink

    partial = tmp_path / ".run.mcap.12345.tmp"
    sink = McapSink(open(partial, "wb"))
    sink.raw("atugv/x", "json", ("atugv.Json", "jsonschema", b"{}"), b'{"a": 1}', 1, 1)
    sink.idle()
    sink.file.close()  # as a killed recorder leaves it
    assert atugv_cli.main(["record", "-o", str(tmp_path / "run.mcap"), "--recover"]) == 0
    assert "recovered 1 messages" in capsys.readouterr().err
    assert atugv_cli.main(["record", "-o", str(tmp_path / "run.mcap"), "--recover"]) == 2
    assert "nothing to recover" in capsys.readouterr().err


# ---- atugv export of the largest plan --------------------------------------------------------
@pytest.fixture(scope="module")
def largest_plan(tmp_path_factory):
    """A 198 001-sample plan (3600 s at 55 Hz, the four-cell vehicle): the samples bound allows 200 000."""
    from planner.api import Planner
    from planner.documents.plan_file import write_plan

    path = tmp_path_factory.mktemp("largest") / "plan.json"
    t = table("paper_experiment")
    result = Planner().plan(t, method="linear", rate_hz=55.0, duration=3600.0)
    assert result.ok, result.message
    write_plan(path, result.plan)
    return path


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_export_of_the_largest_plan_is_bounded(largest_plan, tmp_path):
    """Before: over 300 s (every frame copied every sample); now the frames are at most
    ``planner.views.scene.MAX_FRAMES`` (a 3600 s plan at 20 Hz would be 72 000) and each costs the
    same whatever the plan's length."""
    from mcap.reader import make_reader

    from planner.views.scene import MAX_FRAMES

    out = tmp_path / "plan.mcap"
    proc = subprocess.run([sys.executable, "-m", "atugv_cli", "export", str(largest_plan), "-o", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"frames/s \(at most 20000 frames\)", proc.stderr), proc.stderr
    with open(out, "rb") as f:
        frames = sum(1 for _s, ch, _m in make_reader(f).iter_messages(topics=["/scene/vehicle"]))
    assert MAX_FRAMES - 1 <= frames <= MAX_FRAMES + 1
    assert not list(tmp_path.glob(".plan.mcap*"))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_killed_export_leaves_no_temporary_file(largest_plan, tmp_path):
    out = tmp_path / "plan.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "atugv_cli", "export", str(largest_plan), "-o", str(out)], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: list(tmp_path.glob(".plan.mcap.*.tmp")) or proc.poll() is not None, 240, "the export's temporary file")
        assert proc.poll() is None, "the export ended before it could be stopped"
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    err = proc.stderr.read()
    assert code == 130 and "interrupted" in err and "Traceback" not in err, err
    assert not list(tmp_path.iterdir()), list(tmp_path.iterdir())


# ---- the archive quota bounds what is on disk --------------------------------------------------
def test_the_archive_byte_quota_bounds_the_files_on_disk(tmp_path):
    """Before: ``--archive-max-bytes 5000000`` kept a 5.77 MB plan, and 23 MB were on disk
    (database and WAL)."""
    from runtime.service.archive import PlanArchive

    path = tmp_path / "a.sqlite"
    with PlanArchive(path, max_rows=10_000, max_bytes=5_000_000) as archive:
        with pytest.raises(SolverFailure, match=r"plan big is 5770002 bytes with its request, more than the archive quota of 5000000 bytes"):
            archive.insert("big", "{}", os.urandom(5_770_000), 1.0)
        assert archive.ids() == []
        for k in range(8):
            archive.insert(f"p{k}", "{}", os.urandom(1_500_000), 2.0 + k)
            assert archive.disk_bytes() <= 5_000_000, (k, archive.disk_bytes())
        assert archive.ids() == ["p5", "p6", "p7"]  # the newest that fit
        assert archive.get("p7") is not None
    on_disk = sum(p.stat().st_size for p in tmp_path.iterdir())
    assert on_disk <= 5_000_000, on_disk


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_plan_larger_than_the_archive_quota_is_refused_over_the_service(tmp_path):
    port = free_port()
    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server, \
            open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
        settings = ServiceSettings(archive=tmp_path / "plans.sqlite", workers=1, worker_nice=0, archive_max_bytes=20_000)
        with PlannerService(server, settings):
            assert wait_for_service(client, 30)
            err = only_error(client.get(keys.PLANNER_PLAN, payload=PlanQuery(table("paper_experiment"), "linear").to_bytes(), timeout=60))
            assert err.kind == "failed" and "more than the archive quota of 20000 bytes (atugv serve --archive-max-bytes)" in err.message
