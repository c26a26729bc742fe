"""Independent offline verification of plan files (``atugv verify``); see docs/verification.md."""

from planner.verification.checks import Tolerances
from planner.verification.report import CheckResult, VerificationReport, VerificationStatus
from planner.verification.spec import spec_from_request
from planner.verification.verify import CHECK_NAMES, verify_bytes, verify_document, verify_file

__all__ = [
    "CHECK_NAMES",
    "CheckResult",
    "Tolerances",
    "VerificationReport",
    "VerificationStatus",
    "spec_from_request",
    "verify_bytes",
    "verify_document",
    "verify_file",
]
