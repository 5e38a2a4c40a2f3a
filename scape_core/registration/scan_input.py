"""Scan input for registration: validation, outlier removal, normals, and the prepared scan (k-d tree) reused across passes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_normals
from scape_core.geometry.pointcloud import (
    estimate_normals,
    remove_outliers,
    voxel_downsample,
)
from scape_core.io.mesh import MESH_SUFFIXES, load_mesh, read_ply
from scape_core.io.scan import SCAN_FORMAT, Scan, sidecar_path
from scape_core.registration.config import RegistrationConfig

MIN_SCAN_POINTS = 100


@dataclass(frozen=True)
class PreparedScan:
    """A scan ready for :func:`register` (see :func:`prepare_scan`): points (p, 3) m after the
    outlier test and voxel averaging, normals (p, 3) unit (estimated when not given:
    ``normals_given`` False, then oriented against the fit), the closest-point tree, the median
    point spacing (m) and how many points the outlier test dropped."""

    points: np.ndarray
    normals: np.ndarray
    normals_given: bool
    tree: cKDTree
    spacing: float
    n_removed: int


def prepare_scan(points: np.ndarray, normals: np.ndarray | None,
                 config: "RegistrationConfig | None" = None) -> PreparedScan:
    """Validate a scan and apply ``config.scan`` (``remove_outliers``, ``voxel``) once, build its
    search tree: what every :func:`register` pass over the scan needs."""
    cfg = config if config is not None else RegistrationConfig()
    P, N = validate_scan(points, normals)
    n_in = len(P)
    if cfg.scan.remove_outliers:
        keep = remove_outliers(P)
        P = P[keep]
        N = N[keep] if N is not None else None
    n_removed = int(n_in - len(P))
    if cfg.scan.voxel > 0:

        P, N = voxel_downsample(P, N, cfg.scan.voxel)
    normals_given = N is not None
    if N is None:
        N = estimate_normals(P)
    # sliding-midpoint tree without compact nodes: the same (exact) neighbours, ~4x faster to build
    # and ~35 % faster per closest-point query than the default balanced tree on a scan
    tree = cKDTree(P, balanced_tree=False, compact_nodes=False)
    dnn, _ = tree.query(P[:: max(1, len(P) // 5000)], k=2, workers=-1)
    return PreparedScan(P, N, normals_given, tree, float(np.median(dnn[:, 1])), n_removed)


def validate_scan(points: np.ndarray, normals: np.ndarray | None, where: str = "scan",
                  min_points: int = MIN_SCAN_POINTS) -> tuple[np.ndarray, np.ndarray | None]:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{where}: expected (p, 3) points, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise InputError(f"{where}: {int((~np.isfinite(P).all(1)).sum())} points are NaN or infinite")
    if P.shape[0] < min_points:
        raise InputError(f"{where}: only {P.shape[0]} points, need at least {min_points}")
    N = None
    if normals is not None:
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != P.shape:
            raise InputError(f"{where}: normals shape {N.shape} does not match points {P.shape}")
        if not np.isfinite(N).all():
            raise InputError(f"{where}: {int((~np.isfinite(N).all(1)).sum())} normals are NaN or infinite")
        nrm = np.linalg.norm(N, axis=1, keepdims=True)
        if (nrm < 1e-9).any():
            raise InputError(f"{where}: {int((nrm < 1e-9).sum())} zero-length normals")
        N = N / nrm
    return P, N


def scan_arrays(scan: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals or None) from a ``scape_core.io.scan.Scan``, a (points, normals) pair or an array."""
    if hasattr(scan, "points") and hasattr(scan, "normals"):
        return np.asarray(scan.points, float), np.asarray(scan.normals, float)
    if isinstance(scan, tuple) and len(scan) == 2:
        return np.asarray(scan[0], float), (None if scan[1] is None else np.asarray(scan[1], float))
    return np.asarray(scan, float), None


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
        P, Nrm = scan_arrays(scan)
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
