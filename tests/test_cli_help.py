"""Issue 25, section 1: one vocabulary across the command line, help that explains.

Walks every subcommand's parser (so a new command follows the rules too): a description with
its exit codes, a help text for every argument, the shared names for outputs, figure prefixes
and ports, one set of metavars for units, one set of planning methods; the old spellings are
hidden aliases that still work; every doc reference in a help or error text resolves.
"""

from __future__ import annotations

import argparse
import ast
import re
from pathlib import Path

import pytest
from conftest import ROOT

import atugv_cli
from planner.cli_options import ALIASES
from planner.settings import METHODS


def _commands() -> dict[str, argparse.ArgumentParser]:
    parser = atugv_cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


COMMANDS = _commands()


def _visible(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.help is not argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)]


def test_the_walk_sees_every_command():
    assert {"plan", "regions", "plot", "verify", "export", "serve", "stream", "check", "goto", "abort", "agent", "sim",
            "view", "record", "demo", "gateway"} <= set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_says_what_it_does_and_its_exit_codes(name):
    p = COMMANDS[name]
    assert p.description and len(p.description) > 40, f"atugv {name}: no description"
    assert re.search(r"\b[Ee]xit (codes?:? )?0\b", p.description), f"atugv {name}: the description names no exit codes"
    assert re.search(r"\b2\b", p.description), f"atugv {name}: exit 2 (bad input) not named"


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_argument_has_a_help_text(name):
    missing = [a.metavar or a.dest if not a.option_strings else a.option_strings[-1]
               for a in _visible(COMMANDS[name]) if not (a.help or "").strip()]
    assert not missing, f"atugv {name}: no help for {missing}"


# metavars of units: one spelling each (SECONDS, METRES, HZ); these are the others once used
OTHER_UNIT_METAVARS = {"S", "SEC", "SECS", "M", "METERS", "METER", "MS", "UNIX_S", "P_S"}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_metavars_of_units_are_spelled_one_way(name):
    bad = []
    for a in _visible(COMMANDS[name]):
        metavar = a.metavar if isinstance(a.metavar, str) else None
        flag = a.option_strings[-1] if a.option_strings else a.dest
        if metavar in OTHER_UNIT_METAVARS or (metavar or "").endswith("_S"):
            bad.append(f"{flag} {metavar}")
        if a.option_strings and re.search(r"timeout|-in$|-lead$|^--lead$|duration|time-limit|period|max-solve|age", flag) \
                and a.nargs != 0 and metavar != "SECONDS":
            bad.append(f"{flag} {metavar} (a duration: SECONDS)")
        if a.option_strings and re.search(r"tolerance|error$|residual", flag) and metavar != "METRES":
            bad.append(f"{flag} {metavar} (a length: METRES)")
        if a.option_strings and flag in ("--rate",) and metavar != "HZ":
            bad.append(f"{flag} {metavar} (a rate: HZ)")
    assert not bad, f"atugv {name}: {bad}"


# what each command writes, by the one name -o/--output; figure prefixes by --plot PREFIX
OUTPUT_COMMANDS = {"plan", "regions", "export", "record", "demo", "goto"}
FIGURE_COMMANDS = {"plan", "regions", "plot"}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_outputs_figures_and_ports_have_one_name(name):
    flags = {s: a for a in _visible(COMMANDS[name]) for s in a.option_strings}
    assert not {"--out", "--plan-out", "--live-port", "--port"} & set(flags), f"atugv {name}: an old or ambiguous name is shown"
    if name in OUTPUT_COMMANDS:
        assert flags.get("-o") is flags.get("--output") is not None, f"atugv {name}: no -o/--output"
    for a in set(flags.values()):
        if a.metavar == "PREFIX":
            assert a.option_strings == ["--plot"], f"atugv {name}: a figure prefix not named --plot: {a.option_strings}"
        if a.metavar == "PORT":
            assert a.option_strings == ["--view-port"], f"atugv {name}: a TCP port not named --view-port"
    assert ("--plot" in flags) == (name in FIGURE_COMMANDS)


def test_planning_methods_are_the_same_everywhere():
    from runtime.wire import PLAN_METHODS

    assert PLAN_METHODS == METHODS
    for name in ("plan", "goto", "demo"):
        (method,) = [a for a in COMMANDS[name]._actions if "--method" in a.option_strings]
        assert tuple(method.choices) == METHODS, name


def test_help_that_depends_on_another_flag_names_it():
    stream = {s: a for a in COMMANDS["stream"]._actions for s in a.option_strings}
    assert "--replan-lead" in stream["--replan"].help and not re.search(r"\d s ahead", stream["--replan"].help)
    for flag in ("--replan-error", "--replan-lead", "--replan-max", "--replan-from-plan", "--replan-allow-wider"):
        assert stream[flag].help.startswith("with --replan:"), flag
    demo = {s: a for a in COMMANDS["demo"]._actions for s in a.option_strings}
    assert demo["--view-port"].help.startswith("with --live:")
    plan = {s: a for a in COMMANDS["plan"]._actions for s in a.option_strings}
    assert "--method linear" in plan["--duration"].help


def test_the_vehicle_defaults_say_where_they_come_from():
    from planner.configs import rig_vehicle

    assert rig_vehicle() == "four_cell"
    for name in ("agent", "regions"):
        text = " ".join(COMMANDS[name].format_help().split())
        assert "default four_cell: the default_vehicle of configs/servo_map.toml" in text, name


# (old command line, the same with the new names); every alias of planner.cli_options.ALIASES is here
ALIAS_CASES = [
    (["plot", "p.json", "--out", "fig/p"], ["plot", "p.json", "--plot", "fig/p"]),
    (["export", "p.json", "--out", "p.mcap"], ["export", "p.json", "-o", "p.mcap"]),
    (["record", "--out", "r.mcap"], ["record", "--output", "r.mcap"]),
    (["demo", "--out", "runs/x"], ["demo", "-o", "runs/x"]),
    (["demo", "--live", "--live-port", "9000"], ["demo", "--live", "--view-port", "9000"]),
    (["goto", "door", "--plan-out", "g.json"], ["goto", "door", "-o", "g.json"]),
    (["view", "--port", "9001"], ["view", "--view-port", "9001"]),
    (["gateway", "--port", "1=/dev/ttyACM0", "--port", "2=/dev/ttyACM1"],
     ["gateway", "--serial-port", "1=/dev/ttyACM0", "--serial-port", "2=/dev/ttyACM1"]),
]


def _parse(argv: list[str]) -> dict:
    args = vars(atugv_cli.build_parser().parse_args(argv))
    args.pop("handler", None)
    return args


def test_every_alias_is_tested():
    old = {(argv[0], w) for argv, _ in ALIAS_CASES for w in argv if w.startswith("--")} - \
          {(new[0], w) for _, new in ALIAS_CASES for w in new}
    assert old == {(cmd, o) for cmd, m in ALIASES.items() for o in m}


@pytest.mark.parametrize(("old", "new"), ALIAS_CASES, ids=[" ".join(o[:3]) for o, _ in ALIAS_CASES])
def test_old_spellings_still_work_hidden_with_a_note(old, new, capsys):
    assert _parse(old) == _parse(new)
    err = capsys.readouterr().err
    alias = next(w for w in old if w.startswith("--") and w not in new)
    assert f"{alias} is an old spelling of" in err
    assert alias not in COMMANDS[old[0]].format_help().replace(ALIASES[old[0]][alias], "")


def test_an_old_spelling_satisfies_a_required_output_and_clashes_with_the_new_one(capsys):
    with pytest.raises(SystemExit) as exc:
        atugv_cli.build_parser().parse_args(["export", "p.json"])
    assert exc.value.code == 2
    assert "-o/--output is required" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        atugv_cli.build_parser().parse_args(["export", "p.json", "-o", "a.mcap", "--out", "b.mcap"])
    assert "not allowed with" in capsys.readouterr().err


# a doc reference: docs/NAME.md, optionally followed by a quoted section ("docs/runtime.md, 'Streamer'")
DOC_REF = re.compile(r"(?<![\w:/])(docs/[A-Za-z0-9_./-]+\.md)(?:,? ['\"]([^'\"]+)['\"])?")


def _headings(path: Path) -> list[str]:
    """Its headings and the bold leads of its paragraphs (``**Trust.** In the default ...``)."""
    lines = path.read_text().splitlines()
    return ([line.lstrip("#").strip().lower() for line in lines if line.startswith("#")]
            + [m.group(1).lower() for line in lines if (m := re.match(r"\*\*([^*]+)\*\*", line))])


def _resolves(ref: str, section: str | None) -> bool:
    path = ROOT / ref
    if not path.is_file():
        return False
    return section is None or any(section.lower() in h for h in _headings(path))


def _help_texts() -> list[tuple[str, str]]:
    out = []
    for name, p in COMMANDS.items():
        out.append((f"atugv {name} description", " ".join((p.description or "").split())))
        for a in p._actions:
            if a.help and a.help is not argparse.SUPPRESS:
                out.append((f"atugv {name} {a.option_strings or a.dest}", " ".join(a.help.split())))
    return out


def _source_texts() -> list[tuple[str, str]]:
    """Every string in the shipped code (messages, docstrings, f-string parts)."""
    out = []
    for pkg in ("planner", "runtime", "firmware_iface"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and isinstance(node.value, str) and "docs/" in node.value:
                    out.append((f"{path.relative_to(ROOT)}:{node.lineno}", " ".join(node.value.split())))
    out.append(("atugv_cli.py", (ROOT / "atugv_cli.py").read_text()))
    return out


def test_every_doc_reference_in_help_and_messages_resolves():
    texts = _help_texts() + _source_texts()
    refs = [(where, m.group(1), m.group(2)) for where, text in texts for m in DOC_REF.finditer(text)]
    assert len(refs) > 10  # the walk sees the references
    bad = [f"{where}: {ref}" + (f", '{sec}'" if sec else "") for where, ref, sec in refs if not _resolves(ref, sec)]
    assert not bad, bad


def test_a_reference_to_a_missing_section_is_caught():
    assert _resolves("docs/foxglove.md", "Files")
    assert not _resolves("docs/runtime.md", "Foxglove")  # the reference of issue 25
    assert not _resolves("docs/nothing.md", None)


SOLO_ARGV = {"plan": ["plan", "door"]}  # the least each solo command parses (plan needs a request)


@pytest.mark.parametrize("name", sorted(atugv_cli._SOLO_COMMANDS))
def test_a_command_built_alone_has_the_same_parser_as_in_the_whole(name):
    """``atugv abort`` builds only its own parser (to start fast); its help and defaults are the
    ones of the whole parser."""
    alone = atugv_cli.build_parser(name)
    sub = next(a for a in alone._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == [name]
    assert sub.choices[name].format_help() == COMMANDS[name].format_help()
    argv = SOLO_ARGV.get(name, [name])
    solo, whole = vars(alone.parse_args(argv)), vars(atugv_cli.build_parser().parse_args(argv))
    assert solo.pop("handler").__qualname__ == whole.pop("handler").__qualname__  # (a closure made per registration)
    assert solo == whole


def test_atugv_abort_starts_without_numpy_or_the_planner():
    """The stop's process imports the abort, Zenoh, msgspec and the planner's typed errors only:
    measured 0.2 s of CPU to start, against 0.6 s when every command's settings were imported first."""
    import subprocess
    import sys

    heavy = ("numpy", "scipy", "casadi", "clarabel", "planner.model", "planner.solvers", "planner.verification",
             "planner.documents", "runtime.streaming", "runtime.service")
    code = ("import sys, atugv_cli, runtime.abort_cli\n"
            "try:\n    atugv_cli.main(['abort', '--help'])\nexcept SystemExit:\n    pass\n"
            f"print('IMPORTED:' + ' '.join(sorted(m for m in sys.modules if m.startswith({heavy!r}))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage: atugv abort" in out.stdout  # the help was printed: the parser was built and used
    imported = next(line for line in out.stdout.splitlines() if line.startswith("IMPORTED:"))[len("IMPORTED:"):]
    assert imported == "", f"atugv abort imported {imported}"
