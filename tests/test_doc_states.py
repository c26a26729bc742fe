"""Issue 25, section 2: the state names the docs use are the code's (``GatewayState``,
``Mode``): `atugv check` says `gateway idle` where the walkthrough once said `gateway hold`."""

from __future__ import annotations

import re

from conftest import ROOT

from runtime.wire import GatewayState, Mode

DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
GATEWAY_STATES = {s.value for s in GatewayState}
AGENT_MODES = {m.value for m in Mode}


def _table_first_column(text: str, header: str) -> set[str]:
    lines = text.splitlines()
    start = next(k for k, line in enumerate(lines) if line.replace(" ", "").startswith(header))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(line.split("|")[1].strip())
    return set(rows)


def test_the_gateway_states_table_is_the_code_s():
    text = (ROOT / "docs" / "firmware_protocol.md").read_text()
    assert _table_first_column(text, "|state|meaning|nodes|") == GATEWAY_STATES


# "gateway idle`" (a result line quoted), "gateway `estop`", "gateway reports `fault`/`estop`/`hold`",
# "gateway end in `done`": the word(s) after "gateway" in such phrases are its states
GATEWAY_PHRASES = (re.compile(r", gateway ([a-z_]+)`"), re.compile(r"gateway (?:reports |end in |ends |stays )?((?:`[a-z_]+`/?)+)"))
AGENT_PHRASES = (re.compile(r"agents? (?:end |ends |stay |stays |reports? |leaves? |in )((?:`[a-z_]+`/?)+)"),)


def _named(phrases, text: str) -> list[str]:
    out = []
    for rx in phrases:
        for m in rx.finditer(" ".join(text.split())):
            out += [w for w in re.split(r"[`/]+", m.group(1)) if w]
    return out


def test_every_gateway_state_and_agent_mode_the_docs_name_exists():
    gateway, agent = [], []
    for path in DOCS:
        text = path.read_text()
        gateway += [(path.name, w) for w in _named(GATEWAY_PHRASES, text)]
        agent += [(path.name, w) for w in _named(AGENT_PHRASES, text)]
    assert len(gateway) >= 5 and len(agent) >= 2  # the phrases are found
    assert [g for g in gateway if g[1] not in GATEWAY_STATES and g[1] != "gateway"] == []
    assert [a for a in agent if a[1] not in AGENT_MODES] == []


def test_the_check_line_names_the_gateway_state_by_its_enum():
    from runtime.streaming.preflight import PreflightReport

    line = PreflightReport({1: 0.01}, GatewayState.IDLE.value, frozenset()).summary()
    assert line.endswith(", gateway idle")
    # the walkthrough's step 3 quotes the state of a fresh rig (tests/runtime/test_walkthrough.py checks the real line)
    assert re.search(r"\), gateway idle`", " ".join((ROOT / "docs" / "runtime.md").read_text().split()))
