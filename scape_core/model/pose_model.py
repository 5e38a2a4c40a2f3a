"""The SCAPE pose deformation model: per-triangle Q^i_k and their regression on joint twists.

Notation (the seed's "Pose Deformation" section): template triangle k has edges
v_hat_kj = x_kj - x_k1 (j = 2, 3); in instance i its edges are v^i_kj, the part l[k] it belongs
to has rotation R^i_l, and

    v^i_kj = R^i_l[k] Q^i_k v_hat_kj.

**Estimating Q** (:func:`estimate_deformations`): for every instance

    argmin_Q  sum_k sum_j ||R^i_l[k] Q_k v_hat_kj - v^i_kj||^2
              + w_s sum_{k1,k2 adjacent} I(l_k1 = l_k2) ||Q_k1 - Q_k2||_F^2
              + eps sum_k ||Q_k - I||_F^2,

with ``w_s = smoothness * h^2`` and ``eps = identity_weight * h^2`` where h is the template's
mean edge length (the mesh resolution, m): both are dimensionless multiples of an edge row's
typical weight. The data term leaves each Q_k's action on its triangle's normal free; the
smoothness fixes it from the neighbours, and the tiny ``eps`` pull to I keeps the problem
positive definite (it only matters where nothing else does). Since R is orthogonal the data term
is ||Q_k v_hat_kj - R^T v^i_kj||^2, so the three rows of Q decouple and share one 3m x 3m sparse
SPD matrix, the same for every instance: it is factored once and solved for 3 N right-hand sides.

**Regression** (:func:`fit_regression`): each triangle's two nearest joints (by the distance
from its centroid to the joint centres, among the joints of its part and its tree-neighbour
parts; :func:`triangle_joints`) give the
features f^i = [t^i_j1, t^i_j2, 1] (7,), t the twists (rad) of the joints' relative rotations,
and for each of Q's 9 entries ``q^i_k,lm = a_k,lm . f^i``. The ridge regulariser
``ridge * N * ||a_k,lm[:6]||^2`` (the constant is not penalised; ``ridge`` in rad^2) shrinks the
twist coefficients of triangles whose joints barely move in the data (twist spread below about
sqrt(ridge) rad) toward the mean Q. Triangles that share a joint pair share the features, so
the fit is one 7x7 solve per joint pair with 9 x (triangles) right-hand sides.

**Per-instance scale** (:func:`fit_scaled_regression`, the default of learning): registered
meshes of one person differ in size by about a percent for reasons that have nothing to do with
the pose (the registration, breathing, the scanner's calibration). Fitted as they are, those
sizes leak into the twist coefficients and the constant (a handful of poses cannot tell a joint's
twist from a mesh that happens to be larger). The regression therefore models

    Q^i_k = s_i (a_k . f^i),   geometric mean of the s_i = 1,

one isotropic scale s_i per instance. A few Gauss-Newton rounds find the scales: linearised as
Q^i_k / s_i ~ (1 + d_i) C_k + a_k . f^i (C the mean deformation), the regression is eliminated in
closed form per joint pair and the N relative steps d solve one N x N system, each triangle
weighted by its area; the regression is then fitted to Q^i / s_i. (Alternating the two fits
instead converges slowly: the regression takes up part of every scale.) The model predicts
bodies at the instances' mean size; the scales say how far each instance was from it.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from scape_core.errors import InputError
from scape_core.geometry.mesh import face_adjacency, mean_edge_length, template_edges
from scape_core.geometry.sparse import factorize
from scape_core.model.skeleton import Skeleton
from scape_core.settings_groups import check_number

log = logging.getLogger(__name__)


try:  # CHOLMOD's failures (not positive definite, ...); optional like CHOLMOD itself
    from sksparse.cholmod import CholmodError as _CholmodError  # type: ignore
except ImportError:  # pragma: no cover - depends on the environment
    class _CholmodError(Exception):
        pass


def factorize_spd(A: sp.spmatrix, backend: str, where: str, cause: str):
    """:func:`scape_core.geometry.sparse.factorize`, with a failed factorization (CHOLMOD: not
    positive definite; SuperLU: singular) as an InputError naming ``where`` and the likely
    ``cause`` instead of a solver traceback."""
    try:
        return factorize(A, backend)
    except (_CholmodError, RuntimeError) as exc:
        raise InputError(f"{where}: the sparse solve failed ({exc}); likely cause: {cause}") from None


#: Regression features per triangle: two joints' twists (3 + 3) and a constant.
N_FEATURES = 7


#: The fewest instances the regression needs (one per coefficient).
MIN_POSES = N_FEATURES


def estimate_deformations(
    X: np.ndarray,
    F: np.ndarray,
    Ys: np.ndarray,
    face_parts: np.ndarray,
    R: np.ndarray,
    *,
    smoothness: float = 0.1,
    identity_weight: float = 1e-4,
    backend: str = "auto",
) -> np.ndarray:
    """Per-triangle pose deformations Q (N, m, 3, 3) of every instance (module docstring).

    X (n, 3) m template; F (m, 3); Ys (N, n, 3) m instances; face_parts (m,) part of each triangle;
    R (N, L, 3, 3) part rotations; ``smoothness`` w_s / h^2 and ``identity_weight`` eps / h^2
    (dimensionless; smoothness >= 0, identity_weight > 0: InputError otherwise). One sparse
    factorization for all instances.
    """
    check_number("pose deformations: smoothness", smoothness, 0.0)
    check_number("pose deformations: identity_weight", identity_weight, 0.0, low_open=True)
    t0 = time.perf_counter()
    X = np.asarray(X, np.float64)
    F = np.asarray(F, np.int64)
    Ys = np.asarray(Ys, np.float64)
    N, m = len(Ys), len(F)
    h = mean_edge_length(X, F)
    ws, eps = smoothness * h * h, identity_weight * h * h
    vh = template_edges(X, F)                                   # (m, 2, 3)
    Dk = np.einsum("kja,kjb->kab", vh, vh) + eps * np.eye(3)    # (m, 3, 3)
    # same-part adjacency Laplacian (m, m)
    adj = face_adjacency(F)
    adj = adj[face_parts[adj[:, 0]] == face_parts[adj[:, 1]]]
    Lap = sp.coo_matrix((np.ones(2 * len(adj)), (np.r_[adj[:, 0], adj[:, 1]], np.r_[adj[:, 1], adj[:, 0]])),
                        shape=(m, m)).tocsr()
    Lap = sp.diags(np.asarray(Lap.sum(axis=1)).ravel()) - Lap
    rows = np.repeat(np.arange(3 * m).reshape(m, 3), 3, axis=1).ravel()
    cols = np.tile(np.arange(3 * m).reshape(m, 3), (1, 3)).ravel()
    A = sp.coo_matrix((Dk.reshape(-1), (rows, cols)), shape=(3 * m, 3 * m)) + ws * sp.kron(Lap, sp.eye(3))
    solve, name = factorize_spd(A.tocsc(), backend, "pose deformations",
                                f"smoothness={smoothness:g} / identity_weight={identity_weight:g}, or degenerate "
                                f"template triangles")
    # targets: edges rotated back into the template frame, R^T v (N, m, 2, 3)
    v = np.stack([Ys[:, F[:, 1]] - Ys[:, F[:, 0]], Ys[:, F[:, 2]] - Ys[:, F[:, 0]]], axis=2)
    Rk = R[:, face_parts]                                       # (N, m, 3, 3)
    vt = np.einsum("ikba,ikjb->ikja", Rk, v)
    # rhs[k, c, i, r] = sum_j vh[k, j, c] vt[i, k, j, r] + eps delta_cr
    B = np.einsum("kjc,ikjr->kcir", vh, vt) + eps * np.eye(3)[None, :, None, :]
    Xs = np.asarray(solve(B.reshape(3 * m, N * 3))).reshape(m, 3, N, 3)   # [k, c, i, r] = Q^i_k[r, c]
    Q = Xs.transpose(2, 0, 3, 1)
    log.info("pose deformations: %d instances x %d triangles (%s) in %.1f s", N, m, name, time.perf_counter() - t0)
    return np.ascontiguousarray(Q)


def triangle_joints(skeleton: Skeleton, X: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 2) the two nearest joints of every triangle: the two joint centres nearest (m) to the
    triangle's centroid among the joints of its part and of its tree-neighbour parts (so a thigh
    triangle never picks the wrist of a hand that hangs beside it); farther joints only when
    fewer than two are that close in the tree."""
    J = skeleton.n_joints
    if J < 1:
        raise InputError("the pose model needs a skeleton with at least 2 parts")
    L = skeleton.n_parts
    # hop distance from every part to every joint (a joint sits between its two parts)
    Adj = np.zeros((L, L))
    Adj[skeleton.joint_parent, skeleton.joint_child] = 1
    from scipy.sparse.csgraph import shortest_path

    hops = shortest_path(sp.csr_matrix(Adj), unweighted=True, directed=False)
    jh = np.minimum(hops[:, skeleton.joint_parent], hops[:, skeleton.joint_child])   # (L, J)
    C = X[F].mean(axis=1)
    d = np.linalg.norm(C[:, None, :] - skeleton.joint_centres[None], axis=2)        # (m, J)
    key = (jh[skeleton.face_parts] > 1) * 1e3 + d  # joints of the part or its tree neighbours first
    if J == 1:
        return np.zeros((len(F), 2), np.int64)
    return np.argsort(key, axis=1)[:, :2].astype(np.int64)


def features(twists: np.ndarray, tri_joints: np.ndarray) -> np.ndarray:
    """Regression features: twists (..., J, 3) rad, tri_joints (m, 2) -> (..., m, 7) [t_j1, t_j2, 1]."""
    t1 = twists[..., tri_joints[:, 0], :]
    t2 = twists[..., tri_joints[:, 1], :]
    one = np.ones(t1.shape[:-1] + (1,))
    return np.concatenate([t1, t2, one], axis=-1)


def fit_regression(Q: np.ndarray, twists: np.ndarray, tri_joints: np.ndarray, ridge: float = 1e-4) -> np.ndarray:
    """Least-squares regression a (m, 9, 7) of Q's entries on the features (module docstring).

    Q (N, m, 3, 3), twists (N, J, 3) rad, tri_joints (m, 2); ``ridge`` rad^2 (per instance, a
    finite number >= 0). Raises InputError with fewer than MIN_POSES instances, a bad ridge, or
    (ridge 0) a joint pair whose twists do not vary enough to fit."""
    check_number("pose regression: ridge", ridge, 0.0)
    N, m = Q.shape[:2]
    if N < MIN_POSES:
        raise InputError(f"the pose regression needs at least {MIN_POSES} poses (7 coefficients per entry), got {N}")
    q = Q.reshape(N, m, 9)
    A = np.empty((m, 9, N_FEATURES))
    reg = ridge * N * np.diag([1.0] * 6 + [0.0])
    for tri in _joint_pair_groups(tri_joints):  # one 7x7 system per joint pair (tens), over its triangles
        f = features(twists, tri_joints[tri[:1]])[:, 0, :]              # (N, 7)
        M = f.T @ f + reg
        rhs = np.einsum("if,ikp->fkp", f, q[:, tri])                    # (7, |g|, 9)
        try:
            sol = np.linalg.solve(M, rhs.reshape(N_FEATURES, -1)).reshape(N_FEATURES, len(tri), 9)
        except np.linalg.LinAlgError:
            raise _undetermined(tri_joints[tri[0]], N, ridge) from None
        A[tri] = sol.transpose(1, 2, 0)
    return A


#: Gauss-Newton rounds of :func:`fit_scaled_regression` (each gains about 30x in the scales).
SCALE_ROUNDS = 3


def fit_scaled_regression(Q: np.ndarray, twists: np.ndarray, tri_joints: np.ndarray, ridge: float = 1e-4,
                          areas: np.ndarray | None = None,
                          rounds: int = SCALE_ROUNDS) -> tuple[np.ndarray, np.ndarray]:
    """The regression with one isotropic scale per instance (module docstring, "Per-instance scale").

    Q (N, m, 3, 3), twists (N, J, 3) rad, tri_joints (m, 2), ``ridge`` as :func:`fit_regression`;
    ``areas`` (m,) m^2, the template's triangle areas, weight each triangle in the scales (default
    1 each; learning passes them: a body's size is its big triangles', not the many small ones of
    face and hands, whose shape sliding distorts most) -> (a (m, 9, 7), scales (N,)): the
    regression at the instances' mean size and each instance's scale relative to it (geometric
    mean 1). InputError as :func:`fit_regression`, or when a scale step comes out at or below
    -100 % or not finite (deformations that are not a body's)."""
    N = len(Q)
    if N < MIN_POSES:
        raise InputError(f"the pose regression needs at least {MIN_POSES} poses (7 coefficients per entry), got {N}")
    log_s = np.zeros(N)
    for _ in range(rounds):
        delta = _scale_step(Q, np.exp(log_s), twists, tri_joints, ridge, areas)
        if not (np.isfinite(delta).all() and (delta > -1).all()):
            step = f"{float(np.nanmin(delta)):.3g}" if np.isfinite(delta).any() else "NaN"
            raise InputError(f"pose regression: the per-instance scales do not converge (a scale step of {step}); "
                             f"the meshes' deformations are not a body's")
        log_s += np.log1p(delta)
        log_s -= log_s.mean()
    scales = np.exp(log_s)
    return fit_regression(Q / scales[:, None, None, None], twists, tri_joints, ridge), scales


def _scale_step(Q: np.ndarray, scales: np.ndarray, twists: np.ndarray, tri_joints: np.ndarray, ridge: float,
                areas: np.ndarray | None = None) -> np.ndarray:
    """One Gauss-Newton step (N,) of the relative scales of q = Q / scales (N,), mean 0:
    q^i_k ~ (1 + d_i) C_k + a_k . f^i, C the mean of q over the instances, the regression a
    eliminated in closed form per joint pair (its residual projector Pi_g = I - F (F^T F + ridge N)^-1
    F^T, N x N), so that (sum_g |C_g|^2 Pi_g) d = sum_g Pi_g (C_g . q_g), each triangle's term
    weighted by its area. Q is divided group by group, never copied whole."""
    N, m = Q.shape[:2]
    Qf = Q.reshape(N, m, 9)
    inv = 1.0 / np.asarray(scales, np.float64)
    C = np.einsum("i,ikp->kp", inv, Qf) / N                             # (m, 9)
    a = np.ones(m) if areas is None else np.asarray(areas, np.float64)
    reg = ridge * N * np.diag([1.0] * 6 + [0.0])
    H, b = np.zeros((N, N)), np.zeros(N)
    for tri in _joint_pair_groups(tri_joints):
        f = features(twists, tri_joints[tri[:1]])[:, 0, :]              # (N, 7)
        try:
            Pi = np.eye(N) - f @ np.linalg.solve(f.T @ f + reg, f.T)
        except np.linalg.LinAlgError:
            raise _undetermined(tri_joints[tri[0]], N, ridge) from None
        H += (a[tri, None] * C[tri] ** 2).sum() * Pi
        b += Pi @ (inv * np.einsum("kp,ikp->i", a[tri, None] * C[tri], Qf[:, tri]))
    # Pi annihilates constants (the features have one), so d is defined up to a constant: pin its mean
    H += np.full((N, N), np.trace(H) / N / N)
    try:
        d = np.linalg.solve(H, b)
    except np.linalg.LinAlgError:
        d = np.full(N, np.nan)  # no deformation to scale (all zero): the caller raises
    return d - d.mean()


def _undetermined(pair: np.ndarray, N: int, ridge: float) -> InputError:
    """The error for a joint pair (2,) whose twists do not vary enough across N poses to fit."""
    j1, j2 = (int(v) for v in pair)
    return InputError(f"pose regression: the twists of joints {j1} and {j2} do not vary across the {N} poses, so "
                      f"their coefficients are undetermined with ridge={ridge:g}; use a ridge > 0 (--ridge) or poses "
                      f"that move those joints")


def _joint_pair_groups(tri_joints: np.ndarray) -> list[np.ndarray]:
    """The triangles (index arrays) that share a joint pair, so share the regression's features."""
    pair_key = tri_joints[:, 0] * (tri_joints.max() + 1) + tri_joints[:, 1]
    _, inv = np.unique(pair_key, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(inv[order])) + 1)


def predict_deformations(A: np.ndarray, twists: np.ndarray, tri_joints: np.ndarray) -> np.ndarray:
    """Q (..., m, 3, 3) from the regression a (m, 9, 7) and joint twists (..., J, 3) rad."""
    f = features(np.asarray(twists, np.float64), tri_joints)             # (..., m, 7)
    q = np.einsum("kpf,...kf->...kp", A, f)
    return q.reshape(q.shape[:-1] + (3, 3))
