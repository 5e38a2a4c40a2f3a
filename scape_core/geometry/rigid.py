"""Rigid and similarity alignment of point sets (Kabsch/Procrustes, Umeyama, yaw-only) and trimmed rigid ICP."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from scape_core.geometry.rotations import rotation_from_covariance, rotation_from_twist


def yaw_procrustes(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit y ~ R x + t with R a rotation about the z axis only (the scanner's up axis)."""
    cx, cy = X.mean(0), Y.mean(0)
    A, B = X - cx, Y - cy
    num = np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])
    den = np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])
    R = rotation_from_twist(np.array([0.0, 0.0, np.arctan2(num, den)]))
    return R, cy - R @ cx


def rigid_icp(P: np.ndarray, tree: cKDTree, Q: np.ndarray, iters: int = 10,
               yaw_only: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Trimmed rigid ICP of model points P (k, 3) to the scan (tree over Q): (R, t, trimmed mean
    distance m). ``yaw_only``: rotations about z only (the body stands upright in the scanner frame)."""
    R, t = np.eye(3), np.zeros(3)
    fit = yaw_procrustes if yaw_only else procrustes
    for _ in range(iters):
        X = P @ R.T + t
        dist, j = tree.query(X, k=1)
        keep = dist <= np.percentile(dist, 80)
        dR, dt = fit(X[keep], Q[j[keep]])
        R, t = dR @ R, dR @ t + dt
    X = P @ R.T + t
    dist, _ = tree.query(X, k=1)
    return R, t, float(np.sort(dist)[: max(1, int(0.8 * len(dist)))].mean())


def similarity_transform(A: np.ndarray, B: np.ndarray, weights: np.ndarray | None = None,
                         allow_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: ``s, R, t`` minimising sum w ||s R a + t - b||^2 (A, B (k, 3))."""
    w = np.ones(len(A)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ma, mb = w @ A, w @ B
    A0, B0 = A - ma, B - mb
    S = (B0 * w[:, None]).T @ A0
    U, sig, Vt = np.linalg.svd(S)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    var_a = (w * (A0 ** 2).sum(1)).sum()
    s = float((sig * np.diag(D)).sum() / var_a) if (allow_scale and var_a > 0) else 1.0
    t = mb - s * R @ ma
    return s, R, t


def procrustes(X: np.ndarray, Y: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit of point sets: X, Y (..., p, 3) -> (R (..., 3, 3), t (..., 3)) minimising
    sum_j w_j ||R x_j + t - y_j||^2 (proper rotation, no scale). Units of t follow X and Y."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    w = np.ones(X.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), X.shape[:-1])
    ws = w.sum(axis=-1, keepdims=True)
    cx = np.einsum("...p,...pi->...i", w, X) / ws
    cy = np.einsum("...p,...pi->...i", w, Y) / ws
    H = np.einsum("...p,...pi,...pj->...ij", w, Y - cy[..., None, :], X - cx[..., None, :])
    R = rotation_from_covariance(H)
    t = cy - np.einsum("...ij,...j->...i", R, cx)
    return R, t
