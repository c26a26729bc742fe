"""The command line's shared vocabulary: the names every subcommand uses for the same thing, and
old spellings kept as hidden aliases for a release.

- ``-o/--output``: where a command writes its result (a plan, a corridor, an MCAP file, a folder);
- ``--plot PREFIX``: the prefix of the figures a command writes (``PREFIX_<figure>.png``);
- ``--serial-port``: a serial device (``gateway``); ``--view-port``: the live view's TCP port
  (``view``, ``demo``);
- metavars: ``SECONDS``, ``METRES``, ``HZ``, ``N`` for durations, lengths, rates and counts.

An alias is a second argparse action with the same ``dest``, help ``argparse.SUPPRESS`` (not
shown) and no default of its own; using it works as the new name does and prints one note on
stderr naming the new spelling.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

# old spelling of an option -> the new one, per command; checked by tests/test_cli_help.py
ALIASES: dict[str, dict[str, str]] = {}


def _alias_action(base: type[argparse.Action], old: str, new: str) -> type[argparse.Action]:
    class Alias(base):  # type: ignore[valid-type, misc]
        def __call__(self, parser: Any, namespace: Any, values: Any, option_string: str | None = None) -> None:
            print(f"{parser.prog}: note: {option_string or old} is an old spelling of {new} (it will go in a later release)",
                  file=sys.stderr)
            super().__call__(parser, namespace, values, option_string)

    Alias.__name__ = f"Alias_{base.__name__}"
    return Alias


def add_alias(container: Any, action: argparse.Action, *old: str, command: str = "") -> argparse.Action:
    """Hidden options ``old`` that do what ``action`` does (same dest, type, choices, nargs).
    ``container`` is the parser or group that holds ``action`` (a mutually exclusive group keeps
    its exclusivity for the alias too)."""
    kwargs: dict[str, Any] = {"dest": action.dest, "help": argparse.SUPPRESS, "default": argparse.SUPPRESS}
    if isinstance(action, (argparse._StoreAction, argparse._AppendAction)):
        kwargs.update(type=action.type, choices=action.choices, metavar=action.metavar, nargs=action.nargs)
    elif not isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        raise TypeError(f"add_alias: no alias for a {type(action).__name__}")
    alias = container.add_argument(*old, action=_alias_action(type(action), old[0], action.option_strings[-1]), **kwargs)
    if command:
        for o in old:
            ALIASES.setdefault(command, {})[o] = action.option_strings[-1]
    return alias


def add_output(parser: Any, command: str, metavar: str, help: str, *, required: bool = False,
               old: tuple[str, ...] = (), type: Any = None, dest: str = "output") -> argparse.Action:
    """``-o/--output METAVAR`` (the command's result), with the old spellings ``old`` as hidden
    aliases. A required output is a required mutually exclusive group of the option and its
    aliases, so that an old spelling satisfies it."""
    holder = parser.add_mutually_exclusive_group(required=True) if required else parser
    action = holder.add_argument("-o", "--output", dest=dest, type=type, default=None, metavar=metavar, help=help)
    if old:
        add_alias(holder, action, *old, command=command)
    return action


__all__ = ["ALIASES", "add_alias", "add_output"]
