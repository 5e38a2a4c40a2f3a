"""Every figure of the models learned from registrations beside its oracle figure.

A stage that learns from the register stage's meshes reports its figures under ``registered.*``
(``pose_model.registered.heldout_scape_mean_mm``, ``completion.registered.wbx+markers.scape_mean_mm``)
beside the same figures of the models learned from the GT meshes (the oracle: no registration
error reaches them). :func:`registered_vs_oracle` pairs them, for metrics.json's
``registered_vs_oracle`` and the report's table.
"""

from __future__ import annotations

PREFIX = "registered."

#: (stage, figure) -> the oracle figure to set beside it when it is not the unprefixed one: the
#: pose model's oracle scored on the same held-out poses as the registered model (its split
#: leaves out the poses whose registration did not converge)
LIKE_FOR_LIKE = {("pose_model", "heldout_scape_mean_mm"): "registered.oracle_heldout_scape_mean_mm"}


def registered_vs_oracle(stage_metrics: dict[str, dict]) -> list[dict]:
    """Rows ``{stage, figure, registered, oracle, difference}`` for every accuracy figure under
    ``registered.*`` (errors, agreements, explained variance) whose oracle figure the same stage
    also reports (``difference`` = registered - oracle).
    ``stage_metrics``: stage name -> ``{"metrics": {...}}`` (the runner's). Empty when nothing
    learned from registrations beside the oracle."""
    rows = []
    for stage, st in stage_metrics.items():
        m = st.get("metrics", {})
        for key, value in m.items():
            if not key.startswith(PREFIX) or key in LIKE_FOR_LIKE.values():
                continue
            figure = key[len(PREFIX):]
            if not _accuracy(figure):
                continue
            oracle = m.get(LIKE_FOR_LIKE.get((stage, figure), figure))
            if not _number(value) or not _number(oracle):
                continue
            rows.append({"stage": stage, "figure": figure, "registered": value, "oracle": oracle,
                         "difference": round(float(value) - float(oracle), 4)})
    return rows


def _accuracy(figure: str) -> bool:
    """The figures worth setting side by side: errors (``*_mean_mm``, ``*_p95_mm``), agreements and
    explained variance; not counts, seconds or gains (a gain is two errors already shown)."""
    if "gain_vs_" in figure or "seconds" in figure:
        return False
    return figure.endswith(("_mean_mm", "_p95_mm", "agreement", "variance_explained"))


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x == x
