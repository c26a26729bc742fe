"""Public entry point of the plan verifier (the implementation is ``planner.verification``)."""

from planner.verification import (  # noqa: F401
    CHECK_NAMES,
    CheckResult,
    Tolerances,
    VerificationReport,
    VerificationStatus,
    spec_from_request,
    verify_document,
    verify_file,
)

__all__ = [
    "CHECK_NAMES",
    "CheckResult",
    "Tolerances",
    "VerificationReport",
    "VerificationStatus",
    "spec_from_request",
    "verify_document",
    "verify_file",
]
