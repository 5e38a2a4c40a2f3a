"""Folders of registered meshes: meshes in correspondence with a template (the same body points in
the same order), read for learning; each may be triangulated its own way."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import SHARED_ORDER_MEDIAN, SHARED_ORDER_P95, check_triangles, edge_ratio_spread
from scape_core.io.mesh import MESH_SUFFIXES, load_mesh

log = logging.getLogger(__name__)


def load_registered_meshes(
    mesh_dir: str | os.PathLike, template: str | os.PathLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Read a folder of meshes in correspondence (PLY/OBJ/OFF/STL, sorted by name).

    Returns (X (n, 3) m template, F (m, 3), Ys (N, n, 3) m every instance, names (N,) file names).
    The template is the first mesh, or ``template`` (a file inside or outside the folder; it is
    added to the instances when outside). A mesh triangulated differently from the template, with
    the template's vertex order (checked, :func:`same_topology`), is used with the template's faces
    (logged once). Raises InputError naming the file when a mesh's vertex count or vertex order
    differs from the template's, or the folder holds no meshes.
    """

    mesh_dir = Path(mesh_dir)
    if not mesh_dir.is_dir():
        raise InputError(f"{mesh_dir}: not a folder of meshes")
    files = sorted(p for p in mesh_dir.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"{mesh_dir}: no meshes ({', '.join(MESH_SUFFIXES)}) in the folder")
    if template is not None:
        tpath = Path(template)
        inside = [f for f in files if f.resolve() == tpath.resolve()]
        files = [tpath] + [f for f in files if f.resolve() != tpath.resolve()] if not inside else \
            inside + [f for f in files if f.resolve() != tpath.resolve()]
    X, F = load_mesh(files[0])
    check_triangles(X, F, str(files[0]))
    Ys = [X]
    retriangulated = []
    for f in files[1:]:
        V, Fi = load_mesh(f)
        if V.shape != X.shape:
            raise InputError(f"{f}: {len(V)} vertices, the template {files[0].name} has {len(X)} "
                             "(meshes must be in correspondence: the same vertices in the same order)")
        if not same_topology(X, F, V, Fi, str(f), files[0].name):
            retriangulated.append(f.name)
        Ys.append(V)
    if retriangulated:
        log.info("%s: %d of %d meshes are triangulated differently from the template %s (their vertex order "
                 "is the template's); the template's faces are used for all", mesh_dir, len(retriangulated),
                 len(files) - 1, files[0].name)
    return X, F, np.stack(Ys), [f.name for f in files]


def same_topology(X: np.ndarray, F: np.ndarray, V: np.ndarray, FV: np.ndarray, where: str = "mesh",
                  template: str = "the template") -> bool:
    """Whether a mesh (V (n, 3), FV) in correspondence with the template (X (n, 3), F) also has its
    faces: True when FV equals F; False when it is triangulated differently but lists the template's
    vertices in the template's order (registered data sets often re-triangulate each mesh: the
    template's faces then serve for it); InputError naming ``where`` when the vertex order is not
    the template's (the template's edges, measured on V, are chords across the body:
    :func:`~scape_core.geometry.mesh.edge_ratio_spread`)."""
    if FV.shape == F.shape and np.array_equal(FV, F):
        return True
    med, p95 = edge_ratio_spread(X, F, V, FV)
    if not (med <= SHARED_ORDER_MEDIAN and p95 <= SHARED_ORDER_P95):
        raise InputError(f"{where}: its faces differ from {template}'s and so does its vertex order: the template's "
                         f"edges measured on it are {med:.1f} (median) and {p95:.1f} (95th percentile) times their "
                         f"length in the template (sizes divided out), expected at most {SHARED_ORDER_MEDIAN:g} and "
                         f"{SHARED_ORDER_P95:g} (meshes must be in correspondence: vertex i is the same body point in "
                         f"every mesh)")
    return False
