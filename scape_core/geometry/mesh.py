"""Triangle-mesh routines over arrays: edges, areas, normals, adjacency, checks, cotangent weights, graph geodesics."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import (
    dijkstra,
)

from scape_core.errors import InputError

#: Triangles with area below this fraction of the mean squared edge length are degenerate.
DEGENERATE_REL_AREA = 1e-10


def template_edges(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Edge vectors v_kj = x_kj - x_k1, j = 2, 3 of every triangle: V (n, 3), F (m, 3) -> (m, 2, 3)."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    return np.stack([V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]], axis=1)


def triangle_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) triangle areas (units of V squared)."""
    e = template_edges(V, F)
    return 0.5 * np.linalg.norm(np.cross(e[:, 0], e[:, 1]), axis=1)


def mean_edge_length(V: np.ndarray, F: np.ndarray) -> float:
    """Mean length of the triangles' three edges (units of V): the mesh resolution."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    d = V[F[:, [1, 2, 0]]] - V[F]
    return float(np.linalg.norm(d, axis=2).mean())


def check_triangles(V: np.ndarray, F: np.ndarray, where: str = "mesh") -> None:
    """Raise InputError naming ``where`` if any triangle is degenerate (zero area or repeated
    vertex) or an index is out of range."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise InputError(f"{where}: expected triangles F (m, 3), got shape {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"{where}: face indices out of range [0, {len(V)})")
    rep = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    h = mean_edge_length(V, F)
    area = triangle_areas(V, F)
    bad = rep | ~(area > DEGENERATE_REL_AREA * h * h)
    if bad.any():
        ids = np.flatnonzero(bad)
        raise InputError(
            f"{where}: {len(ids)} degenerate triangle(s) (zero area or repeated vertex), "
            f"first: {', '.join(str(i) for i in ids[:5])}"
        )


def unique_edges(F: np.ndarray) -> np.ndarray:
    """(e, 2) int64 sorted vertex pairs of the mesh's edges, each once."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64), axis=1)
    return np.unique(E, axis=0)


#: a mesh lists the template's vertices in the template's order when the template's edges, measured
#: on it, are at most this many times their length in the template (median) and (95th percentile),
#: the meshes' sizes divided out (:func:`edge_ratio_spread`): registrations stretch skin edges by
#: 0.75-1.45 (5th/95th percentiles, real data); a permuted vertex order turns edges into chords
#: across the body, tens of edge lengths long
SHARED_ORDER_MEDIAN, SHARED_ORDER_P95 = 2.0, 5.0


def edge_ratio_spread(X: np.ndarray, F: np.ndarray, V: np.ndarray, FV: np.ndarray) -> tuple[float, float]:
    """(median, 95th percentile) over ``X``'s edges (faces F) of each edge's length measured between
    the same vertex ids of ``V``, over its length in X, in units of the meshes' relative size (V's
    median edge length, faces FV, over X's). About 1 when V lists the same surface points as X in
    the same order, whatever V's triangulation, pose or scale (a pose or a registration stretches
    edges by tens of percent); chords across the body, far above 1, when it does not. Each edge is
    compared with itself, so a mesh whose edges vary in length (short on the face, long on the
    legs) measures about 1 too."""
    own = np.linalg.norm(np.diff(V[unique_edges(FV)], axis=1)[:, 0], axis=1)
    E = unique_edges(F)
    ref = np.linalg.norm(np.diff(X[E], axis=1)[:, 0], axis=1)
    scale = float(np.median(own) / np.median(ref)) if len(own) and len(ref) and np.median(ref) > 0 else 0.0
    if not scale > 0:
        return float("inf"), float("inf")
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(np.diff(V[E], axis=1)[:, 0], axis=1) / (scale * ref)
    r = np.where(np.isfinite(r), r, np.inf)
    return float(np.median(r)), float(np.percentile(r, 95))


def triangle_stretch(V: np.ndarray, V0: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 2) principal stretches s1 >= s2 >= 0 of every triangle from rest V0 (n, 3) to V (n, 3).

    The singular values of the in-plane deformation gradient J (3 x 2) that maps the rest
    triangle's edges onto the deformed ones: 1, 1 for a rigid motion, c, c for a uniform scale by
    c, (2, 1) for a stretch to twice the length along one direction. Unitless. Computed in closed
    form from the eigenvalues of J^T J (no per-triangle SVD)."""
    e = template_edges(V, F)                                     # (m, 2, 3) deformed
    e0 = template_edges(V0, F)                                   # (m, 2, 3) rest
    # the rest edges in an orthonormal frame (u, w) of their plane, u along the first edge:
    # R = [[a, b], [0, c]] (columns: edges), so J = [e_1, e_2] R^-1 in closed form
    a = np.sqrt(np.einsum("md,md->m", e0[:, 0], e0[:, 0]))
    b = np.einsum("md,md->m", e0[:, 1], e0[:, 0]) / a
    n = np.cross(e0[:, 0], e0[:, 1])
    c = np.sqrt(np.einsum("md,md->m", n, n)) / a                # |e0_1 x e0_2| / a: the height
    j0 = e[:, 0] / a[:, None]                                    # J's columns (m, 3)
    j1 = (e[:, 1] - b[:, None] * j0) / c[:, None]
    g00 = np.einsum("md,md->m", j0, j0)                          # G = J^T J
    g01 = np.einsum("md,md->m", j0, j1)
    g11 = np.einsum("md,md->m", j1, j1)
    mid, rad = 0.5 * (g00 + g11), np.sqrt(0.25 * (g00 - g11) ** 2 + g01 * g01)
    return np.sqrt(np.maximum(np.column_stack([mid + rad, mid - rad]), 0.0))


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fa = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    a = np.zeros(len(V))
    for c in range(3):
        np.add.at(a, F[:, c], fa / 3)
    return a


def triangle_frames(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 3, 3) orthonormal frame per triangle, its columns the first edge's direction, the
    in-plane normal to it and the face normal (right-handed). Degenerate triangles give the
    identity (their offsets then do not turn)."""
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    nrm = np.cross(e1, e2)
    ln = np.linalg.norm(nrm, axis=1)
    l1 = np.linalg.norm(e1, axis=1)
    ok = (ln > 1e-18) & (l1 > 1e-12)
    a = np.where(ok[:, None], e1 / np.where(ok, l1, 1.0)[:, None], [1.0, 0.0, 0.0])
    nz = np.where(ok[:, None], nrm / np.where(ok, ln, 1.0)[:, None], [0.0, 0.0, 1.0])
    b = np.cross(nz, a)
    return np.stack([a, b, nz], axis=2)


def check_template(V: np.ndarray, F: np.ndarray, where: str = "template") -> None:
    """Raise InputError unless (V, F) is a finite, edge-manifold triangle mesh without unused vertices."""
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 4:
        raise InputError(f"{where}: expected (n>=4, 3) vertices, got shape {V.shape}")
    if not np.isfinite(V).all():
        raise InputError(f"{where}: {int((~np.isfinite(V).all(1)).sum())} vertices are NaN or infinite")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        raise InputError(f"{where}: expected a triangle mesh, got faces of shape {F.shape}")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise InputError(f"{where}: face indices out of range [0, {V.shape[0]})")
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e[:, 0] * np.int64(V.shape[0]) + e[:, 1], return_counts=True)   # 1-D edge keys
    if (counts > 2).any():
        raise InputError(f"{where}: not manifold ({int((counts > 2).sum())} edges shared by more than 2 triangles)")
    used = np.zeros(V.shape[0], bool)
    used[F.ravel()] = True
    if not used.all():
        raise InputError(f"{where}: not a clean mesh ({int((~used).sum())} vertices belong to no triangle)")
    if (np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1) <= 0).any():
        raise InputError(f"{where}: has zero-area triangles")


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    idx = np.asarray(F).ravel()               # each face's normal onto its 3 corners (bincount: no ufunc.at)
    N = np.column_stack([np.bincount(idx, weights=np.repeat(fn[:, d], 3), minlength=len(V)) for d in range(3)])
    nrm = np.linalg.norm(N, axis=1, keepdims=True)
    return N / np.maximum(nrm, 1e-20)


def cotangent_edges(V: np.ndarray, F: np.ndarray, floor: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) and their cotangent weights (E,), clamped below at ``floor``*mean."""
    n = V.shape[0]
    I, J, W = [], [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        u = V[F[:, b]] - V[F[:, a]]
        v = V[F[:, c]] - V[F[:, a]]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-20)
        I.append(F[:, b]); J.append(F[:, c]); W.append(0.5 * cot)  # angle at a weights edge (b, c)
    I = np.concatenate(I); J = np.concatenate(J); W = np.concatenate(W)
    lo, hi = np.minimum(I, J), np.maximum(I, J)
    M = sp.coo_matrix((W, (lo, hi)), shape=(n, n)).tocsr()
    M.sum_duplicates()
    M = M.tocoo()
    edges = np.column_stack([M.row, M.col]).astype(np.int64)
    w = np.asarray(M.data, dtype=np.float64)
    w = np.maximum(w, floor * max(np.abs(w).mean(), 1e-12))
    return edges, w


def mesh_graph(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """(n, n) symmetric sparse matrix of edge lengths (for Dijkstra geodesics)."""
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    n = V.shape[0]
    key = np.unique(e[:, 0] * np.int64(n) + e[:, 1])          # 1-D keys: the rows of unique(axis=0), same order
    e = np.column_stack([key // n, key % n])
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    n = V.shape[0]
    G = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return G.tocsr()


def geodesic_from(V: np.ndarray, F: np.ndarray, sources: np.ndarray, limit: float = np.inf) -> np.ndarray:
    """(k, n) approximate geodesic distances (shortest edge paths) from vertex ``sources`` (k,)."""

    return dijkstra(mesh_graph(V, F), directed=False, indices=np.asarray(sources), limit=limit)


def face_adjacency(F: np.ndarray) -> np.ndarray:
    """(a, 2) pairs of triangles sharing an edge (each pair once, f0 < f1). Non-manifold edges
    (more than two triangles) link consecutive triangles around the edge."""
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    fid = np.repeat(np.arange(m), 3)
    key = e[:, 0] * (int(F.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    same = key[1:] == key[:-1]
    pairs = np.stack([fid[:-1][same], fid[1:][same]], axis=1)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0)


def vertex_face_counts(F: np.ndarray, labels: np.ndarray, n_vertices: int, n_labels: int) -> sp.csr_matrix:
    """Sparse (n, L): how many triangles of each label touch each vertex."""
    F = np.asarray(F, dtype=np.int64)
    return sp.csr_matrix(
        (np.ones(F.size), (F.ravel(), np.repeat(labels, 3))), shape=(n_vertices, n_labels)
    )


def vertex_labels(F: np.ndarray, labels: np.ndarray, n_vertices: int, n_labels: int | None = None) -> np.ndarray:
    """(n,) label of each vertex: the most common label of its incident triangles."""
    L = int(labels.max()) + 1 if n_labels is None else n_labels
    return np.asarray(vertex_face_counts(F, labels, n_vertices, L).argmax(axis=1)).ravel()
