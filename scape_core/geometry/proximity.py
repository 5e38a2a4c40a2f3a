"""Closest points on a triangle mesh's surface (trimesh's r-tree)."""

from __future__ import annotations

import numpy as np

from scape_core.geometry.mesh import mesh_key

_SURFACE_CACHE: dict = {}


def _surface_mesh(V: np.ndarray, F: np.ndarray):
    """A trimesh of ``(V, F)`` memoised on their bytes (the last four): its triangles' r-tree,
    built on the first closest-point query (0.2 s at 25k triangles), is kept with it, so the
    template's and its proxy's are built once for all the scans registered to them."""
    import trimesh

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = mesh_key(V, F)
    mesh = _SURFACE_CACHE.get(key)
    if mesh is None:
        mesh = trimesh.Trimesh(V.copy(), F.copy(), process=False)
        if len(_SURFACE_CACHE) >= 4:
            _SURFACE_CACHE.pop(next(iter(_SURFACE_CACHE)))
        _SURFACE_CACHE[key] = mesh
    return mesh


def closest_surface_points(V: np.ndarray, F: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on the mesh surface for each query point.

    Returns ``face`` (k,) int, ``bary`` (k, 3) barycentric coordinates, ``dist`` (k,) metres.
    """
    import trimesh

    mesh = _surface_mesh(V, F)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, P)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return np.asarray(tri, dtype=np.int64), bary, np.asarray(dist)
