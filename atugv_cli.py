"""The one console script ``atugv``: a dispatcher over the subcommands of each package.

Each package exposes ``register(subparsers)`` in its ``cli`` module; handlers return an exit
code. Typed errors are turned into exit codes here and only here (see ``planner.errors``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any

# Modules that contribute subcommands; a module that does not exist yet is skipped.
_COMMAND_MODULES = ("planner.cli.commands", "planner.cli.verify", "planner.cli.export", "runtime.cli", "runtime.gateway.cli")


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that shows every option's default: "(default X)" is appended to a help text that
    does not already name its default (flags that are off by default and options without a
    default are left alone)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (action.option_strings and "default" not in text and default is not None and default is not False
                and default != [] and default is not argparse.SUPPRESS):
            text = f"{text} (default %(default)s)".lstrip()
        return text


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose help shows the defaults (``DefaultsHelpFormatter``);
    the subcommands' parsers are made of this class too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


# Commands whose parser is built alone when they are the one asked for: the stop must not wait
# for every other command's settings to import (``atugv abort`` starts in ~0.3 s, not ~1.2 s),
# nor a plan for the runtime's and the exporters'. The same function adds them to the whole
# parser, so their help is the same either way. (module, its function that registers the command)
_SOLO_COMMANDS = {"abort": ("runtime.abort_cli", "register"), "plan": ("planner.cli.commands", "register_plan")}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser, or with ``command`` one of ``_SOLO_COMMANDS`` only that command's."""
    parser = Parser(prog="atugv", description="ATUGV planning and runtime")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if command in _SOLO_COMMANDS:
        module_name, function = _SOLO_COMMANDS[command]
        getattr(importlib.import_module(module_name), function)(sub)
        return parser
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from planner.errors import AtugvError, one_line
    from planner.threads import pin_environment

    pin_environment()  # before any numeric library loads: one BLAS/OpenMP thread

    given = sys.argv[1:] if argv is None else argv
    parser = build_parser(given[0] if given else None)
    args = parser.parse_args(given)
    if getattr(args, "log_level", None):
        from planner.logs import configure_logging

        configure_logging(args.log_level)
    try:
        return int(args.handler(args) or 0)
    except AtugvError as exc:
        print(f"atugv {args.command}: error: {one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"atugv {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (`atugv verify ... | head`): stop quietly
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
