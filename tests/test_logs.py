"""--log-level and the atugv.* loggers (planner.logs)."""

from __future__ import annotations

import argparse
import logging

import pytest

from planner.logs import add_log_arguments, configure_logging


@pytest.fixture()
def atugv_logger():
    root = logging.getLogger("atugv")
    saved = (list(root.handlers), root.level, root.propagate)
    yield root
    root.handlers[:], root.level, root.propagate = saved[0], saved[1], saved[2]


def test_level_filters_and_format(atugv_logger, capsys):
    configure_logging("warning")
    logging.getLogger("atugv.service").info("hidden line")
    logging.getLogger("atugv.service").warning("shown line")
    err = capsys.readouterr().err
    assert "hidden line" not in err
    (line,) = err.splitlines()
    assert line.endswith("Z WARNING atugv.service: shown line")
    configure_logging("debug")  # reconfiguring replaces the handler, never doubles lines
    logging.getLogger("atugv.agent").debug("once")
    assert capsys.readouterr().err.count("once") == 1


def test_flag_choices():
    p = argparse.ArgumentParser()
    add_log_arguments(p)
    assert p.parse_args([]).log_level == "info"
    with pytest.raises(SystemExit):
        p.parse_args(["--log-level", "loud"])
    with pytest.raises(ValueError, match=r"--log-level: one of debug, info, warning, error, got 'loud'"):
        configure_logging("loud")


@pytest.mark.parametrize("command", ["serve", "stream", "agent", "sim", "demo", "gateway", "view", "record"])
def test_every_long_running_command_takes_log_level(command):
    from atugv_cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    assert any("--log-level" in a.option_strings for a in sub._actions), command


def test_handler_follows_stderr_when_it_is_replaced(atugv_logger, capsys):
    import io
    import sys

    configure_logging("info")
    old = sys.stderr
    replaced = io.StringIO()
    sys.stderr = replaced
    try:
        logging.getLogger("atugv.agent").info("to the new stderr")
    finally:
        sys.stderr = old
    assert "to the new stderr" in replaced.getvalue()
