"""Accuracy regression checks: a run's metrics against thresholds stored in the repository.

A thresholds file is TOML; each table is named by a dotted path into ``metrics.json``'s
``stages`` (``"STAGE.FIGURE"``) and holds ``min`` and/or ``max``::

    ["pose_model.heldout_scape_mean_mm"]
    max = 9.0      # mm; measured 7.3 when this was set

:func:`check` returns one row per threshold; a row fails when the figure is missing or
out of its bounds, and the message names the figure, its value and the bound it crossed.

Updating after an intended change (documented in README): run the quickstart, then
``scape check runs/quickstart/metrics.json --suggest > tests/regression/quickstart.toml``,
review the diff (every loosened bound needs a reason in the commit message), commit.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from scape_core.errors import InputError


@dataclass(frozen=True)
class CheckRow:
    figure: str
    value: float | None
    min: float | None
    max: float | None
    ok: bool
    message: str


def load_thresholds(path: str | Path) -> dict[str, dict[str, float]]:
    """Read and validate a thresholds file: figure -> {min?, max?}."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    out = {}
    for key, bounds in data.items():
        if not isinstance(bounds, dict) or "." not in key:
            raise InputError(f"{path}: {key}: expected a table named STAGE.FIGURE with min and/or max")
        extra = set(bounds) - {"min", "max"}
        if extra or not bounds:
            raise InputError(f"{path}: {key}: unknown key(s) {', '.join(sorted(extra)) or '(none given)'}; "
                             f"allowed: min, max")
        for b, v in bounds.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{path}: {key}.{b}: expected a number, got {v!r}")
        out[key] = {b: float(v) for b, v in bounds.items()}
    return out


def _lookup(metrics: dict, figure: str):
    stage, _, name = figure.partition(".")
    st = metrics.get("stages", {}).get(stage)
    if st is None:
        return None
    return st.get("metrics", {}).get(name)


def check(metrics: dict, thresholds: dict[str, dict[str, float]]) -> list[CheckRow]:
    """Compare every thresholded figure; rows in the thresholds' order."""
    rows = []
    for figure, b in thresholds.items():
        v = _lookup(metrics, figure)
        lo, hi = b.get("min"), b.get("max")
        if v is None or isinstance(v, (str, bool)) or (isinstance(v, float) and math.isnan(v)):
            rows.append(CheckRow(figure, None, lo, hi, False, f"{figure}: missing from the metrics"))
            continue
        v = float(v)
        if lo is not None and v < lo:
            rows.append(CheckRow(figure, v, lo, hi, False, f"{figure} = {v:.4g} fell below its minimum {lo:.4g}"))
        elif hi is not None and v > hi:
            rows.append(CheckRow(figure, v, lo, hi, False, f"{figure} = {v:.4g} rose above its maximum {hi:.4g}"))
        else:
            rows.append(CheckRow(figure, v, lo, hi, True, f"{figure} = {v:.4g} ok"))
    return rows


def suggest(metrics: dict, thresholds: dict[str, dict[str, float]], margin: float = 0.25) -> str:
    """A thresholds file with the same figures, bounds re-centred on the current values with
    a relative ``margin`` (errors and times get max = v * (1 + margin); shares and counts
    get min = v * (1 - margin / 5))."""
    lines = ["# Accuracy thresholds for the quickstart scenario (tests/test_regression.py).",
             "# Regenerate after an intended change: scape check METRICS --suggest > this file; review the diff."]
    for figure, b in thresholds.items():
        v = _lookup(metrics, figure)
        if v is None:
            continue
        v = float(v)
        lines.append(f'\n["{figure}"]')
        if "max" in b:
            lines.append(f"max = {v * (1 + margin):.4g}    # measured {v:.4g}")
        if "min" in b:
            lines.append(f"min = {v * (1 - margin / 5):.4g}    # measured {v:.4g}")
    return "\n".join(lines) + "\n"
