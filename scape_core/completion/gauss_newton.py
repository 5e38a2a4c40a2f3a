"""Gauss-Newton over the model's parameters: part rotations, shape and translation at once.

The completion's alternation (part rotations by Procrustes given the mesh Y, then Y and the shape
given the rotations) moves a limb toward the scan only a fraction of the way per step: Y is tied
to the rotations by the deformation term, so the data pulls Y only a little off the model, and the
rotations follow only that little. A twist about a limb's axis, which point-to-plane data barely
sees per vertex, creeps home over hundreds of steps.

Here the mesh *is* the model, Y(R, beta, t) = synthesis (the prefactored linear solve of
:class:`scape_core.deformation.DeformationSolver`, its vertex mean placed at t), and its
derivatives are exact through that solve (:func:`rotation_edge_columns`): perturbing part k's
rotation by exp([w_k]) changes its triangles' edges by w_k x e, and changes the pose deformations
Q of the triangles next to its joints (Q is linear in the joint twists); dY/dbeta_c =
solve(R B_c Q v_hat) (the shape enters the edges linearly); dY/dt = I. One back-substitution of
3 L + d columns per iteration. Levenberg-Marquardt on

    scan_weight sum_i (n_i . (y_i(x) - p_i))^2 + marker_weight sum_l ||y_l(x) - z_l||^2
    + shape_prior ||beta||^2 + pose_prior_weight sum_l xi_l^T P_l xi_l

(point-to-plane scan pairs re-found each iteration, :func:`scape_core.completion._correspondences`;
the pose prior's log linearised as in :func:`scape_core.pose_prior.prior_rotation_step`) moves
every part, the shape and the body together toward the optimum of the *model's* fit.

The completion runs it after its first fit (search, alternation, retry) in place of the 80
continued alternation rounds it ran before, followed by one alternation round
(docs/completion.md, "Nineteenth session").
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from scape_core.geometry.rotations import right_jacobian_inv, rotation_from_twist
from scape_core.model.pose_prior import PosePrior

log = logging.getLogger(__name__)


#: the steps' Jacobian includes the pose deformations' dependence on the rotations (exact) or
#: holds Q over the step (``gauss_newton_fit``'s ``pose_deformation`` None uses this)
POSE_DEFORMATION_JACOBIAN = True


@dataclass
class GNResult:
    """R (L, 3, 3) part rotations, beta (d,) or None, Y (n, 3) m the model mesh at them;
    log: one dict per iteration (energy m^2, damping, accepted, pairs)."""

    R: np.ndarray
    beta: np.ndarray | None
    Y: np.ndarray
    log: list


def _axes_cross(E: np.ndarray) -> np.ndarray:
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


#: arrays that depend on the model alone, per model object: a completion builds a fresh ``CompletionModel``
#: for every fit (each hop candidate's refit, each retry), so they are kept with the model itself
_MODEL_ARRAYS: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def _model_arrays(mdl: Any) -> dict:
    """The cache of model-only arrays for ``mdl``'s model (filled by the functions below)."""
    return _MODEL_ARRAYS.setdefault(mdl.m, {})


def _regression_edges(mdl: Any) -> np.ndarray:
    """(m, 2 slots, 6, 3): A_kfb v_hat_kj per triangle k, joint slot f, rows (edge j, twist
    direction b), the pose regression's derivative applied to the template edges (a property of
    the model, cached with it)."""
    cache = _model_arrays(mdl)
    AV = cache.get("regression_edges")
    if AV is None:
        model = mdl.m
        A = model.regression.reshape(-1, 3, 3, model.regression.shape[-1])   # (m, 3, 3, 7)
        AV = np.stack([np.einsum("kxyb,kjy->kjbx", A[..., 3 * f:3 * f + 3], mdl.vh).reshape(len(A), 6, 3)
                       for f in range(2)], axis=1)
        cache["regression_edges"] = AV
    return AV


def _column_pattern(mdl: Any) -> dict:
    """The sparsity of d edges / dw, a property of the model (cached with it): triangle k's
    edges move with its own part (rigidly) and, through Q, with the child and parent parts of its
    two joints, at most 5 roles over U <= 5 distinct parts (ascending, padded with parts the
    triangle does not touch). "coef": three (m, U) weights, how the rigid share and each joint
    slot's Q share (+1 on the joint's child part, -1 on its parent) fall on those distinct parts
    (0 or +-1; parts that coincide add); "indices" / "indptr": the CSR layout of the
    (2m, 9 L) matrix, row (k, edge j), per distinct part p its 9 columns 9 p + 3 a + xyz."""
    cache = _model_arrays(mdl)
    pat = cache.get("column_pattern")
    if pat is not None:
        return pat
    model = mdl.m
    sk = model.skeleton
    tj = np.asarray(model.triangle_joints)
    child, par = np.asarray(sk.joint_child)[tj], np.asarray(sk.joint_parent)[tj]       # (m, 2)
    roles = np.stack([np.asarray(mdl.parts), child[:, 0], par[:, 0], child[:, 1], par[:, 1]], axis=1)
    m, L = len(roles), mdl.L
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
    pat = {"U": U, "coef": coef, "tj": tj,
           "indices": cols.reshape(-1).astype(np.int32),
           "indptr": (np.arange(2 * m + 1) * 9 * U).astype(np.int64), "shape": (2 * m, 9 * L)}
    cache["column_pattern"] = pat
    return pat


def rotation_edge_columns(mdl: Any, R: np.ndarray, beta: np.ndarray | None, E: np.ndarray,
                          pose_deformation: bool = True, sparse: bool = False):
    """d edges / dw [triangle, edge, part, axis a, xyz] for part rotations perturbed as
    R_l -> exp([w_l]) R_l, at edges E (m, 2, 3) = R S Q v_hat: (m, 2, L, 3, 3), or with ``sparse``
    the same as a CSR matrix (2m, 9 L) (row 2k + j, column 9 l + 3 a + xyz; the layout of the
    dense one reshaped, about a fifth of its entries: a triangle moves with at most 5 parts).

    The rigid share: part k's own triangles change by e_a x E. With ``pose_deformation`` also the
    share through Q(R): Q is linear in the joint twists t_j = log(R_parent^T R_child)
    (:func:`scape_core.pose_model.predict_deformations`), a twist direction b of joint j changes
    triangle k's edges by R_k S_k A_kjb v_hat_k, and dt_j = J_r^-1(t_j) R_child^T (w_child - w_parent).
    Both are combined per triangle before the solve (the solve is linear), so one back-substitution
    of 3 L columns gives dY/dw."""
    import scipy.sparse as sp

    m = len(mdl.parts)
    L = mdl.L
    pat = _column_pattern(mdl)
    # per triangle and edge (m, 2, 9): the rigid share, then the Q share of each joint slot (it
    # moves the joint's child part by +de and its parent by -de)
    data = pat["coef"][0][:, None, :, None] * _axes_cross(E).reshape(m, 2, 1, 9)      # (m, 2, U, 9)
    if pose_deformation:
        model = mdl.m
        sk = model.skeleton
        tj = pat["tj"]
        AV = _regression_edges(mdl)                                               # (m, 2 slots, 6 (j, b), 3)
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


def gauss_newton_fit(mdl: Any, R: np.ndarray, beta: np.ndarray | None, centre: np.ndarray,
                     pairs: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]] | None,
                     *, scan_weight: float, shape_prior: float, free_shape: bool,
                     marker_ids: np.ndarray | None = None, markers: np.ndarray | None = None,
                     marker_weight: float = 0.0, prior: PosePrior | None = None, prior_weight: float = 0.0,
                     iterations: int = 8, damping: float = 1e-3, tolerance: float = 1e-4,
                     pose_deformation: bool | None = None) -> GNResult:
    """Levenberg-Marquardt on the model's part rotations, shape and translation (module docstring).

    mdl: the completion's ``CompletionModel`` cache; R (L, 3, 3), beta (d,) or None, centre (3,) m the start
    (the mesh's vertex mean); ``pairs(Y) -> (vertex ids (k,), scan points (k, 3), unit normals (k, 3))``
    the point-to-plane correspondences of mesh Y (re-found every iteration), or None (markers only);
    markers (l, 3) m at ``marker_ids``. ``free_shape``: fit beta too. ``damping``: the initial LM factor relative to the
    normal matrix's diagonal. Stops after ``iterations`` or when an accepted step lowers the energy
    by less than ``tolerance`` of it."""
    solver = mdl.m.solver
    L = mdl.L
    if pose_deformation is None:
        pose_deformation = POSE_DEFORMATION_JACOBIAN
    parent = np.asarray(mdl.m.part_parent)
    free_shape = bool(free_shape and mdl.mu is not None and mdl.d > 0)
    d = mdl.d if free_shape else 0
    beta = None if beta is None else np.asarray(beta, np.float64).copy()
    R = np.asarray(R, np.float64).copy()
    centre = np.asarray(centre, np.float64).copy()
    mids = np.zeros(0, np.int64) if marker_ids is None else np.asarray(marker_ids, np.int64)
    Zm = np.zeros((0, 3)) if markers is None else np.asarray(markers, np.float64)
    use_prior = prior is not None and prior_weight > 0
    nonroot = parent >= 0
    nonroot &= parent != np.arange(L)
    n_var = 3 * L + 3 + d
    log: list = []
    Y, cache = model_mesh(mdl, R, beta, centre)
    mu = damping

    def energy(Yx, bx, Rx, ids, P, N):
        r = np.einsum("ij,ij->i", Yx[ids] - P, N)
        e = scan_weight * float(r @ r)
        if len(mids):
            e += marker_weight * float(((Yx[mids] - Zm) ** 2).sum())
        if free_shape and bx is not None:
            e += shape_prior * float(bx @ bx)
        if use_prior:
            xi = prior.deviations(Rx, parent)
            e += prior_weight * float(np.einsum("li,lij,lj->", xi[nonroot], prior.precision[nonroot], xi[nonroot]))
        return e

    for it in range(iterations):
        if pairs is None:
            ids, P, N = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        else:
            ids, P, N = pairs(Y)
        if len(ids) < 30 and not (pairs is None and len(mids)):
            break
        E0 = energy(Y, beta, R, ids, P, N)
        # dY/dx (n, n_var, 3): 3 L rotations (part-major, axis-minor), 3 translations, d shape
        # coefficients; every column centred (the vertex mean is the translation's alone)
        cols = rotation_edge_columns(mdl, R, beta, cache["E"], pose_deformation, sparse=True)
        Jw = solver.solve_columns(cols).reshape(len(Y), L * 3, 3)
        Jb = cache["Yc"].reshape(len(Y), mdl.d + 1, 3)[:, 1:, :] if d else None

        def rows(idx: np.ndarray) -> np.ndarray:
            """dY/dx at vertices idx (k, n_var, 3), every column centred (the vertex mean moves
            with the translation alone)."""
            out = np.empty((len(idx), n_var, 3))
            out[:, :3 * L] = Jw[idx] - Jw_mean
            out[:, 3 * L:3 * L + 3] = np.eye(3)
            if d:
                out[:, 3 * L + 3:] = Jb[idx] - Jb_mean
            return out

        Jw_mean = Jw.mean(axis=0)
        Jb_mean = Jb.mean(axis=0) if d else None
        Js = np.einsum("ijc,ic->ij", rows(ids), N)                  # (k, n_var)
        r = np.einsum("ij,ij->i", Y[ids] - P, N)
        A = scan_weight * (Js.T @ Js)
        g = scan_weight * (Js.T @ r)
        if len(mids):
            Jm = rows(mids).transpose(0, 2, 1).reshape(-1, n_var)   # (3 l, n_var)
            rm = (Y[mids] - Zm).reshape(-1)
            A += marker_weight * (Jm.T @ Jm)
            g += marker_weight * (Jm.T @ rm)
        if d:
            b = beta if beta is not None else np.zeros(d)
            sl = slice(3 * L + 3, n_var)
            A[sl, sl] += shape_prior * np.eye(d)
            g[sl] += shape_prior * b
        if use_prior:
            xi = prior.deviations(R, parent)
            Jr = right_jacobian_inv(xi)                             # (L, 3, 3)
            # d xi_l ~ Jr_l R_l^T (w_l - w_parent)
            for l in np.flatnonzero(nonroot):
                p = parent[l]
                Bl = Jr[l] @ R[l].T                                   # (3, 3)
                Pl = prior_weight * prior.precision[l]
                G = np.zeros((3, n_var))
                G[:, 3 * l:3 * l + 3] = Bl
                G[:, 3 * p:3 * p + 3] -= Bl
                A += G.T @ Pl @ G
                g += G.T @ (Pl @ xi[l])
        diag = np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-30))
        accepted = False
        for _ in range(6):
            step = -np.linalg.solve(A + mu * np.diag(diag), g)
            w = step[:3 * L].reshape(L, 3)
            Rn = rotation_from_twist(w) @ R
            cn = centre + step[3 * L:3 * L + 3]
            bn = beta if not d else (beta if beta is not None else np.zeros(d)) + step[3 * L + 3:]
            Yn, cache_n = model_mesh(mdl, Rn, bn, cn)
            En = energy(Yn, bn, Rn, ids, P, N)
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
