"""Meshes and point clouds from the libraries users hold them in, as the method's arrays.

Every public entry point that takes a scan or a mesh (``register_scan``, ``complete``,
``template_from_mesh``, ``fit_pose``, ...) passes its argument through these two functions, so a
user can hand over what they have:

- numpy arrays (``V`` (n, 3), ``F`` (m, 3); points (k, 3) and optional normals (k, 3)),
- ``trimesh.Trimesh`` and ``trimesh.PointCloud`` (normals from ``metadata["normals"]``, as
  :meth:`Scan.to_trimesh <scape_core.io.scan.Scan.to_trimesh>` writes them),
- open3d's ``geometry.TriangleMesh`` / ``geometry.PointCloud`` and their tensor versions
  ``t.geometry.TriangleMesh`` / ``t.geometry.PointCloud``,
- a :class:`~scape_core.io.scan.Scan`, or a path to a mesh or scan file.

Nothing here imports open3d (it is recognised by its type's module), so using the adapters costs
nothing when open3d is not installed. Lengths are whatever the input holds (the method expects
metres).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from scape_core.errors import InputError


def _library(obj: Any) -> str:
    return type(obj).__module__.split(".")[0]


def _tensor_numpy(t: Any) -> np.ndarray:
    return np.asarray(t.numpy())


def mesh_arrays(mesh: Any, faces: Any = None, where: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """``(V, F)``: V float64 (n, 3), F int64 (m, 3) of a triangle mesh.

    ``mesh``: an (n, 3) vertex array (then ``faces`` (m, 3) is required), a ``(V, F)`` pair, a
    ``trimesh.Trimesh``, an open3d ``TriangleMesh`` (legacy or tensor) or a path to a mesh file
    (PLY, OBJ, OFF, STL; :func:`~scape_core.io.mesh.load_mesh`). InputError naming ``where``
    for anything else, wrong shapes, non-finite vertices or face ids out of range.
    """
    if isinstance(mesh, (str, os.PathLike)):
        from scape_core.io.mesh import load_mesh

        return load_mesh(mesh)
    lib = _library(mesh)
    if faces is None:
        if isinstance(mesh, tuple) and len(mesh) == 2:
            mesh, faces = mesh
        elif lib == "trimesh" and hasattr(mesh, "faces"):
            mesh, faces = mesh.vertices, mesh.faces
        elif lib == "open3d" and hasattr(mesh, "triangles"):
            mesh, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        elif lib == "open3d" and hasattr(mesh, "triangle") and hasattr(mesh, "vertex"):
            mesh, faces = _tensor_numpy(mesh.vertex.positions), _tensor_numpy(mesh.triangle.indices)
        elif isinstance(mesh, np.ndarray) or hasattr(mesh, "__array__"):
            raise InputError(f"{where}: vertices given without faces; pass (V, F) or a mesh object")
        else:
            raise InputError(f"{where}: a {type(mesh).__module__}.{type(mesh).__name__} is not a mesh; expected "
                             f"(V, F) arrays, a trimesh.Trimesh, an open3d TriangleMesh or a mesh file")
    V = np.asarray(mesh, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise InputError(f"{where}: vertices of shape {V.shape}, expected (n, 3) with n > 0")
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and F.dtype.kind not in "iu"):
        raise InputError(f"{where}: faces of shape {F.shape} and type {F.dtype}, expected (m, 3) integer triangles")
    F = F.astype(np.int64)
    if not np.isfinite(V).all():
        raise InputError(f"{where}: {int((~np.isfinite(V).all(1)).sum())} vertices are NaN or infinite")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise InputError(f"{where}: face vertex ids from {F.min()} to {F.max()}, expected ids in [0, {len(V)})")
    return V, F


def vertex_array(mesh: Any, where: str = "mesh") -> np.ndarray:
    """The (n, 3) float64 vertices of a mesh object (``trimesh.Trimesh``, open3d ``TriangleMesh``,
    a ``(V, F)`` pair, a mesh file) or of an (n, 3) array given as is: for inputs in a known
    topology, whose faces are the model's."""
    if isinstance(mesh, np.ndarray) or isinstance(mesh, list):
        return np.asarray(mesh, dtype=np.float64)
    return mesh_arrays(mesh, where=where)[0]


def point_arrays(points: Any, normals: Any = None, where: str = "points") -> tuple[np.ndarray, np.ndarray | None]:
    """``(P, N)``: points float64 (k, 3) and their normals (k, 3), or None when the source has none.

    ``points``: a (k, 3) array (normals from ``normals``), a ``(points, normals)`` pair, a
    :class:`~scape_core.io.scan.Scan`, a ``trimesh.PointCloud`` (normals from
    ``metadata["normals"]``) or ``trimesh.Trimesh`` (its vertices and vertex normals), an open3d
    ``PointCloud`` or ``TriangleMesh`` (legacy or tensor; normals when it has them) or a path to a
    scan or mesh file (:func:`~scape_core.io.scan_file.load_scan_file`). Normals given
    in ``normals`` take precedence over the object's. Shapes and values are checked by the
    caller (the registration's and completion's scan checks).
    """
    if isinstance(points, (str, os.PathLike)):
        from scape_core.io.scan_file import load_scan_file

        P, N = load_scan_file(points)
        return P, (N if normals is None else np.asarray(normals, dtype=np.float64))
    lib = _library(points)
    own = None
    if isinstance(points, tuple) and len(points) == 2:
        points, own = points
    elif lib == "open3d":
        if hasattr(points, "points"):                      # legacy PointCloud
            own = np.asarray(points.normals) if points.has_normals() else None
            points = np.asarray(points.points)
        elif hasattr(points, "triangles"):                 # legacy TriangleMesh
            own = np.asarray(points.vertex_normals) if points.has_vertex_normals() else None
            points = np.asarray(points.vertices)
        elif hasattr(points, "point"):                     # tensor PointCloud
            own = _tensor_numpy(points.point.normals) if "normals" in points.point else None
            points = _tensor_numpy(points.point.positions)
        elif hasattr(points, "vertex"):                    # tensor TriangleMesh
            own = _tensor_numpy(points.vertex.normals) if "normals" in points.vertex else None
            points = _tensor_numpy(points.vertex.positions)
        else:
            raise InputError(f"{where}: an open3d {type(points).__name__} has no points")
    elif lib == "trimesh" and hasattr(points, "faces"):
        own, points = np.asarray(points.vertex_normals), np.asarray(points.vertices)
    elif lib == "trimesh" and hasattr(points, "vertices"):
        own = points.metadata.get("normals") if isinstance(getattr(points, "metadata", None), dict) else None
        points = np.asarray(points.vertices)
    elif hasattr(points, "points") and hasattr(points, "normals") and not isinstance(points, np.ndarray):
        own, points = points.normals, points.points      # a Scan, or anything shaped like one
    elif not (isinstance(points, (np.ndarray, list)) or hasattr(points, "__array__")):
        raise InputError(f"{where}: a {type(points).__module__}.{type(points).__name__} is not a point set; "
                         f"expected a (k, 3) array, a Scan, a trimesh or open3d point cloud or mesh, or a file")
    if normals is None:
        normals = own
    P = np.asarray(points, dtype=np.float64)
    N = None if normals is None else np.asarray(normals, dtype=np.float64)
    return P, N
