"""Markers for registration: template surface points (triangle, barycentric) paired with scan positions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from scape_core.errors import InputError
from scape_core.geometry.proximity import closest_surface_points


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


def bind_markers(V: np.ndarray, F: np.ndarray, template_markers: dict[str, Any], scan_markers: dict[str, Any],
                 where: str = "scan markers") -> MarkerPairs:
    """Pair named template markers (positions on/near the template) with the scan's markers of the same name.

    Every scan marker must name a template marker (InputError otherwise); template markers
    the scan lacks are ignored. Template positions are snapped to the closest surface point.
    """
    unknown = sorted(set(scan_markers) - set(template_markers))
    if unknown:
        raise InputError(f"{where}: marker(s) {', '.join(unknown)} not among the template markers "
                         f"({', '.join(sorted(template_markers))})")
    names = tuple(n for n in template_markers if n in scan_markers)
    if not names:
        return MarkerPairs.concat()
    tp = np.array([np.asarray(template_markers[n], float) for n in names])
    sp_ = np.array([np.asarray(scan_markers[n], float) for n in names])
    if not (np.isfinite(tp).all() and np.isfinite(sp_).all()):
        raise InputError(f"{where}: NaN or infinite marker coordinates")
    face, bary, _ = closest_surface_points(V, F, tp)
    return MarkerPairs(face, bary, sp_, np.ones(len(names)), names)
