"""The marker map a model carries for completion (marker name -> template vertex id) and the marker checks."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from scape_core.errors import InputError


#: the largest vertex id a marker map read without its template may hold
MAX_VERTEX_ID = 2**31 - 1


def marker_map_from_model(model: Any) -> dict[str, int]:
    """The model's stored marker map (name -> template vertex id), ``{}`` if none."""
    return {str(k): int(v) for k, v in (model.marker_map or {}).items()}


def with_marker_map(model: Any, marker_map: Mapping[str, int]) -> Any:
    """A copy of ``model`` storing ``marker_map`` (name -> template vertex id), validated."""
    return replace(model, marker_map=validate_marker_map(marker_map, model.n_vertices))


def validate_marker_map(marker_map: Any, n_vertices: int | None, where: str = "marker map") -> dict[str, int]:
    """Check name -> vertex id (ints in [0, n); in [0, 2**31) when ``n_vertices`` is None, the
    template not known yet); InputError naming ``where``."""
    if not isinstance(marker_map, Mapping) or not marker_map:
        raise InputError(f"{where}: expected a non-empty JSON object mapping marker names to template vertex ids")
    n = int(n_vertices) if n_vertices is not None else MAX_VERTEX_ID + 1
    rng = f"in [0, {n})"
    out = {}
    for k, v in marker_map.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (0 <= int(v) < n):
            raise InputError(f"{where}: marker {_short(k)} -> {_short(v)} is not a vertex id {rng}")
        out[str(k)] = int(v)
    return out


def read_marker_map(path: str | os.PathLike, n_vertices: int | None = None) -> dict[str, int]:
    """Read a marker map file: a JSON object name -> template vertex id (what ``scape marker-map``
    writes), or the same object under a ``"markers"`` key. With ``n_vertices`` (the model's
    template vertex count) every id must be in [0, n_vertices).

    InputError naming the file for: a missing file, a folder, binary or non-UTF-8 data, invalid
    JSON, a top level that is not an object, an empty map, a bad name (see
    :func:`scape_core.io.markers.marker_name_problem`), an id that is not an integer in range."""
    from scape_core.io.files import read_json
    from scape_core.io.markers import NAME_RULE, marker_name_problem

    path = Path(path)
    obj = read_json(path, expect=dict)
    if isinstance(obj.get("markers"), dict):
        obj = obj["markers"]
    for k in obj:
        why = marker_name_problem(k)
        if why is not None:
            raise InputError(f"{path}: bad marker name {_short(k)}: {why} (names are {NAME_RULE})")
    return validate_marker_map(obj, n_vertices, where=str(path))


def _short(v: Any) -> str:
    """A value for an error message, at most 60 characters."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def check_marker_names(names, marker_map: Mapping[str, int] | None) -> None:
    """InputError unless there is a marker map and every name in ``names`` is in it."""
    if not marker_map:
        raise InputError("markers given but no marker map (name -> template vertex): store one in the model "
                         "(scape learn-shape --marker-map) or pass --marker-map")
    unknown = [k for k in names if k not in marker_map]
    if unknown:
        raise InputError(f"unknown marker name(s) {', '.join(sorted(unknown)[:8])}: not in the marker map "
                         f"({len(marker_map)} names, e.g. {', '.join(sorted(marker_map)[:5])})")


def marker_arrays(markers: Mapping[str, Any] | None, marker_map: Mapping[str, int], n: int
                   ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    if not markers:
        return np.zeros(0, np.int64), np.zeros((0, 3)), []
    check_marker_names(markers, marker_map)
    names = list(markers)
    Z = np.asarray([np.asarray(markers[k], np.float64).reshape(3) for k in names])
    bad = [names[i] for i in np.flatnonzero(~np.isfinite(Z).all(axis=1))]
    if bad:
        raise InputError(f"marker(s) {', '.join(bad[:8])} have NaN or infinite coordinates")
    ids = np.array([marker_map[k] for k in names], np.int64)
    if ids.max() >= n:
        raise InputError(f"marker map refers to vertex {ids.max()}, the template has {n}")
    return ids, Z, names
