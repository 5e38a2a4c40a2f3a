"""Geodesic distances on the template from marker vertices, and the moving-least-squares rigid start of the registration that uses them."""

from __future__ import annotations

import numpy as np

from scape_core.registration.markers import MarkerPairs
from scape_core.registration.prepared import PreparedTemplate, prepared_template


def template_geodesics(V: np.ndarray, F: np.ndarray, sources: np.ndarray,
                       template: PreparedTemplate | None = None) -> np.ndarray:
    """(k, n) :func:`geodesic_from` rows of the template ``(V, F)`` for vertex ``sources`` (k,):
    from ``template`` (a :class:`PreparedTemplate` of ``(V, F)``, which computes each row once
    and keeps it) when given, else computed for this call."""
    return prepared_template(V, F, template).geodesics(sources)


def mls_rigid_deform(X0: np.ndarray, F: np.ndarray, markers: MarkerPairs, power: float = 3.0,
                     scale: float = 1.0, h: float = 0.02, template: PreparedTemplate | None = None) -> np.ndarray:
    """Moving-least-squares rigid deformation (Schaefer et al. 2006) of the template ``(X0, F)``
    by the markers, with *geodesic* weights: each vertex gets the rotation + translation that
    best maps the template markers near it (along the surface) onto their scan positions.
    Articulation is captured when there are markers on every limb segment. ``template``: a
    :class:`PreparedTemplate` of ``(X0, F)`` whose geodesic rows are used (and kept). Returns (n, 3)."""
    src_pts = markers.positions(X0, F)                          # (k, 3)
    corner = F[markers.faces, np.argmax(markers.bary, axis=1)]   # nearest vertex of each marker
    G = template_geodesics(X0, F, corner, template)             # (k, n)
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
