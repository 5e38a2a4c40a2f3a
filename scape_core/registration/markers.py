"""Markers for registration: template surface points (triangle, barycentric) paired with scan positions
(named markers are bound to a template by :func:`scape_core.registration.bind_markers`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class MarkerPairs:
    """Markers as template surface points paired with scan positions.

    faces (k,) int template triangle; bary (k, 3) barycentric coordinates in it;
    targets (k, 3) scan positions (m); weights (k,) confidence in (0, 1]; names (k,) str.
    """

    faces: np.ndarray
    bary: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return int(len(self.faces))

    def positions(self, V: np.ndarray, F: np.ndarray) -> np.ndarray:
        """(k, 3) marker positions on a mesh with the template's topology."""
        return np.einsum("ka,kad->kd", self.bary, V[F[self.faces]])

    def matrix(self, F: np.ndarray, n: int) -> sp.csr_matrix:
        """(k, n) sparse matrix B with B @ V = positions(V)."""
        k = len(self)
        rows = np.repeat(np.arange(k), 3)
        return sp.csr_matrix((self.bary.ravel(), (rows, F[self.faces].ravel())), shape=(k, n))

    @staticmethod
    def concat(*items: "MarkerPairs") -> "MarkerPairs":
        items = [m for m in items if m is not None and len(m)]
        if not items:
            return MarkerPairs(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), ())
        return MarkerPairs(np.concatenate([m.faces for m in items]), np.concatenate([m.bary for m in items]),
                           np.concatenate([m.targets for m in items]), np.concatenate([m.weights for m in items]),
                           tuple(n for m in items for n in m.names))

    @staticmethod
    def from_vertices(F: np.ndarray, vertex_ids: np.ndarray, targets: np.ndarray,
                      weights: np.ndarray | None = None, names: tuple[str, ...] | None = None) -> "MarkerPairs":
        """Markers on template vertices (e.g. Correlated Correspondence output)."""
        vertex_ids = np.asarray(vertex_ids, dtype=np.int64)
        # a face containing each vertex, with the barycentric weight on that corner
        n = int(F.max()) + 1
        face_of = np.full(n, -1, np.int64)
        corner_of = np.zeros(n, np.int64)
        for a in (2, 1, 0):
            face_of[F[:, a]] = np.arange(len(F))
            corner_of[F[:, a]] = a
        faces = face_of[vertex_ids]
        bary = np.zeros((len(vertex_ids), 3))
        bary[np.arange(len(vertex_ids)), corner_of[vertex_ids]] = 1.0
        w = np.ones(len(vertex_ids)) if weights is None else np.asarray(weights, float)
        nm = names if names is not None else tuple(f"cc_{int(v)}" for v in vertex_ids)
        return MarkerPairs(faces, bary, np.asarray(targets, float).reshape(-1, 3), w, tuple(nm))
