"""The verifier's verdict applied to a plan document, in one place.

A plan is only as good as the independent verifier says (``planner.verification``): its report
goes into the document's ``verification``, and a plan that does not pass gets status
``failed`` with the failed checks named in its message. The planner applies it to every plan
it makes (``planner.solvers.solve``); the command line and the batches to a plan that comes
without a report.
"""

from __future__ import annotations

from typing import Any

from planner.verification import VerificationReport, verify_document


def apply_verdict(plan: dict[str, Any], report: VerificationReport) -> bool:
    """Put ``report`` into ``plan``; a plan that fails gets status ``failed`` and the failed
    checks appended to its message. Whether it passed."""
    plan["verification"] = report.to_dict()
    if report.passed:
        return True
    plan["status"] = "failed"
    message = plan.get("message", "")
    plan["message"] = (message + "; " if message else "") + "verification failed: " + ", ".join(report.failed_checks)
    return False


def verify_into(plan: dict[str, Any]) -> bool:
    """Verify ``plan`` with the independent checker unless it already carries a report (the
    planner's), then record the verdict; whether it passed."""
    if "verification" in plan:
        ver = plan["verification"]
        passed = ver.get("status") == "passed"
        if not passed and plan.get("status") != "failed":
            plan["status"] = "failed"
            failed = ", ".join(ver.get("failed", []))
            plan["message"] = (plan.get("message", "") + f"; verification failed: {failed}").lstrip("; ")
        return passed
    return apply_verdict(plan, verify_document(plan))


__all__ = ["apply_verdict", "verify_into"]
