"""bench/results_md.py: one marked section per benchmark, rest of RESULTS.md untouched."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "results_md", Path(__file__).resolve().parents[2] / "bench" / "results_md.py"
)
results_md = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(results_md)


def test_append_then_replace_keeps_other_sections(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nintro text\n")
    results_md.update_section("alpha", "first", path)
    results_md.update_section("beta", "| a |\n|---|\n| 1 |", path)
    results_md.update_section("alpha", "second\nline", path)
    text = path.read_text()
    assert text.startswith("# Results\n\nintro text\n")
    assert "first" not in text
    assert "<!-- BEGIN alpha -->\nsecond\nline\n<!-- END alpha -->" in text
    assert "<!-- BEGIN beta -->\n| a |\n|---|\n| 1 |\n<!-- END beta -->" in text
    assert text.index("alpha") < text.index("beta")
    assert not list(tmp_path.glob(".*tmp"))


def test_creates_missing_file(tmp_path):
    path = tmp_path / "sub" / "RESULTS.md"
    results_md.update_section("x", "body", path)
    assert path.read_text() == "<!-- BEGIN x -->\nbody\n<!-- END x -->\n"


@pytest.mark.parametrize(
    "name, markdown, match",
    [
        ("bad name", "x", "section name"),
        ("a", "<!-- END a -->", "its own markers"),
    ],
)
def test_rejects_bad_input(tmp_path, name, markdown, match):
    with pytest.raises(ValueError, match=match):
        results_md.update_section(name, markdown, tmp_path / "R.md")


def test_unterminated_section_is_an_error(tmp_path):
    path = tmp_path / "R.md"
    path.write_text("<!-- BEGIN a -->\nold\n")
    with pytest.raises(ValueError, match="without END"):
        results_md.update_section("a", "new", path)
    assert path.read_text() == "<!-- BEGIN a -->\nold\n"
