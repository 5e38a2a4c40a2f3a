"""The alternation of the completion fit: the model's arrays per completion, step (a) part rotations from edges, step (b) the joint Y and beta solve, and the model's part tree."""

from __future__ import annotations

from typing import Any

import numpy as np

from scape_core.geometry.mesh import template_edges
from scape_core.geometry.rotations import nearest_rotation
from scape_core.model.deformation import DeformationSolver, edges_from_transforms
from scape_core.model.pose_prior import PosePrior, prior_rotation_step


class CompletionModel:
    """Per-completion cache of the model arrays used in every iteration."""

    def __init__(self, model: Any, fixed_shape: np.ndarray | None):
        self.m = model
        self.F = model.faces
        self.parts = model.face_parts
        self.L = model.n_parts
        self.vh = model.solver.edges_hat                                   # (m, 2, 3)
        if model.has_shape_model:
            self.mu = model.shape_mean.reshape(-1, 3, 3)
            self.B = model.shape_basis.reshape(len(model.shape_basis), -1, 3, 3)
        else:
            self.mu = None
            self.B = np.zeros((0, model.n_faces, 3, 3))
        self.fixed = fixed_shape
        self.d = len(self.B)
        # the mean and the d basis matrices of each triangle side by side, (m, 3, 3 (d + 1)):
        # Bt[k, b, 3 c + a] = B'[c, k, a, b], B' = [mu, B_1 .. B_d]
        if self.mu is not None:
            Bp = np.concatenate([self.mu[None], self.B], axis=0)
            self.Bt = np.ascontiguousarray(Bp.transpose(1, 3, 0, 2).reshape(len(self.vh), 3, 3 * (self.d + 1)))

    def S(self, beta: np.ndarray | None) -> np.ndarray | None:
        if self.mu is None:
            return None
        if beta is None or len(beta) == 0:
            return self.mu
        return self.mu + (np.asarray(beta, np.float64) @ self.B.reshape(self.d, -1)).reshape(self.mu.shape)

    def unrotated(self, R: np.ndarray) -> np.ndarray:
        """u = Q(R) v_hat (m, 2, 3)."""
        Q = self.m.pose_deformations(R)
        return edges_from_transforms(Q, self.vh)

    def edges_fixed(self, R: np.ndarray, u: np.ndarray, beta: np.ndarray | None = None) -> np.ndarray:
        """Edges R S(beta) u (m, 2, 3) for a fixed shape (``beta`` None: the completion's fixed
        shape, or the mean)."""
        Rk = R[self.parts]
        if self.mu is None:
            return edges_from_transforms(Rk, u)
        S = self.S(self.fixed if beta is None else beta)
        return edges_from_transforms(Rk @ S, u)

    def edge_columns(self, R: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(2m, 3 (d + 1)): the edges R_k S(beta) u_k = e0 + sum_c beta_c e_c as column blocks,
        block 0 = e0 = R mu u, block c = R B_c u, each block laid out as the solver's edge rows
        (row 2k + j - 2 = edge j of triangle k). Two matmuls batched over the m triangles:
        u_k [B'_0k^T .. B'_dk^T], then the rows regrouped by (j, c) times R_k^T (a batch of
        d m tiny products is several times slower)."""
        m, d1 = len(u), self.d + 1
        W = np.matmul(u, self.Bt)                                           # (m, 2, 3 d1) [k, j, (c, a')]
        Rt = np.swapaxes(R, 1, 2)[self.parts]
        return np.matmul(W.reshape(m, 2 * d1, 3), Rt).reshape(2 * m, 3 * d1)


def part_rotations_from_edges(Y: np.ndarray, a: np.ndarray, F: np.ndarray, parts: np.ndarray, L: int,
                               order: list[int] | None = None, parent: np.ndarray | None = None,
                               prior: PosePrior | None = None, weight: float = 0.0,
                               template_prior: float = 0.0) -> np.ndarray:
    """(a): per part the nearest rotation of H_l = sum_kj b_kj a_kj^T (b = Y's edges, a (m, 2, 3)
    the unrotated model edges), i.e. argmin_R sum ||R a - b||^2. Parts go in tree ``order``, so
    each sees its parent's new rotation, when a prior is on:

    - a learned ``prior`` with ``weight`` > 0 (m^2): each part also pays ``weight * xi^T P xi``
      for its relative rotation's deviation xi from the training mean
      (:func:`scape_core.model.pose_prior.prior_rotation_step`);
    - ``template_prior`` > 0: each part pays ``template_prior * |part| ||R_l - R_parent||_F^2``
      (|part| = its sum of ||a||^2), a pull toward the template's relative pose (animation's
      tracking uses it to keep frames from drifting)."""
    b = template_edges(Y, F)
    H = np.matmul(np.swapaxes(b, 1, 2), a).reshape(-1, 9)
    Hs = np.stack([np.bincount(parts, weights=H[:, i], minlength=L) for i in range(9)], axis=1).reshape(L, 3, 3)
    learned = prior is not None and weight > 0
    if order is None or not (learned or template_prior > 0):
        return nearest_rotation(Hs)
    if template_prior > 0:
        size = np.bincount(parts, weights=np.einsum("kja,kja->k", a, a), minlength=L)
    R = np.empty((L, 3, 3))
    for level in tree_levels(parent, order):     # root first; a level's parts are independent
        p = parent[level]
        roots = (p < 0) | (p == level)
        if roots.any():
            R[level[roots]] = nearest_rotation(Hs[level[roots]])
        lv, p = level[~roots], p[~roots]
        if not len(lv):
            continue
        Hl = Hs[lv] + template_prior * size[lv, None, None] * R[p] if template_prior > 0 else Hs[lv]
        R[lv] = prior_rotation_step(Hl, R[p], prior.mean[lv], prior.precision[lv], weight) if learned \
            else nearest_rotation(Hl)
    return R


def tree_levels(parent: np.ndarray, order: list[int]) -> list[np.ndarray]:
    """Part ids grouped by depth in the kinematic tree (root level first)."""
    depth: dict[int, int] = {}
    for l in order:
        p = int(parent[l])
        depth[l] = 0 if p < 0 or p == l else depth[p] + 1
    return [np.array([l for l in order if depth[l] == d]) for d in range(max(depth.values()) + 1)]


class AlternationProblem:
    def __init__(self, mdl: CompletionModel, shape_prior: float, free_shape: bool):
        self.mdl = mdl
        self.lam = shape_prior
        self.free = free_shape and mdl.d > 0 and mdl.mu is not None

    def solve_b(self, solver: DeformationSolver, R: np.ndarray, ids: np.ndarray, w: np.ndarray, Z: np.ndarray,
                u: np.ndarray, beta_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, float]:
        """(b): joint Y, beta for fixed R. Returns (Y, beta, energy).

        With a free shape: one back-substitution for e0 and the d basis blocks together
        (:meth:`DeformationSolver.solve_columns`, linear in the edges), then the d x d normal
        equations of beta from the Gram matrix of the stacked residuals [G Y_c - e_c; sqrt(w) Y_c]."""
        mdl = self.mdl
        if not self.free:
            e = mdl.edges_fixed(R, u, beta_prev)
            Y0 = solver.solve(e, points=Z)
            r0 = (solver.edges_of(Y0) - e).reshape(-1)
            p0 = Y0[ids] - Z
            E = float(r0 @ r0 + (w[:, None] * p0 * p0).sum())
            return Y0, beta_prev, E
        d1 = mdl.d + 1
        EC = mdl.edge_columns(R, u)                                        # (2m, 3 d1)
        Pz = np.zeros((len(ids), 3 * d1))
        Pz[:, :3] = Z
        Yall = solver.solve_columns(EC, Pz)                                 # (n, 3 d1), unplaced
        res = solver.edge_rows(Yall)
        res -= EC                                                           # edge residuals per block
        sw = np.sqrt(w)[:, None]
        pres = Yall[ids] * sw
        pres[:, :3] -= sw * Z                                               # point residuals per block
        C = (res.T @ res + pres.T @ pres).reshape(d1, 3, d1, 3)
        C = np.einsum("iaja->ij", C)                                        # (d1, d1): sum over x, y, z
        M = C[1:, 1:] + self.lam * np.eye(d1 - 1)
        g = C[1:, 0]
        beta = -np.linalg.solve(M, g)
        Y = Yall[:, :3] + Yall[:, 3:].reshape(-1, d1 - 1, 3).transpose(0, 2, 1) @ beta
        solver.place(Y)
        E = float(C[0, 0] + 2 * beta @ g + beta @ (M @ beta))
        return Y, beta, E


def part_tree_order(model: Any) -> list[int]:
    children: dict[int, list[int]] = {}
    for l, p in enumerate(model.part_parent):
        children.setdefault(int(p), []).append(l)
    order, stack = [], [int(model.root)]
    while stack:
        l = stack.pop(0)
        order.append(l)
        stack.extend(c for c in children.get(l, []) if c != l)
    return order


def vertex_part_labels(model: Any) -> np.ndarray:
    n, L = model.n_vertices, model.n_parts
    counts = np.zeros((n, L))
    np.add.at(counts, (model.faces.ravel(), np.repeat(model.face_parts, 3)), 1.0)
    return counts.argmax(axis=1)
