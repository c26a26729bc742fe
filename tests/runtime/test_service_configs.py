"""The shipped Zenoh configurations load, and a router + client deployment carries the keys."""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port

from runtime import keys
from runtime.wire import Abort, AgentState, Mode
from runtime.zenoh_bridge import ZenohSettings, open_session

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "zenoh"


@pytest.mark.parametrize("name, mode, listen, connect", [
    ("peer_loopback", "peer", ["tcp/127.0.0.1:7447"], []),
    ("router", "router", ["tcp/127.0.0.1:7447"], []),
    ("client", "client", None, ["tcp/127.0.0.1:7447"]),
])
def test_config_files_load(name, mode, listen, connect):
    conf = zenoh.Config.from_file(str(CONFIGS / f"{name}.json5"))

    def get(key):
        return json.loads(conf.get_json(key))

    assert get("mode") == mode
    assert get("scouting/multicast/enabled") is False
    if listen is not None:
        assert get("listen/endpoints") == listen
    assert get("connect/endpoints") == connect


def test_every_config_file_is_tested():
    # the plain three here; the secure templates are filled by scripts/make_test_certs.py and
    # run in tests/runtime/test_security_zenoh.py
    assert sorted(p.stem for p in CONFIGS.glob("*.json5")) == [
        "client", "peer_loopback", "router", "secure_client", "secure_router"
    ]
    root = Path(__file__).resolve().parents[2]
    filler = (root / "scripts" / "make_test_certs.py").read_text()
    assert "secure_router.json5" in filler and "secure_client.json5" in filler
    assert "make_test_certs" in (root / "tests" / "runtime" / "test_security_zenoh.py").read_text()


@pytest.mark.timeout(60)
def test_router_and_client_files_deploy_on_loopback():
    """The deployment files with only the endpoints overridden (random port instead of 7447)."""
    port = free_port()
    router = ZenohSettings(config_file=CONFIGS / "router.json5", listen=(f"tcp/127.0.0.1:{port}",))
    robot = ZenohSettings(config_file=CONFIGS / "client.json5", connect=(f"tcp/127.0.0.1:{port}",))
    with open_session(router) as ground, open_session(robot) as r1, open_session(robot) as r2:
        got: "queue.Queue[Abort]" = queue.Queue()
        alive = threading.Event()

        def obey(sample) -> None:  # robot 2 plays agent 1: record the abort and confirm it
            abort = Abort.from_bytes(sample.payload.to_bytes())
            got.put(abort)
            r2.put(keys.agent_state_key(1), AgentState(time.time(), 1, Mode.ABORTED, None, -1, (0.0, 0.0), None, 0, 0,
                                                       abort_reason=abort.reason, abort_id=abort.abort_id).to_bytes())

        sub = r2.declare_subscriber(keys.CONTROL_ABORT, obey)
        tok = r2.liveliness().declare_token(keys.alive_agent_key(1))
        lsub = r1.liveliness().declare_subscriber(keys.alive_agent_key(1), lambda s: alive.set(), history=True)
        try:
            assert alive.wait(10), "robot 2's token not seen by robot 1 through the router"
            # client to client through the router, and router to client: sent and confirmed
            from runtime.abort import AbortStatus, send_abort

            assert send_abort(r1, "from robot 1").status is AbortStatus.CONFIRMED
            assert got.get(timeout=5).reason == "from robot 1"
            assert send_abort(ground, "from the ground").status is AbortStatus.CONFIRMED
            while got.get(timeout=5).reason == "from robot 1":
                pass  # repeats of the first abort
        finally:
            lsub.undeclare()
            tok.undeclare()
            sub.undeclare()


@pytest.mark.timeout(60)
def test_a_client_that_keeps_trying_says_so_and_connects_once_the_router_is_up(capsys):
    """Issue 14: a long-running command's client (client.json5 retries forever) says where it
    connects, says again every notice period while no router answers, and connects once one
    does (notice period 0.5 s here instead of 10 s)."""
    import time

    port = free_port()
    robot = ZenohSettings(config_file=CONFIGS / "client.json5", connect=(f"tcp/127.0.0.1:{port}",), retry_notice_s=0.5)
    opened = threading.Event()

    def run() -> None:
        with open_session(robot) as session:
            assert list(session.info.routers_zid())
            opened.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    seen = ""
    while seen.count(f"still not connected to tcp/127.0.0.1:{port} after") < 2:
        assert time.monotonic() < deadline, seen
        seen += capsys.readouterr().err
        time.sleep(0.05)  # polling the captured stderr: it has no event
    assert seen.startswith(f"atugv: connecting to tcp/127.0.0.1:{port} as a client, until it answers (Ctrl-C to stop)...")
    assert not opened.is_set()
    router = ZenohSettings(config_file=CONFIGS / "router.json5", listen=(f"tcp/127.0.0.1:{port}",))
    with open_session(router):
        assert opened.wait(20), "the client did not connect once the router was up"
        thread.join(10)
