"""Gauss-Newton over the model's parameters: part rotations, shape and translation at once.

The completion's alternation (part rotations by Procrustes given the mesh Y, then Y and the shape
given the rotations) moves a limb toward the scan only a fraction of the way per step: Y is tied
to the rotations by the deformation term, so the data pulls Y only a little off the model, and the
rotations follow only that little. A twist about a limb's axis, which point-to-plane data barely
sees per vertex, creeps home over hundreds of steps.

Here the mesh *is* the model, Y(R, beta, t) = synthesis (the prefactored linear solve of
:class:`scape_core.model.deformation.DeformationSolver`, its vertex mean placed at t), and its
derivatives are exact through that solve (:func:`rotation_edge_columns`): perturbing part k's
rotation by exp([w_k]) changes its triangles' edges by w_k x e, and changes the pose deformations
Q of the triangles next to its joints (Q is linear in the joint twists); dY/dbeta_c =
solve(R B_c Q v_hat) (the shape enters the edges linearly); dY/dt = I. One back-substitution of
3 L + d columns per iteration. Levenberg-Marquardt on

    scan_weight sum_i (n_i . (y_i(x) - p_i))^2 + marker_weight sum_l ||y_l(x) - z_l||^2
    + shape_prior ||beta||^2 + pose_prior_weight sum_l xi_l^T P_l xi_l

(point-to-plane scan pairs re-found each iteration, :func:`scape_core.completion.scan_terms.scan_correspondences`;
the pose prior's log linearised as in :func:`scape_core.model.pose_prior.prior_rotation_step`) moves
every part, the shape and the body together toward the optimum of the *model's* fit.

The completion runs it after its first fit (search, alternation, retry), followed by one
alternation round (:class:`~scape_core.completion.settings.Continuation`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from scape_core.geometry.rotations import right_jacobian_inv, rotation_from_twist
from scape_core.model.pose_prior import PosePrior

log = logging.getLogger(__name__)


@dataclass
class GNResult:
    """R (L, 3, 3) part rotations, beta (d,) or None, Y (n, 3) m the model mesh at them;
    log: one dict per iteration (energy m^2, damping, accepted, pairs)."""

    R: np.ndarray
    beta: np.ndarray | None
    Y: np.ndarray
    log: list


def axes_cross(E: np.ndarray) -> np.ndarray:
    """E (..., 3) -> (..., 3 axes, 3): e_a x E for a = x, y, z."""
    out = np.zeros(E.shape[:-1] + (3, 3))
    x, y, z = E[..., 0], E[..., 1], E[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def model_mesh(mdl: Any, R: np.ndarray, beta: np.ndarray | None, centre: np.ndarray) -> tuple[np.ndarray, dict]:
    """The model's mesh (n, 3) m at part rotations R, shape beta, with its vertex mean at
    ``centre`` (3,), and what the Jacobian reuses: "E" the edges (m, 2, 3), "Yc" the raw solves of
    the edge columns (n, 3 (d + 1)) or None without a shape model."""
    solver = mdl.m.solver
    u = mdl.unrotated(R)
    if mdl.mu is None:
        E = mdl.edges_fixed(R, u)
        Y = solver.solve_columns(E.reshape(-1, 3))
        Yc = None
    else:
        EC = mdl.edge_columns(R, u)                                  # (2m, 3 (d + 1))
        Yc = solver.solve_columns(EC)                                # (n, 3 (d + 1)), unplaced
        b = np.zeros(mdl.d) if beta is None else beta
        w = np.concatenate([[1.0], b])
        Y = np.einsum("nca,c->na", Yc.reshape(len(Yc), mdl.d + 1, 3), w)
        E = np.einsum("rca,c->ra", EC.reshape(len(EC), mdl.d + 1, 3), w).reshape(-1, 2, 3)
    Y = Y - Y.mean(axis=0) + centre
    return Y, {"E": E, "Yc": Yc}


def rotation_edge_columns(mdl: Any, R: np.ndarray, beta: np.ndarray | None, E: np.ndarray,
                          pose_deformation: bool = True, sparse: bool = False):
    """d edges / dw [triangle, edge, part, axis a, xyz] for part rotations perturbed as
    R_l -> exp([w_l]) R_l, at edges E (m, 2, 3) = R S Q v_hat: (m, 2, L, 3, 3), or with ``sparse``
    the same as a CSR matrix (2m, 9 L) (row 2k + j, column 9 l + 3 a + xyz; the layout of the
    dense one reshaped, about a fifth of its entries: a triangle moves with at most 5 parts).

    The rigid share: part k's own triangles change by e_a x E. With ``pose_deformation`` also the
    share through Q(R): Q is linear in the joint twists t_j = log(R_parent^T R_child)
    (:func:`scape_core.model.pose_model.predict_deformations`), a twist direction b of joint j changes
    triangle k's edges by R_k S_k A_kjb v_hat_k, and dt_j = J_r^-1(t_j) R_child^T (w_child - w_parent).
    Both are combined per triangle before the solve (the solve is linear), so one back-substitution
    of 3 L columns gives dY/dw."""
    import scipy.sparse as sp

    m = len(mdl.parts)
    L = mdl.L
    pat = mdl.m.edge_jacobian_pattern
    # per triangle and edge (m, 2, 9): the rigid share, then the Q share of each joint slot (it
    # moves the joint's child part by +de and its parent by -de)
    data = pat["coef"][0][:, None, :, None] * axes_cross(E).reshape(m, 2, 1, 9)      # (m, 2, U, 9)
    if pose_deformation:
        model = mdl.m
        sk = model.skeleton
        tj = pat["tj"]
        AV = mdl.m.regression_edges                                               # (m, 2 slots, 6 (j, b), 3)
        S = mdl.S(beta)
        RS = R[mdl.parts] if S is None else R[mdl.parts] @ S                     # (m, 3, 3)
        Dt = np.swapaxes(right_jacobian_inv(sk.joint_twists(R)) @ np.swapaxes(R[sk.joint_child], 1, 2), 1, 2)
        RSt = np.swapaxes(RS, 1, 2)
        for jslot in range(2):
            # e[k, j, b, :]: triangle k's edge j for twist direction b of its joint in this slot
            e = np.matmul(AV[:, jslot], RSt).reshape(m, 2, 3, 3)
            de = np.matmul(Dt[tj[:, jslot]][:, None], e)                         # (m, 2, a, xyz)
            data += pat["coef"][1 + jslot][:, None, :, None] * de.reshape(m, 2, 1, 9)
    C = sp.csr_matrix((data.reshape(-1), pat["indices"], pat["indptr"]), shape=pat["shape"])
    if sparse:
        return C
    return C.toarray().reshape(m, 2, L, 3, 3)


class _Objective:
    """The Levenberg-Marquardt objective of one :func:`gauss_newton_fit` call: its weights, the
    markers and the prior; the energy and the normal equations at a state. Variables x (n_var,):
    3 L part rotations (part-major, axis-minor), 3 translations, d shape coefficients."""

    def __init__(self, mdl: Any, *, scan_weight: float, shape_prior: float, free_shape: bool,
                 marker_ids: np.ndarray | None, markers: np.ndarray | None, marker_weight: float,
                 prior: PosePrior | None, prior_weight: float):
        self.mdl = mdl
        self.L = mdl.L
        self.parent = np.asarray(mdl.m.part_parent)
        self.free_shape = bool(free_shape and mdl.mu is not None and mdl.d > 0)
        self.d = mdl.d if self.free_shape else 0
        self.mids = np.zeros(0, np.int64) if marker_ids is None else np.asarray(marker_ids, np.int64)
        self.Zm = np.zeros((0, 3)) if markers is None else np.asarray(markers, np.float64)
        self.scan_weight, self.shape_prior, self.marker_weight = scan_weight, shape_prior, marker_weight
        self.prior, self.prior_weight = prior, prior_weight
        self.use_prior = prior is not None and prior_weight > 0
        nonroot = self.parent >= 0
        nonroot &= self.parent != np.arange(self.L)
        self.nonroot = nonroot
        self.n_var = 3 * self.L + 3 + self.d

    def energy(self, Yx: np.ndarray, bx: np.ndarray | None, Rx: np.ndarray, ids: np.ndarray, P: np.ndarray,
               N: np.ndarray) -> float:
        """The objective (m^2) of mesh Yx, shape bx and rotations Rx with scan pairs (ids, P, N)."""
        r = np.einsum("ij,ij->i", Yx[ids] - P, N)
        e = self.scan_weight * float(r @ r)
        if len(self.mids):
            e += self.marker_weight * float(((Yx[self.mids] - self.Zm) ** 2).sum())
        if self.free_shape and bx is not None:
            e += self.shape_prior * float(bx @ bx)
        if self.use_prior:
            xi = self.prior.deviations(Rx, self.parent)
            nr = self.nonroot
            e += self.prior_weight * float(np.einsum("li,lij,lj->", xi[nr], self.prior.precision[nr], xi[nr]))
        return e

    def normal_equations(self, Y: np.ndarray, R: np.ndarray, beta: np.ndarray | None, cache: dict,
                         ids: np.ndarray, P: np.ndarray, N: np.ndarray,
                         pose_deformation: bool) -> tuple[np.ndarray, np.ndarray]:
        """(A (n_var, n_var), g (n_var,)): the Gauss-Newton normal matrix and gradient at the state."""
        mdl, L, d, n_var = self.mdl, self.L, self.d, self.n_var
        # dY/dx (n, n_var, 3); every column centred (the vertex mean is the translation's alone)
        cols = rotation_edge_columns(mdl, R, beta, cache["E"], pose_deformation, sparse=True)
        Jw = mdl.m.solver.solve_columns(cols).reshape(len(Y), L * 3, 3)
        Jb = cache["Yc"].reshape(len(Y), mdl.d + 1, 3)[:, 1:, :] if d else None
        Jw_mean = Jw.mean(axis=0)
        Jb_mean = Jb.mean(axis=0) if d else None

        def rows(idx: np.ndarray) -> np.ndarray:
            """dY/dx at vertices idx (k, n_var, 3), every column centred."""
            out = np.empty((len(idx), n_var, 3))
            out[:, :3 * L] = Jw[idx] - Jw_mean
            out[:, 3 * L:3 * L + 3] = np.eye(3)
            if d:
                out[:, 3 * L + 3:] = Jb[idx] - Jb_mean
            return out

        Js = np.einsum("ijc,ic->ij", rows(ids), N)                  # (k, n_var)
        r = np.einsum("ij,ij->i", Y[ids] - P, N)
        A = self.scan_weight * (Js.T @ Js)
        g = self.scan_weight * (Js.T @ r)
        if len(self.mids):
            Jm = rows(self.mids).transpose(0, 2, 1).reshape(-1, n_var)   # (3 l, n_var)
            rm = (Y[self.mids] - self.Zm).reshape(-1)
            A += self.marker_weight * (Jm.T @ Jm)
            g += self.marker_weight * (Jm.T @ rm)
        if d:
            b = beta if beta is not None else np.zeros(d)
            sl = slice(3 * L + 3, n_var)
            A[sl, sl] += self.shape_prior * np.eye(d)
            g[sl] += self.shape_prior * b
        if self.use_prior:
            self._add_prior(A, g, R)
        return A, g

    def _add_prior(self, A: np.ndarray, g: np.ndarray, R: np.ndarray) -> None:
        """Add the pose prior's Gauss-Newton terms to A and g in place: d xi_l ~ Jr_l R_l^T (w_l - w_parent)."""
        xi = self.prior.deviations(R, self.parent)
        Jr = right_jacobian_inv(xi)                                 # (L, 3, 3)
        for l in np.flatnonzero(self.nonroot):
            p = self.parent[l]
            Bl = Jr[l] @ R[l].T                                       # (3, 3)
            Pl = self.prior_weight * self.prior.precision[l]
            G = np.zeros((3, self.n_var))
            G[:, 3 * l:3 * l + 3] = Bl
            G[:, 3 * p:3 * p + 3] -= Bl
            A += G.T @ Pl @ G
            g += G.T @ (Pl @ xi[l])


def gauss_newton_fit(mdl: Any, R: np.ndarray, beta: np.ndarray | None, centre: np.ndarray,
                     pairs: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]] | None,
                     *, scan_weight: float, shape_prior: float, free_shape: bool,
                     marker_ids: np.ndarray | None = None, markers: np.ndarray | None = None,
                     marker_weight: float = 0.0, prior: PosePrior | None = None, prior_weight: float = 0.0,
                     iterations: int = 8, damping: float = 1e-3, tolerance: float = 1e-4,
                     pose_deformation: bool = True) -> GNResult:
    """Levenberg-Marquardt on the model's part rotations, shape and translation (module docstring).

    mdl: the completion's ``CompletionModel``; R (L, 3, 3), beta (d,) or None, centre (3,) m the start
    (the mesh's vertex mean); ``pairs(Y) -> (vertex ids (k,), scan points (k, 3), unit normals (k, 3))``
    the point-to-plane correspondences of mesh Y (re-found every iteration), or None (markers only);
    markers (l, 3) m at ``marker_ids``. ``free_shape``: fit beta too. ``damping``: the initial LM factor relative to the
    normal matrix's diagonal. Stops after ``iterations`` or when an accepted step lowers the energy
    by less than ``tolerance`` of it. ``pose_deformation``: the steps' Jacobian includes the pose
    deformations' dependence on the rotations (exact); False holds Q over each step."""
    obj = _Objective(mdl, scan_weight=scan_weight, shape_prior=shape_prior, free_shape=free_shape,
                     marker_ids=marker_ids, markers=markers, marker_weight=marker_weight, prior=prior,
                     prior_weight=prior_weight)
    L, d = obj.L, obj.d
    beta = None if beta is None else np.asarray(beta, np.float64).copy()
    R = np.asarray(R, np.float64).copy()
    centre = np.asarray(centre, np.float64).copy()
    log: list = []
    Y, cache = model_mesh(mdl, R, beta, centre)
    mu = damping
    for it in range(iterations):
        if pairs is None:
            ids, P, N = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        else:
            ids, P, N = pairs(Y)
        if len(ids) < 30 and not (pairs is None and len(obj.mids)):
            break
        E0 = obj.energy(Y, beta, R, ids, P, N)
        A, g = obj.normal_equations(Y, R, beta, cache, ids, P, N, pose_deformation)
        diag = np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-30))
        accepted = False
        for _ in range(6):
            step = -np.linalg.solve(A + mu * np.diag(diag), g)
            w = step[:3 * L].reshape(L, 3)
            Rn = rotation_from_twist(w) @ R
            cn = centre + step[3 * L:3 * L + 3]
            bn = beta if not d else (beta if beta is not None else np.zeros(d)) + step[3 * L + 3:]
            Yn, cache_n = model_mesh(mdl, Rn, bn, cn)
            En = obj.energy(Yn, bn, Rn, ids, P, N)
            if En < E0:
                accepted = True
                break
            mu *= 10.0
        log.append({"iteration": it, "energy": float(E0), "energy_after": float(En), "damping": float(mu),
                    "accepted": accepted, "pairs": int(len(ids)),
                    "max_rotation_deg": float(np.degrees(np.linalg.norm(w, axis=1).max()))})
        if not accepted:
            break
        R, beta, centre, Y, cache = Rn, bn, cn, Yn, cache_n
        mu = max(mu / 3.0, 1e-9)
        if E0 - En < tolerance * E0:
            break
    return GNResult(R, beta, Y, log)
