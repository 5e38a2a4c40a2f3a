"""Accuracy regression checks: a run's metrics against thresholds stored in the repository.

A thresholds file is TOML; each table is named by a dotted path into ``metrics.json``'s
``stages`` (``"STAGE.FIGURE"``, quoted) and holds ``min`` and/or ``max``::

    ["pose_model.heldout_scape_mean_mm"]
    max = 9.0      # mm; measured 7.3 when this was set

The gate never passes vacuously. :func:`load_thresholds` (and :func:`check_thresholds`, which
:func:`check` and :func:`suggest` apply to thresholds given as a dict) refuse, with an
:class:`~scape_core.errors.InputError` naming the file and ``table.key``: a file with no
figures, a bound that is not a finite number (TOML allows ``nan`` and ``inf``), a table
with ``min`` greater than ``max``. :func:`check_metrics` refuses a metrics object whose
``stages`` is not an object of stage tables, or a stage whose ``metrics`` is not an object.

:func:`check` returns one row per threshold; a row fails when the figure is missing, is not
a finite number (the message names its type: str, bool, dict, list, null, NaN, inf) or is
out of its bounds, and the message names the figure, its value and the bound it crossed.
:func:`suggest` refuses (InputError naming the figure) a figure that is missing or not a
finite number: a bound re-centred on a non-number is meaningless.

Updating after an intended change (documented in README): run the quickstart, then
``scape check runs/quickstart/metrics.json --suggest > NEW.toml`` (not the thresholds file
itself: the shell empties it before scape reads it), move NEW.toml over
tests/regression/quickstart.toml, review the diff (every loosened bound needs a reason in
the commit message), commit.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scape_core.errors import InputError
from scape_core.validate import check_real, read_toml


@dataclass(frozen=True)
class CheckRow:
    figure: str
    value: float | None
    min: float | None
    max: float | None
    ok: bool
    message: str


def _json_type(v: Any) -> str:
    """The JSON name of ``v``'s type, for messages: null, bool, str, list, dict, int, float."""
    return "null" if v is None else type(v).__name__


def _type_name(v: Any) -> str:
    """How a JSON value is named in messages: its JSON type (null, list, ...), with the value
    for scalars."""
    if isinstance(v, bool):
        return f"bool {str(v).lower()}"
    if isinstance(v, str):
        return f"str {v[:40]!r}"
    if isinstance(v, float) and not math.isfinite(v):
        return "NaN" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, numbers.Integral):
        return f"an integer too large for a float ({str(v)[:12]}...)"
    return _json_type(v)


def _finite(v: Any) -> float | None:
    """``v`` as a float when it is a finite real number (not a bool; numpy scalars allowed), else None."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    try:
        f = float(v)
    except OverflowError:  # a JSON integer beyond the float range
        return None
    return f if math.isfinite(f) else None


def _check_bounds(where: str, key: str, bounds: Any) -> dict[str, float]:
    """One table of a thresholds file, validated: {min?, max?} as finite floats, min <= max."""
    stage, _, name = key.partition(".")
    if not isinstance(bounds, dict) or not stage or not name:
        raise InputError(f'{where}: {key}: expected a table named "STAGE.FIGURE" (quoted, e.g. '
                         f'["scan.coverage_mean"]) with min and/or max')
    extra = set(bounds) - {"min", "max"}
    if extra or not bounds:
        raise InputError(f"{where}: {key}: unknown key(s) {', '.join(sorted(extra)) or '(none given)'}; "
                         f"allowed: min, max")
    out = {b: check_real(f"{where}: {key}.{b}", v) for b, v in bounds.items()}
    if "min" in out and "max" in out and out["min"] > out["max"]:
        raise InputError(f"{where}: {key}: min {out['min']:g} is greater than max {out['max']:g}; "
                         f"expected min <= max")
    return out


def check_thresholds(data: Any, where: str | Path = "thresholds") -> dict[str, dict[str, float]]:
    """Validate parsed thresholds (figure -> {min?, max?}); InputError naming ``where`` and the
    table when there are no figures, a bound is not a finite number or min > max."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected tables named STAGE.FIGURE, got {type(data).__name__}")
    if not data:
        hint = (f". If it was the target of `scape check --suggest > {where}`, the shell emptied it: "
                f"restore it from git") if isinstance(where, Path) else ""
        raise InputError(f"{where}: no thresholds (expected tables named \"STAGE.FIGURE\" with min and/or "
                         f"max); a gate with no figures would pass anything{hint}")
    return {key: _check_bounds(str(where), key, bounds) for key, bounds in data.items()}


def load_thresholds(path: str | Path) -> dict[str, dict[str, float]]:
    """Read and validate a thresholds file: figure -> {min?, max?}.

    InputError naming the file when it is missing, a folder, binary, not UTF-8, not TOML, or
    fails :func:`check_thresholds`."""
    path = Path(path)
    return check_thresholds(read_toml(path, "thresholds TOML file"), path)


def check_metrics(metrics: Any, where: str | Path = "metrics") -> dict[str, dict]:
    """The ``stages`` of a metrics object, validated: stage -> {"metrics": {figure: value}, ...}.

    InputError naming ``where`` and the field when the top level is not an object, ``stages``
    is missing or not an object, a stage is not an object or its ``metrics`` is not an object."""
    if not isinstance(metrics, dict):
        raise InputError(f"{where}: expected an object ({{...}}) at the top level, got {_json_type(metrics)}")
    if "stages" not in metrics:
        raise InputError(f"{where}: stages: missing; expected an object of stage tables (is this a "
                         f"run's metrics.json?)")
    stages = metrics["stages"]
    if not isinstance(stages, dict):
        raise InputError(f"{where}: stages: expected an object of stage tables, got {_json_type(stages)}")
    for name, st in stages.items():
        if not isinstance(st, dict):
            raise InputError(f"{where}: stages.{name}: expected an object (a stage table), "
                             f"got {_json_type(st)}")
        figs = st.get("metrics", {})
        if not isinstance(figs, dict):
            raise InputError(f"{where}: stages.{name}.metrics: expected an object of figures, "
                             f"got {_json_type(figs)}")
    return stages


_MISSING = object()


def _lookup(stages: dict[str, dict], figure: str) -> Any:
    """The value of ``STAGE.FIGURE`` in validated ``stages``; ``_MISSING`` when absent."""
    stage, _, name = figure.partition(".")
    return stages.get(stage, {}).get("metrics", {}).get(name, _MISSING)


def _row(figure: str, raw: Any, lo: float | None, hi: float | None) -> CheckRow:
    """One figure against its bounds."""
    if raw is _MISSING:
        return CheckRow(figure, None, lo, hi, False, f"{figure}: missing from the metrics")
    v = _finite(raw)
    if v is None:
        return CheckRow(figure, None, lo, hi, False,
                        f"{figure}: expected a finite number, got {_type_name(raw)}")
    if lo is not None and v < lo:
        return CheckRow(figure, v, lo, hi, False, f"{figure} = {v:.4g} fell below its minimum {lo:.4g}")
    if hi is not None and v > hi:
        return CheckRow(figure, v, lo, hi, False, f"{figure} = {v:.4g} rose above its maximum {hi:.4g}")
    return CheckRow(figure, v, lo, hi, True, f"{figure} = {v:.4g} ok")


def check(metrics: dict, thresholds: dict[str, dict[str, float]],
          where: str | Path = "metrics") -> list[CheckRow]:
    """Compare every thresholded figure; rows in the thresholds' order.

    ``where`` (the metrics file) names the source in errors about a malformed metrics object."""
    thresholds = check_thresholds(thresholds)
    stages = check_metrics(metrics, where)
    return [_row(figure, _lookup(stages, figure), b.get("min"), b.get("max"))
            for figure, b in thresholds.items()]


def _measured(stages: dict[str, dict], figure: str, where: str | Path) -> float:
    """The finite value of ``figure`` for :func:`suggest`; InputError naming it otherwise."""
    raw = _lookup(stages, figure)
    if raw is _MISSING:
        raise InputError(f"{where}: stages.{figure.replace('.', '.metrics.', 1)}: missing; "
                         f"cannot suggest a bound for {figure}")
    v = _finite(raw)
    if v is None:
        raise InputError(f"{where}: stages.{figure.replace('.', '.metrics.', 1)}: expected a finite "
                         f"number, got {_type_name(raw)}; cannot suggest a bound for {figure}")
    return v


def suggest(metrics: dict, thresholds: dict[str, dict[str, float]], margin: float = 0.25,
            where: str | Path = "metrics") -> str:
    """A thresholds file with the same figures, bounds re-centred on the current values with
    a relative ``margin`` (errors and times get max = v + |v| * margin; shares and counts
    get min = v - |v| * margin / 5).

    InputError naming ``where`` and the figure when a thresholded figure is missing or not a
    finite number (the file would silently lose it, or get a meaningless bound)."""
    thresholds = check_thresholds(thresholds)
    stages = check_metrics(metrics, where)
    lines = ["# Accuracy thresholds for the quickstart scenario (tests/test_regression.py).",
             "# Regenerate after an intended change: scape check METRICS --suggest > NEW.toml (not this",
             "# file: the shell empties it first), move NEW.toml over this file, review the diff."]
    for figure, b in thresholds.items():
        v = _measured(stages, figure, where)
        lines.append(f'\n["{figure}"]')
        if "max" in b:
            lines.append(f"max = {v + abs(v) * margin:.4g}    # measured {v:.4g}")
        if "min" in b:
            lines.append(f"min = {v - abs(v) * margin / 5:.4g}    # measured {v:.4g}")
    return "\n".join(lines) + "\n"
