"""Typed exceptions of the whole product, each with its documented CLI exit code.

They are raised anywhere inside and turned into exit codes (``atugv_cli``) or wire error
replies (``runtime``) in exactly one place each.
"""

from __future__ import annotations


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
