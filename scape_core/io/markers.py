"""Marker files: JSON objects mapping a landmark name to a position ``[x, y, z]`` in metres.

    {
      "wrist_l": [0.412, -0.031, 0.902],
      "knee_r":  [-0.101, -0.052, 0.498]
    }

Names are strings of 1-64 characters: letters (any script), digits, ``_``, spaces and
``. , - / ( ) ' + #`` (real body-scan surveys write names like ``"Left toe"``, ``"Small of the
Back"`` or ``"Rt. Radial Styloid"``), with no spaces at either end; control characters (tabs,
newlines, ...) and other symbols are refused; each name once per file. (Commas are allowed: JSON
holds them, and the mocap CSV writer quotes such a header cell.) The names on a scan must be
among the template's. Positions are world coordinates of points on (or near) the surface; the
registration snaps template markers to the closest template surface point.
A file may instead hold ``{"format": "scape-markers/1", "markers": {...}}`` (what
:func:`write_markers` writes), with optional ``"units": "m"`` and free ``"comment"``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.io.files import write_json
from scape_core.validate import read_text

MARKERS_FORMAT = "scape-markers/1"


#: the longest marker name
MAX_NAME_LENGTH = 128
#: the rule, for messages
NAME_RULE = (f"1-{MAX_NAME_LENGTH} characters of printable text (any script, spaces and punctuation such as "
             f"'Left toe', 'Subject:LASI' or '*12'), no tabs, newlines or spaces at either end")


def marker_name_problem(name: Any) -> str | None:
    """Why ``name`` is not a valid marker name (None when it is): a non-empty string of at most
    :data:`MAX_NAME_LENGTH` printable characters (as users' files write names: ``Left toe``,
    ``Small of the Back``, Vicon's ``Subject:LASI`` and unlabelled ``*12``), no spaces at either
    end. Every file format the tool writes quotes or delimits such names so they read back."""
    if not isinstance(name, str):
        return f"expected a string, got {type(name).__name__}"
    if not name.strip():
        return "empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"{len(name)} characters, at most {MAX_NAME_LENGTH} allowed"
    if not name.isprintable():
        return "has control characters (tab, newline, ...)"
    if name != name.strip():
        return "starts or ends with a space"
    return None


def validate_markers(obj: Any, where: str = "markers") -> dict[str, np.ndarray]:
    """Check a name -> [x, y, z] mapping; returns name -> (3,) float64 (InputError otherwise)."""
    if isinstance(obj, dict) and "markers" in obj and isinstance(obj.get("markers"), dict):
        fmt = obj.get("format", MARKERS_FORMAT)
        if fmt != MARKERS_FORMAT:
            raise InputError(f"{where}: unknown format {_short(fmt)}, expected {MARKERS_FORMAT!r}")
        units = obj.get("units", "m")
        if units != "m":
            raise InputError(f"{where}: units must be 'm', got {_short(units)}")
        obj = obj["markers"]
    elif isinstance(obj, dict) and obj.get("format") == MARKERS_FORMAT:
        raise InputError(f"{where}: field markers: expected an object mapping names to [x, y, z], "
                         f"got {_short(obj.get('markers'))}")
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected a JSON object mapping names to [x, y, z]")
    if not obj:
        raise InputError(f"{where}: no markers")
    out: dict[str, np.ndarray] = {}
    for name, xyz in obj.items():
        why = marker_name_problem(name)
        if why is not None:
            raise InputError(f"{where}: bad marker name {_short(name)}: {why} (names are {NAME_RULE})")
        if (not isinstance(xyz, (list, tuple)) or len(xyz) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xyz)):
            raise InputError(f"{where}: marker {name!r} must be [x, y, z] numbers, got {_short(xyz)}")
        try:
            p = np.asarray(xyz, dtype=np.float64)
        except OverflowError:  # an integer beyond float range
            p = np.full(3, np.inf)
        if not np.isfinite(p).all():
            raise InputError(f"{where}: marker {name!r} has NaN or infinite coordinates")
        if np.abs(p).max() > 100.0:
            raise InputError(f"{where}: marker {name!r} at {xyz} is over 100 m from the origin (units are metres)")
        out[name] = p
    return out


def _short(v: Any) -> str:
    """A value for an error message, at most 60 characters."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def read_markers(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read and validate a marker JSON file: name -> (3,) float64.

    InputError naming the file for: a missing file, a folder, binary or non-UTF-8 data, invalid
    JSON, a top level that is not an object, a name given twice, a bad name, a position that is
    not three finite numbers."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: marker file not found")
    text = read_text(path, "marker JSON file")
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise InputError(f"{path}: not valid JSON (nested too deeply)") from None
    except _DuplicateKey as exc:
        raise InputError(f"{path}: marker (or field) {_short(exc.args[0])} given twice") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected a JSON object mapping names to [x, y, z] at the top level, "
                         f"got {type(obj).__name__}")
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
