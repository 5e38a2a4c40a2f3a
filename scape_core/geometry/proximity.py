"""Closest points on a triangle mesh's surface (trimesh's r-tree)."""

from __future__ import annotations

import numpy as np


class SurfaceIndex:
    """Closest-point queries on one triangle mesh ``(V, F)``: V (n, 3) metres, F (m, 3) int.

    Holds a trimesh of copies of the arrays; its triangles' r-tree is built on the first
    :meth:`closest` query (0.2 s at 25k triangles) and kept, so a caller that queries one mesh
    many times (a template and every scan registered to it) builds it once.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray):
        import trimesh

        V = np.ascontiguousarray(V, dtype=np.float64)
        F = np.ascontiguousarray(F, dtype=np.int64)
        self.mesh = trimesh.Trimesh(V.copy(), F.copy(), process=False)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest point on the surface for each query point of ``points`` (k, 3).

        Returns ``face`` (k,) int, ``bary`` (k, 3) barycentric coordinates, ``dist`` (k,) metres.
        """
        import trimesh

        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        closest, dist, tri = trimesh.proximity.closest_point(self.mesh, P)
        bary = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], closest)
        bary = np.clip(bary, 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
        return np.asarray(tri, dtype=np.int64), bary, np.asarray(dist)


def closest_surface_points(V: np.ndarray, F: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-off closest points on the mesh ``(V, F)`` (a fresh :class:`SurfaceIndex`; build one
    and keep it to query a mesh repeatedly).

    Returns ``face`` (k,) int, ``bary`` (k, 3) barycentric coordinates, ``dist`` (k,) metres.
    """
    return SurfaceIndex(V, F).closest(points)
