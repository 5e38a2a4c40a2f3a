"""Scan files of any kind as points and normals: ``scape-scan/1`` scans, point clouds and meshes."""

from __future__ import annotations

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_normals
from scape_core.io.mesh import MESH_SUFFIXES, load_mesh, read_ply
from scape_core.io.scan import SCAN_FORMAT, Scan, sidecar_path


def load_scan_file(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and normals (or None) from any scan file.

    A ``scape-scan/1`` PLY (with its JSON sidecar) loads as a :class:`~scape_core.io.scan.Scan`;
    any other PLY/OBJ/OFF/STL point cloud or mesh gives its vertices, with ``nx ny nz``
    properties (PLY) or the mesh's vertex normals where present. A ``NAME.json`` beside the PLY
    that is not a scan sidecar (no ``"format": "scape-scan/1"``) is ignored.

    InputError naming the file for a missing, unreadable or malformed file (see
    :func:`~scape_core.io.mesh.read_ply`, :meth:`Scan.load <scape_core.io.scan.Scan.load>`,
    :func:`~scape_core.io.mesh.load_mesh`), no points, or NaN/inf/zero-length normals.
    """
    from pathlib import Path

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a scan file ({', '.join(MESH_SUFFIXES)})")
    is_ply = path.suffix.lower() == ".ply"
    if is_ply and _is_scan_sidecar(sidecar_path(path)):
        scan = Scan.load(path)
        P, Nrm = np.asarray(scan.points, float), np.asarray(scan.normals, float)
        where = f"{path} (scan)"
    elif is_ply:
        ply = read_ply(path)
        if ply.vertex is None:
            raise InputError(f"{path}: no vertex element, expected a point cloud or mesh")
        P, F = ply.points(), ply.faces
        a = ply.vertex
        Nrm = None
        if all(k in a for k in ("nx", "ny", "nz")):
            Nrm = np.column_stack([a["nx"], a["ny"], a["nz"]]).astype(np.float64).reshape(-1, 3)
        elif len(F):
            Nrm = _mesh_normals(P, F)
        where = str(path)
    else:
        P, F = load_mesh(path, require_faces=False)
        Nrm = _mesh_normals(P, F) if len(F) else None
        where = str(path)
    if len(P) == 0:
        raise InputError(f"{where}: no points")
    if Nrm is not None:
        bad = ~np.isfinite(Nrm).all(axis=1)
        if bad.any():
            raise InputError(f"{where}: normals (nx, ny, nz) of {int(bad.sum())} of {len(P)} points are NaN or "
                             f"infinite")
        zero = np.linalg.norm(Nrm, axis=1) < 1e-9
        if zero.any():
            raise InputError(f"{where}: normals (nx, ny, nz) of {int(zero.sum())} of {len(P)} points have zero "
                             f"length")
    return P, Nrm


def _mesh_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray | None:
    """The mesh's vertex normals, or None when some vertex has none (unreferenced vertices:
    the normals are estimated instead)."""
    with np.errstate(all="ignore"):
        Nrm = vertex_normals(V, F)
    if not np.isfinite(Nrm).all() or (np.linalg.norm(Nrm, axis=1) < 0.5).any():
        return None
    return Nrm


def _is_scan_sidecar(side) -> bool:
    """True when ``side`` names the ``scape-scan/1`` format in its first MiB (a scan's sidecar,
    possibly damaged: :meth:`Scan.load` then says what is wrong); False when it is missing, a
    folder or another file (e.g. a registration's diagnostics beside its mesh)."""
    try:
        with open(side, "rb") as fh:
            return SCAN_FORMAT.encode("ascii") in fh.read(1 << 20)
    except OSError:
        return False
