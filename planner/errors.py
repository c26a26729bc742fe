"""Typed exceptions of the whole product, each with its documented CLI exit code.

They are raised anywhere inside and turned into exit codes (``atugv_cli``) or wire error
replies (``runtime``) in exactly one place each.
"""

from __future__ import annotations


def one_line(text: str) -> str:
    """``text`` with control characters (newlines, escapes) written as escapes: a message
    quoting an input (a vehicle name, a key, a wire value) stays one line and cannot forge
    log or terminal lines."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


class AtugvError(Exception):
    """Base of every expected failure. ``kind`` is the wire name, ``exit_code`` the CLI code."""

    kind = "failed"
    exit_code = 4


class BadInput(AtugvError):
    """Malformed or invalid input (file, key, type, value). Exit code 2."""

    kind = "bad_request"
    exit_code = 2


class Infeasible(AtugvError):
    """The request cannot be satisfied; the message says why (region, numbers). Exit code 3."""

    kind = "infeasible"
    exit_code = 3


class SolverFailure(AtugvError):
    """The solver gave up; the message names the most violated constraints. Exit code 4."""

    kind = "failed"
    exit_code = 4


class Busy(AtugvError):
    """The planner service has no room for the query now (its queue, or this client's share,
    is full); try again later. Exit code 75 (EX_TEMPFAIL)."""

    kind = "busy"
    exit_code = 75


class Unreachable(AtugvError):
    """A Zenoh client could not connect within its time (``--connect-timeout``): no router
    answered at its endpoints, or the router refused this client (wrong user, password or
    certificate: Zenoh does not say which). Exit code 69 (EX_UNAVAILABLE)."""

    kind = "failed"
    exit_code = 69


class Abandoned(SolverFailure):
    """A queued query whose querier stopped waiting before its solve could start: dropped
    unsolved."""
