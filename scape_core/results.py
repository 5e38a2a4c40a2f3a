"""The result convention shared by registration and completion.

Every fit result carries ``converged`` (bool), ``status`` (one of :data:`STATUSES`),
``message`` (one line for a person) and ``diagnostics`` (a JSON-able dict of figures):

- ``"converged"``: the fit reached its tolerance and no quality check flagged it;
- ``"not_converged"``: it stopped at its iteration cap before reaching its tolerance;
- ``"low_confidence"``: it finished, but a quality check flagged it (the message says which).
"""

from __future__ import annotations

STATUSES = ("converged", "not_converged", "low_confidence")


def fit_status(converged: bool, flagged: bool) -> str:
    """The status of a fit that did or did not reach its tolerance and was or was not flagged."""
    if flagged:
        return "low_confidence"
    return "converged" if converged else "not_converged"
