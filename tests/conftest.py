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


@pytest.fixture(scope="session")
def planner_instance():
    from planner.api import Planner

    return Planner()


@pytest.fixture(scope="session")
def scenario_plan(planner_instance) -> Callable[[str, str], dict]:
    """``scenario_plan(name, method)`` -> a deep copy of that scenario's plan (solved once)."""
    from planner.request import load_request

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
