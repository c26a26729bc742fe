"""Shared fixtures: scenario plans are solved once per test session and shared by every test
that needs them (a door solve takes seconds)."""

from __future__ import annotations

import copy
import socket
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("paper_experiment", "paper_simulation", "door", "corridor_turn")

# Property tests: derandomized by default, so a run of `make test` (and CI) tries the same
# examples every time and cannot fail by the luck of the draw; `pytest --hypothesis-profile
# explore` draws new examples (more of them) to look for counter-examples, which then go into
# an @example.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
_hypothesis_settings.register_profile("explore", max_examples=2000, deadline=None)
_hypothesis_settings.load_profile("ci")


@pytest.fixture(scope="session")
def planner_instance():
    from planner.api import Planner

    return Planner()


@pytest.fixture(scope="session")
def scenario_plan(planner_instance) -> Callable[[str, str], dict]:
    """``scenario_plan(name, method)`` -> a deep copy of that scenario's plan (solved once)."""
    from planner.request.parse import load_request

    results: dict[tuple[str, str], object] = {}

    def get(name: str, method: str = "ocp"):
        key = (name, method)
        if key not in results:
            req = load_request(ROOT / "configs" / "scenarios" / f"{name}.toml")
            results[key] = planner_instance.plan(req, method=method)
        return copy.deepcopy(results[key])

    return get


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (tests never use the demo's 7447)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def confirm_arm(session, arm, cells=(), gateway: bool = False) -> None:
    """Confirm ``arm`` for fake parties as the real agents and gateway do
    (runtime.streaming.arm_confirm): a state naming its plan, armed, with its ``Arm.t``."""
    import time

    from runtime import keys
    from runtime.wire import AgentState, GatewayState, GatewayStatus, Mode

    for c in cells:
        session.put(keys.agent_state_key(c), AgentState(time.time(), c, Mode.ARMED, arm.plan_id, -1, (0.0, 0.0), None, 0, 0,
                                                        arm_t=arm.t).to_bytes())
    if gateway:
        session.put(keys.GATEWAY_STATUS, GatewayStatus(time.time(), GatewayState.ARMED, "armed", arm.plan_id, arm_t=arm.t).to_bytes())


def scenario_table(name: str) -> dict:
    """A shipped scenario's request table (configs/scenarios/NAME.toml)."""
    from planner.formats.schema import load_table_file

    return load_table_file(ROOT / "configs" / "scenarios" / f"{name}.toml")


def wait_until(predicate, timeout: float, what: str):
    """Poll a condition with a deadline (the condition is the synchronisation, not the sleep);
    returns its last (true) value."""
    import time

    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)
    return value


def only_error(replies):
    """The one error reply (an ``ErrorReply``) of a Zenoh get; fails on an ok reply or none."""
    from runtime.wire import ErrorReply, decode_plan_reply

    out = []
    for r in replies:
        assert r.ok is None, "expected an error reply"
        out.append(decode_plan_reply(r.err.payload.to_bytes()))
    assert len(out) == 1 and isinstance(out[0], ErrorReply), out
    return out[0]


def cell_effort(plan: dict) -> float:
    """Integral of the summed squared cell accelerations, from a plan's sampled positions."""
    import numpy as np

    t = np.asarray(plan["samples"]["t"])
    pos = np.stack([np.asarray(v) for v in plan["samples"]["cells"].values()], axis=1)
    dt = t[1] - t[0]
    acc = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / dt**2
    return float((acc**2).sum() * dt)


# The smallest vehicle (three powered boundary cells, no elbows): the runtime tests' rig.
THREE_CELL = {
    "name": "three_cell",
    "cell_radius": 0.2,
    "boundary": [[-0.5, -0.288675], [0.5, -0.288675], [0.0, 0.57735]],
    "cells": [{"id": 1, "powered": True}, {"id": 2, "powered": True}, {"id": 3, "powered": True}],
    "limits": {"v_max": 0.3, "a_max": 0.3},
}
