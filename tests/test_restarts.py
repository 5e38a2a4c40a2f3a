"""The marker-free restarts: each fit's distance to the chosen one, and the flag when they disagree."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.parametrize("apart_mm, flagged", [(5.0, False), (60.0, True)])
def test_restarts_that_end_far_apart_flag_the_completion(monkeypatch, apart_mm, flagged):
    """Two marker-free fits of one scan from other subsamples: each one's mean per-vertex distance
    to the chosen fit is recorded, and one over RESTART_SPREAD_WARN flags the result."""
    import importlib
    from types import SimpleNamespace

    from scape_core.completion.settings import CompletionSettings
    from scape_core.completion.state import Completion

    C = importlib.import_module("scape_core.completion.complete")      # the module, not the function
    V = np.random.default_rng(0).normal(size=(50, 3))

    def fake_fit(model, markers, P, N, *, settings, **kw):
        shift = 0.0 if settings.seed == 0 else apart_mm / 1e3
        diag = {"warnings": [], "low_confidence": False, "scan_to_model_truncated_mm": 5.0, "seconds": 0.1,
                "stopped_at_a_tail": False}
        return Completion(V + [shift, 0, 0], np.tile(np.eye(3), (2, 1, 1)), np.zeros((1, 3)), None, np.zeros(3), diag)

    monkeypatch.setattr(C, "fit_once", fake_fit)
    monkeypatch.setattr(C, "completion_objective", lambda model, c, *a, **k: {"total": float(c.vertices[0, 0])})
    s = CompletionSettings.from_dict({"restarts": {"count": 2, "workers": 1}, "hop": {"parts": 0}})
    scan = (np.zeros((10, 3)), np.tile([0.0, -1.0, 0.0], (10, 1)))
    out = C._best_of_restarts(SimpleNamespace(), scan, None, None, None, s, None)
    dists = [r["mean_distance_to_chosen_mm"] for r in out.diagnostics["restarts"]]
    assert dists[0] == pytest.approx(0.0) and dists[1] == pytest.approx(apart_mm)
    assert out.low_confidence is flagged
    assert any("does not pin the body down" in w for w in out.warnings) is flagged
