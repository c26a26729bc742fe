"""Verification results: one ``CheckResult`` per check, gathered in a ``VerificationReport``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Mapping

REPORT_SCHEMA = "atugv.verification/1"


class VerificationStatus(str, Enum):
    PASSED = "passed"
    FAILED = "failed"
    UNREADABLE = "unreadable"


def _num(x: float | None) -> float | None:
    """A JSON-safe float (None for missing or non-finite values), rounded to 12 significant digits."""
    if x is None:
        return None
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.12g}")


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one check.

    ``worst`` is the most critical value found (in ``unit``), ``limit`` the bound it is compared
    with, ``time`` (s) and ``where`` (e.g. ``"cell 3"``, ``"link 5-4"``, ``"cells 4-5"``,
    ``"sample 17"``) locate it. A skipped check (a prerequisite failed) has ``passed=False``
    and ``skipped=True``; it does not count as a failure of its own.
    """

    name: str
    passed: bool
    worst: float | None = None
    limit: float | None = None
    time: float | None = None
    where: str | None = None
    message: str = ""
    unit: str = ""
    skipped: bool = False

    @property
    def failed(self) -> bool:
        return not self.passed and not self.skipped

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "passed": self.passed}
        for key in ("worst", "limit", "time"):
            val = _num(getattr(self, key))
            if val is not None:
                out[key] = val
        if self.where:
            out["where"] = self.where
        if self.unit:
            out["unit"] = self.unit
        if self.message:
            out["message"] = self.message
        if self.skipped:
            out["skipped"] = True
        return out


def skipped(name: str, reason: str) -> CheckResult:
    return CheckResult(name=name, passed=False, message=f"skipped: {reason}", skipped=True)


@dataclass(frozen=True)
class VerificationReport:
    """The verdict on one plan. ``reason`` says why an unreadable plan could not be checked."""

    status: VerificationStatus
    checks: tuple[CheckResult, ...] = ()
    path: str | None = None
    plan_id: str | None = None
    reason: str = ""
    tolerances: dict[str, float] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.status is VerificationStatus.PASSED

    @property
    def failed_checks(self) -> tuple[str, ...]:
        """Names of the checks that failed (skipped ones excluded)."""
        return tuple(c.name for c in self.checks if c.failed)

    def check(self, name: str) -> CheckResult:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """Compact and JSON-serializable; suited to be stored in a plan as ``verification``."""
        out: dict[str, Any] = {"schema": REPORT_SCHEMA, "status": self.status.value, "passed": self.passed}
        if self.plan_id:
            out["plan_id"] = self.plan_id
        if self.path:
            out["path"] = self.path
        if self.reason:
            out["reason"] = self.reason
        if self.status is not VerificationStatus.UNREADABLE:
            out["failed"] = list(self.failed_checks)
            out["checks"] = [c.to_dict() for c in self.checks]
        if self.tolerances:
            out["tolerances"] = dict(self.tolerances)
        return out


def unreadable(reason: str, path: str | None = None, plan_id: str | None = None) -> VerificationReport:
    return VerificationReport(status=VerificationStatus.UNREADABLE, path=path, plan_id=plan_id, reason=reason)


def failed_checks(report: Mapping[str, Any]) -> list[str]:
    """The failed checks of a verification report dict, each with its worst value and place
    when given (``"corridor (worst 0.31 m, limit 0 m, cell 2, t=4.2 s)"``). Uses the report's
    ``failed`` list when present, else ``checks`` (skipped checks are not failures)."""
    checks = report.get("checks", [])
    if isinstance(checks, Mapping):
        checks = [{"name": k, **(v if isinstance(v, Mapping) else {"passed": v})} for k, v in checks.items()]
    by_name = {str(c.get("name", k)): c for k, c in enumerate(checks) if isinstance(c, Mapping)}
    if isinstance(report.get("failed"), list):
        names = [str(n) for n in report["failed"]]
    else:
        names = [n for n, c in by_name.items() if c.get("passed") is False and not c.get("skipped")]
    out = []
    for name in names:
        c = by_name.get(name, {})
        unit = f" {c['unit']}" if c.get("unit") else ""
        details = [f"{label} {c[key]:.4g}{unit}" for key, label in (("worst", "worst"), ("limit", "limit"))
                   if isinstance(c.get(key), (int, float))]
        if c.get("where"):
            details.append(str(c["where"]))
        if isinstance(c.get("time"), (int, float)):
            details.append(f"t={c['time']:.3g} s")
        out.append(f"{name} ({', '.join(details)})" if details else name)
    return out
