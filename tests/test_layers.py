"""The layers are what the imports say (every import, those inside functions included).

``planner`` imports neither ``runtime`` nor ``firmware_iface``; ``firmware_iface`` (the serial
side) never imports ``runtime``. Inside ``planner`` and ``runtime`` each package (or top-level
module) has a layer (``LAYERS``, bottom first, the map of the house in CONTRIBUTING.md): a
module imports only from its own layer or below. And no module imports itself back through
others: the import graph of the modules has no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import ROOT

FORBIDDEN = {"planner": ("runtime", "firmware_iface"), "firmware_iface": ("runtime",)}

# Bottom first; a unit is a package (planner.model) or a top-level module (planner.errors).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("planner.errors", "planner.typed", "planner.settings", "planner.atomic", "planner.threads", "planner.logs", "planner.configs",
     "planner.cli_options"),
    ("planner.formats",),  # the typed tables of the inputs, their loader, the work bounds
    ("planner.model",),  # vehicle, kinematics, corridor, poses, trajectories
    ("planner.constraints",),  # solver-free facts of the constraints
    ("planner.maps",),
    ("planner.request",),
    ("planner.verification",),  # independent of the documents' code and of every solver
    ("planner.documents", "planner.verdict"),
    ("planner.ocp",),  # the problem stated once
    ("planner.solvers",),
    ("planner.api", "planner.replan", "planner.views"),
    ("planner.batch",),
    ("planner.cli",),
    # runtime: the network and the control protocol, then the parties
    ("runtime.keys", "runtime.priority", "runtime.termination"),
    ("runtime.wire", "runtime.zenoh_bridge"),
    ("runtime.access_control", "runtime.client", "runtime.abort", "runtime.arming"),
    ("runtime.abort_cli",),  # atugv abort's command line alone: light to import
    ("runtime.vehicle",),  # agents, their I/O profiles, the measured vehicle, homing
    ("runtime.simulator", "runtime.gateway", "runtime.service"),
    ("runtime.streaming",),
    ("runtime.observe",),
    ("runtime.demo",),
    ("runtime.cli",),
)
LAYER_OF = {unit: k for k, units in enumerate(LAYERS) for unit in units}


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]  # `from pkg import module`
    return out


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module(p): p for pkg in ("planner", "runtime") for p in sorted((ROOT / pkg).rglob("*.py"))}


def _unit(module: str) -> str | None:
    parts = module.split(".")
    for n in (2, 1):
        if ".".join(parts[:n]) in LAYER_OF:
            return ".".join(parts[:n])
    return None


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_lower_package_never_imports_a_higher_one(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module in _imports(path):  # also the imports inside functions
            if module.split(".")[0] in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bad, bad


def test_every_module_has_a_layer():
    missing = sorted(m for m in _modules() if m not in ("planner", "runtime") and _unit(m) is None)
    assert not missing, f"modules in no layer of LAYERS: {missing}"


def test_a_module_imports_only_its_own_layer_or_below():
    bad = []
    for module, path in _modules().items():
        unit = _unit(module)
        if unit is None:
            continue
        for line, name in _imports(path):
            target = _unit(name)
            if target is not None and LAYER_OF[target] > LAYER_OF[unit]:
                bad.append(f"{path.relative_to(ROOT)}:{line} ({unit}) imports {name} ({target}, a higher layer)")
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_modules():
    mods = _modules()
    def targets(path: Path) -> set[str]:
        """The modules an import statement loads: `from pkg import module` loads the module
        (its package's face is run first by Python, but imports nothing back here)."""
        out = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names if a.name in mods}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                subs = {f"{node.module}.{a.name}" for a in node.names} & mods.keys()
                out |= subs if subs else ({node.module} & mods.keys())
        return out

    graph = {m: sorted(n for n in targets(p) if n != m) for m, p in mods.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for n in graph[m]:
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_map_of_the_house_in_contributing_is_the_layers_table():
    """CONTRIBUTING.md's "Layers" table names the units of ``LAYERS``, row by row (a short name
    stands for a module of the package named first in its row)."""
    import re

    text = (ROOT / "CONTRIBUTING.md").read_text()
    rows = []
    for line in text.splitlines():
        m = re.match(r"\| (\d+) \| (.+?) \| .+ \|$", line)
        if not m:
            continue
        names = re.findall(r"`([\w.]+)`", m.group(2))
        package = names[0].split(".")[0]
        rows.append(tuple(sorted(n if "." in n else f"{package}.{n}" for n in names)))
    assert rows == [tuple(sorted(units)) for units in LAYERS]


@pytest.mark.parametrize("package, never", [
    ("planner.views", ("planner.solvers", "planner.ocp", "planner.api", "planner.request", "planner.batch")),
    ("planner.verification", ("planner.solvers", "planner.ocp", "planner.documents", "planner.api", "planner.maps")),
    ("planner.model", ("planner.maps", "planner.request", "planner.documents", "planner.solvers")),
])
def test_views_and_the_checker_read_what_they_must_only(package, never):
    """The views draw documents (with the model and the maps for the regions figure), never a
    solver; the checker is independent of the planner it checks; the model knows no request."""
    bad = []
    for module, path in _modules().items():
        if module == package or module.startswith(package + "."):
            for line, imported in _imports(path):
                if any(imported == n or imported.startswith(n + ".") for n in never):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {imported}")
    assert not bad, bad
