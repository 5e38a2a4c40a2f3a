"""Structures of the model's edge Jacobian with respect to its part rotations (used by the
completion's Gauss-Newton stage): the pose regression applied to the template edges, and the
sparsity pattern of d edges / d rotations. Both depend on the model alone; :class:`ScapeModel`
keeps them as cached properties."""

from __future__ import annotations

from typing import Any

import numpy as np


def regression_edges(model: Any) -> np.ndarray:
    """(m, 2 slots, 6, 3): A_kfb v_hat_kj per triangle k, joint slot f, rows (edge j, twist
    direction b), the pose regression's derivative applied to the template edges."""
    A = model.regression.reshape(-1, 3, 3, model.regression.shape[-1])   # (m, 3, 3, 7)
    vh = model.solver.edges_hat
    return np.stack([np.einsum("kxyb,kjy->kjbx", A[..., 3 * f:3 * f + 3], vh).reshape(len(A), 6, 3)
                     for f in range(2)], axis=1)


def edge_jacobian_pattern(model: Any) -> dict:
    """The sparsity of d edges / dw for part rotations perturbed by w: triangle k's
    edges move with its own part (rigidly) and, through Q, with the child and parent parts of its
    two joints, at most 5 roles over U <= 5 distinct parts (ascending, padded with parts the
    triangle does not touch). "coef": three (m, U) weights, how the rigid share and each joint
    slot's Q share (+1 on the joint's child part, -1 on its parent) fall on those distinct parts
    (0 or +-1; parts that coincide add); "indices" / "indptr": the CSR layout of the
    (2m, 9 L) matrix, row (k, edge j), per distinct part p its 9 columns 9 p + 3 a + xyz."""
    sk = model.skeleton
    tj = np.asarray(model.triangle_joints)
    child, par = np.asarray(sk.joint_child)[tj], np.asarray(sk.joint_parent)[tj]       # (m, 2)
    roles = np.stack([np.asarray(model.face_parts), child[:, 0], par[:, 0], child[:, 1], par[:, 1]], axis=1)
    m, L = len(roles), model.n_parts
    srt = np.sort(roles, axis=1)
    first = np.ones_like(srt, bool)
    first[:, 1:] = srt[:, 1:] != srt[:, :-1]
    U = int(first.sum(axis=1).max())
    parts = np.full((m, U), -1, np.int64)
    rank = np.cumsum(first, axis=1) - 1
    parts[np.nonzero(first)[0], rank[first]] = srt[first]
    # pad with parts the triangle does not touch (explicit zeros keep one row length)
    for k in np.flatnonzero((parts < 0).any(axis=1)):
        spare = [q for q in range(L) if q not in parts[k]]
        parts[k, parts[k] < 0] = spare[: int((parts[k] < 0).sum())]
    order = np.argsort(parts, axis=1, kind="stable")
    parts = np.take_along_axis(parts, order, axis=1)
    slot = np.argmax(parts[:, None, :] == roles[:, :, None], axis=2)                  # (m, 5)
    onehot = (slot[:, :, None] == np.arange(U)).astype(np.float64)                      # (m, 5, U)
    coef = (onehot[:, 0], onehot[:, 1] - onehot[:, 2], onehot[:, 3] - onehot[:, 4])    # rigid, slot 0, slot 1
    cols = (parts[:, None, :, None] * 9 + np.arange(9)).repeat(2, axis=1)               # (m, 2, U, 9)
    return {"U": U, "coef": coef, "tj": tj,
            "indices": cols.reshape(-1).astype(np.int32),
            "indptr": (np.arange(2 * m + 1) * 9 * U).astype(np.int64), "shape": (2 * m, 9 * L)}
