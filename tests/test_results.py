"""The result convention shared by registration and completion (scape_core.results)."""

from __future__ import annotations

import numpy as np

from scape_core.completion.state import Completion
from scape_core.registration.config import RegistrationResult
from scape_core.results import STATUSES, fit_status


def _completion(**diag) -> Completion:
    return Completion(np.zeros((4, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((1, 3)), None, np.zeros(3), diag)


def test_fit_status_orders_a_flag_before_convergence():
    assert fit_status(True, False) == "converged"
    assert fit_status(False, False) == "not_converged"
    assert fit_status(True, True) == fit_status(False, True) == "low_confidence"
    assert set(STATUSES) == {"converged", "not_converged", "low_confidence"}


def test_a_completion_reports_status_and_message_from_its_diagnostics():
    ok = _completion(converged=True, low_confidence=False, warnings=[])
    assert ok.converged and ok.status == "converged" and ok.message == "converged"
    capped = _completion(converged=False, low_confidence=False, warnings=[])
    assert not capped.converged and capped.status == "not_converged" and "iteration cap" in capped.message
    flagged = _completion(converged=True, low_confidence=True, warnings=["coverage 3 % below 5 %"])
    assert flagged.status == "low_confidence" and "coverage 3 %" in flagged.message


def test_a_registration_reports_the_same_convention():
    ok = RegistrationResult(np.zeros((4, 3)), True, "converged", 3, 1e-4, 2e-4, 0.9, 0.0)
    bad = RegistrationResult(np.zeros((4, 3)), False, "did not converge: coverage 0.10", 3, 1e-4, 2e-4, 0.1, 0.0)
    assert ok.status == "converged" and ok.diagnostics["status"] == "converged"
    assert bad.status == "low_confidence" and not bad.diagnostics["converged"]
    assert bad.diagnostics["message"] == bad.message == "did not converge: coverage 0.10"
    assert {"converged", "status", "message"} <= set(bad.diagnostics)
