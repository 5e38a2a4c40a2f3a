"""Geodesic distances on the template from marker vertices, and the moving-least-squares rigid start of the registration that uses them."""

from __future__ import annotations

import numpy as np

from scape_core.geometry.mesh import geodesic_from, mesh_key
from scape_core.registration.markers import MarkerPairs

_GEODESIC_ROWS: dict = {}


def template_geodesics(V: np.ndarray, F: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """(k, n) :func:`geodesic_from` rows for vertex ``sources`` (k,), memoised per template (the
    last two, keyed on their bytes): the CC nodes and the markers of one template are the same
    for every scan, so each row is computed once (identical values, read-only cache)."""
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = mesh_key(V, F)
    rows = _GEODESIC_ROWS.get(key)
    if rows is None:
        if len(_GEODESIC_ROWS) >= 2:
            _GEODESIC_ROWS.pop(next(iter(_GEODESIC_ROWS)))
        rows = _GEODESIC_ROWS[key] = {}
    sources = np.asarray(sources, dtype=np.int64).reshape(-1)
    missing = [int(v) for v in dict.fromkeys(sources.tolist()) if int(v) not in rows]
    if missing:
        G = geodesic_from(V, F, np.array(missing))
        G.setflags(write=False)
        for v, row in zip(missing, G):
            rows[v] = row
    return np.stack([rows[int(v)] for v in sources]) if len(sources) else np.zeros((0, len(V)))


def mls_rigid_deform(X0: np.ndarray, F: np.ndarray, markers: MarkerPairs, power: float = 3.0,
                     scale: float = 1.0, h: float = 0.02) -> np.ndarray:
    """Moving-least-squares rigid deformation (Schaefer et al. 2006) of the template by the markers,
    with *geodesic* weights: each vertex gets the rotation + translation that best maps the
    template markers near it (along the surface) onto their scan positions. Articulation is
    captured when there are markers on every limb segment. Returns (n, 3)."""
    n = X0.shape[0]
    src_pts = markers.positions(X0, F)                          # (k, 3)
    corner = F[markers.faces, np.argmax(markers.bary, axis=1)]   # nearest vertex of each marker
    G = template_geodesics(X0, F, corner)                       # (k, n), memoised per template
    G = np.where(np.isfinite(G), G, G[np.isfinite(G)].max() * 10 if np.isfinite(G).any() else 1.0)
    W = markers.weights[:, None] / (G + h) ** power             # (k, n)
    W = W / W.sum(0, keepdims=True)
    p_star = W.T @ src_pts                                      # (n, 3)
    q_star = W.T @ markers.targets
    # weighted covariance per vertex: sum_k w_k (q_k - q*) (p_k - p*)^T
    Sq = np.einsum("kn,kd,ke->nde", W, markers.targets, src_pts) - np.einsum("nd,ne->nde", q_star, p_star)
    U, _, Vt = np.linalg.svd(Sq)
    det = np.linalg.det(U @ Vt)
    U[:, :, 2] *= np.where(det < 0, -1.0, 1.0)[:, None]
    R = U @ Vt                                                  # (n, 3, 3)
    return np.einsum("nde,ne->nd", R, scale * (X0 - p_star)) + q_star
