"""Issue 20, item 5: the closed loop on a busy ground station (real processes).

A ground station plans, views and records while it streams. The real-time side (``atugv
stream``, ``agent``, ``sim``, ``gateway``; ``runtime.priority``) runs in ``SCHED_RR``, ahead of
the observers and of anything else busy. The benchmark with the door is
``bench/busy_bench.py`` (bench/RESULTS.md, section ``busy``).
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import signal
import subprocess
import sys
import threading

import pytest
from conftest import THREE_CELL, free_port, wait_until

from planner.api import Planner
from planner.documents.plan_file import write_plan
from runtime.wire import AgentState, Mode
from runtime.zenoh_bridge import open_session, peer_settings

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

CELLS = (1, 2, 3)
CAN_RR = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 10


def _plan(tmp_path, goal_x: float):
    req = {"vehicle": THREE_CELL, "start": {"d": [0.0, 0.0]},
           "goal": {"lambda1": 1.0, "lambda2": 1.0, "sigma_r": 0.0, "sigma_d": 0.0, "d": [goal_x, 0.0]},
           "corridor": [{"vertices": [[-3, -3], [3, -3], [3, 3], [-3, 3]]}]}
    doc = Planner().plan(req, method="linear").plan
    from planner.verification import verify_document

    doc["verification"] = verify_document(doc).to_dict()
    return write_plan(tmp_path / f"plan{goal_x}.json", doc), doc


class Procs:
    """Child processes, each with its output in a file (a pipe nobody reads would block a chatty
    agent mid-run), all stopped at the end: busy loops first, then the agents, then the rest."""

    def __init__(self, folder):
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def atugv(self, name, *argv):
        with open(self.folder / f"{name}.log", "wb") as log:
            self.procs[name] = subprocess.Popen([sys.executable, "-m", "atugv_cli", *argv], stdout=log, stderr=subprocess.STDOUT)
        return self.procs[name]

    def spin(self, name):
        code = "import signal, sys\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\nwhile True: pass\n"
        self.procs[name] = subprocess.Popen([sys.executable, "-c", code])

    def wait_line(self, name, word, timeout=60.0):
        wait_until(lambda: word in (self.folder / f"{name}.log").read_text(errors="replace") or self.procs[name].poll() is not None,
                   timeout, f"{name} printing '{word}'")
        assert self.procs[name].poll() is None, (self.folder / f"{name}.log").read_text(errors="replace")

    def stop(self):
        order = sorted(self.procs, key=lambda n: (not n.startswith("busy"), not n.startswith("agent")))
        for n in order:
            p = self.procs[n]
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _published(stderr: str) -> int:
    last = stderr.strip().splitlines()[-1]
    assert "atugv stream: completed" in last, stderr
    return int(last.split(" ticks published")[0].rsplit(" ", 1)[1])


@pytest.mark.timeout(240)
@pytest.mark.skipif(not CAN_RR, reason="the real-time class (SCHED_RR) needs root, CAP_SYS_NICE or `ulimit -r 10`")
def test_stream_beside_view_record_and_two_busy_loops(tmp_path):
    """The rig (``atugv sim``, three ``atugv agent``) streamed by ``atugv stream`` beside
    ``atugv view`` (its client subscribed to everything), ``atugv record`` and two processes
    spinning on both cores: the plan completes and no agent ever leaves ``tracking`` for
    ``deadman`` during it. Before issue 20 the door run failed like this (``agent_lost``)."""
    path, doc = _plan(tmp_path, 1.8)
    vfile = tmp_path / "vehicle.json"
    vfile.write_text(json.dumps(THREE_CELL))
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    rig = ["--vehicle", str(vfile), "--connect", ep]
    procs = Procs(tmp_path)
    modes: dict[int, list[tuple[float, Mode, str | None]]] = {c: [] for c in CELLS}

    def on_state(s):
        st = AgentState.from_bytes(s.payload.to_bytes())
        modes[st.cell].append((st.t, st.mode, st.plan_id))

    viewer = Viewer(f"ws://127.0.0.1:{port}")
    with open_session(peer_settings(listen=[ep])) as a:
        sub = a.declare_subscriber("atugv/state/agent/*", on_state)
        try:
            procs.atugv("sim", "sim", "--seed", "5", *rig)
            for c in CELLS:
                procs.atugv(f"agent{c}", "agent", "--cell", str(c), *rig)
            procs.atugv("record", "record", "-o", str(tmp_path / "run.mcap"), "--connect", ep)
            procs.atugv("view", "view", "--view-port", str(port), "--connect", ep)
            procs.wait_line("view", "serving")
            viewer.start()
            assert viewer.reading.wait(60), viewer.error
            for i in range(2):
                procs.spin(f"busy{i}")
            stream = subprocess.run([sys.executable, "-m", "atugv_cli", "stream", str(path), "--start-in", "1.0",
                                     "--alive-timeout", "60", "--connect", ep], capture_output=True, text=True, timeout=150)
        finally:
            viewer.stop()
            procs.stop()
            sub.undeclare()
    assert stream.returncode == 0, stream.stderr
    _published(stream.stderr)
    assert viewer.messages > 100 and viewer.error is None, (viewer.messages, viewer.error)  # the view served a client throughout
    # from the first tracking state of the plan to its last, every state of every agent is tracking
    for c in CELLS:
        ours = [(t, m) for t, m, pid in modes[c] if pid == doc["id"]]
        tracking = [t for t, m in ours if m is Mode.TRACKING]
        assert tracking, (c, ours[:5])
        during = [m for t, m in ours if tracking[0] <= t <= tracking[-1]]
        assert set(during) == {Mode.TRACKING}, (c, [m.value for m in during if m is not Mode.TRACKING])


class Viewer:
    """A Foxglove WebSocket client that subscribes to every channel advertised and reads all it
    is sent until ``stop()`` (a viewer attached to ``atugv view``)."""

    def __init__(self, url):
        self.url, self.messages, self.error = url, 0, None
        self.reading, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join(30)

    async def _main(self):
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], open_timeout=30, max_size=None) as ws:
                next_id = 1
                while not self._stop.is_set():
                    try:
                        frame = await asyncio.wait_for(ws.recv(), timeout=0.5)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg.get("op") == "advertise":
                            subs = [{"id": next_id + i, "channelId": ch["id"]} for i, ch in enumerate(msg["channels"])]
                            next_id += len(subs)
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    else:
                        self.messages += 1
                        self.reading.set()
        except BaseException as exc:
            self.error = exc
            self.reading.set()
