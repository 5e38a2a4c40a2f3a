"""Marker files: JSON objects mapping a landmark name to a position ``[x, y, z]`` in metres.

    {
      "wrist_l": [0.412, -0.031, 0.902],
      "knee_r":  [-0.101, -0.052, 0.498]
    }

Names are free strings (letters, digits, ``_``, ``-``, ``.``; 1-64 characters); the names on a
scan must be among the template's. Positions are world coordinates of points on (or near) the
surface; the registration snaps template markers to the closest template surface point.
A file may instead hold ``{"format": "scape-markers/1", "markers": {...}}`` (what
:func:`write_markers` writes), with optional ``"units": "m"`` and free ``"comment"``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import write_json

MARKERS_FORMAT = "scape-markers/1"


_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def validate_markers(obj: Any, where: str = "markers") -> dict[str, np.ndarray]:
    """Check a name -> [x, y, z] mapping; returns name -> (3,) float64 (InputError otherwise)."""
    if isinstance(obj, dict) and "markers" in obj and isinstance(obj.get("markers"), dict):
        fmt = obj.get("format", MARKERS_FORMAT)
        if fmt != MARKERS_FORMAT:
            raise InputError(f"{where}: unknown format {fmt!r}, expected {MARKERS_FORMAT!r}")
        units = obj.get("units", "m")
        if units != "m":
            raise InputError(f"{where}: units must be 'm', got {units!r}")
        obj = obj["markers"]
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected a JSON object mapping names to [x, y, z]")
    if not obj:
        raise InputError(f"{where}: no markers")
    out: dict[str, np.ndarray] = {}
    for name, xyz in obj.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"{where}: bad marker name {name!r} (letters, digits, _ - . ; 1-64 characters)")
        if (not isinstance(xyz, (list, tuple)) or len(xyz) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xyz)):
            raise InputError(f"{where}: marker {name!r} must be [x, y, z] numbers, got {xyz!r}")
        p = np.asarray(xyz, dtype=np.float64)
        if not np.isfinite(p).all():
            raise InputError(f"{where}: marker {name!r} has NaN or infinite coordinates")
        if np.abs(p).max() > 100.0:
            raise InputError(f"{where}: marker {name!r} at {xyz} is over 100 m from the origin (units are metres)")
        out[name] = p
    return out


def read_markers(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read and validate a marker JSON file: name -> (3,) float64."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: marker file not found")
    import json

    try:
        obj = json.loads(path.read_text(encoding="utf-8"), parse_constant=lambda c: float("nan"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return validate_markers(obj, where=str(path))


def write_markers(path: str | os.PathLike, markers: dict[str, Any], comment: str | None = None) -> None:
    """Write name -> [x, y, z] (validated) atomically in the ``scape-markers/1`` wrapper."""
    m = validate_markers({k: [float(v) for v in np.asarray(p, float).ravel()] for k, p in markers.items()},
                         where=str(path))
    doc: dict[str, Any] = {"format": MARKERS_FORMAT, "units": "m",
                           "markers": {k: [float(x) for x in v] for k, v in m.items()}}
    if comment:
        doc["comment"] = comment
    write_json(path, doc)
