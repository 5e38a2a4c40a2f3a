"""The SCAPE body-shape model: per-triangle S^i_k for every body instance, then a PCA over them.

Notation (the seed's "Body-Shape Deformation"): template triangle k, edges v_hat_kj (j = 2, 3),
instance i with part rotations R^i and the pose model's deformations Q^i_k = Q_k(R^i):

    v^i_kj = R^i_l[k] S^i_k Q^i_k v_hat_kj.

**Estimating S** (:func:`estimate_shape_deformations`): for every instance

    argmin_S  sum_k sum_j ||R S_k Q_k v_hat_kj - v^i_kj||^2
              + w_s sum_{k1,k2 adjacent} ||S_k1 - S_k2||_F^2  +  eps sum_k ||S_k - I||_F^2,

``w_s = smoothness * h^2``, ``eps = identity_weight * h^2`` (h the template's mean edge length, m;
both dimensionless like the pose model's). R^i comes from per-part Procrustes of the instance
against the template (:func:`scape_core.model.skeleton.part_motions`), Q^i from the pose regression.
Since R is orthogonal the data term is ``||S_k u_kj - R^T v_kj||^2`` with ``u_kj = Q_k v_hat_kj``:
the three rows of S decouple and share one 3m x 3m sparse SPD matrix (which depends on Q^i, so
it is factored once per instance and solved for 3 right-hand sides). Unlike the pose model's,
the smoothness couples all adjacent triangles (the seed has no same-part indicator here).

**PCA** (:func:`learn_shape_model`): the flattened S^i (N, 9m) are centred on their mean mu and
decomposed by SVD; the model keeps ``d`` components as ``shape_basis[c] = sigma_c / sqrt(N - 1) *
u_c`` (so that a coefficient vector beta of the training people has unit variance per
component: ``S = mu + sum_c beta_c shape_basis[c]``, the prior ``beta ~ N(0, I)``), and reports
the variance explained by each component.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp

from scape_core.errors import InputError
from scape_core.validate import check_learned
from scape_core.geometry.mesh import (
    check_triangles,
    face_adjacency,
    mean_edge_length,
    template_edges,
)
from scape_core.model.pose_model import factorize_spd
from scape_core.model.skeleton import part_motions
from scape_core.settings_groups import check_int, check_number

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShapeLearningSettings:
    """Settings of :func:`learn_shape_model`.

    n_components: PCA components kept (clipped to N - 1); smoothness (w_s / h^2) and
    identity_weight (eps / h^2): the S estimation (dimensionless, see the module docstring)."""

    n_components: int = 10
    smoothness: float = 0.1
    identity_weight: float = 1e-4

    def __post_init__(self) -> None:
        """InputError naming the field (and its ``scape learn-shape`` flag) unless n_components is
        an integer >= 1, smoothness a finite number >= 0 (a negative one makes the S solve
        indefinite) and identity_weight a finite number > 0 (it keeps the solve positive definite)."""
        check_int("ShapeLearningSettings.n_components (--components)", self.n_components, 1)
        check_number("ShapeLearningSettings.smoothness (--smoothness)", self.smoothness, 0.0)
        check_number("ShapeLearningSettings.identity_weight", self.identity_weight, 0.0, low_open=True)


@dataclass(frozen=True, eq=False)
class ShapeStats:
    """Diagnostics of a learned shape model.

    n_instances N; n_components d; singular_variance (min(N, ...),) variance of every PCA
    component (of the flattened S, dimensionless); variance_explained (d,) the fraction of the
    total variance per kept component and cumulative (d,); coefficients (N, d) each training
    instance's beta; fit_error_mm (N,) mean per-vertex error of each instance re-synthesised from
    its own (unprojected) S, i.e. the S estimation's residual; pca_error_mm (N,) the same from its
    d-component projection; seconds: timings."""

    n_instances: int
    n_components: int
    component_variance: np.ndarray
    variance_explained: np.ndarray
    cumulative_explained: np.ndarray
    coefficients: np.ndarray
    fit_error_mm: np.ndarray
    pca_error_mm: np.ndarray
    seconds: dict = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (stored in the model's settings under "shape")."""
        return {
            "n_instances": int(self.n_instances), "n_components": int(self.n_components),
            "variance_explained": [float(x) for x in self.variance_explained],
            "cumulative_explained": [float(x) for x in self.cumulative_explained],
            "fit_error_mm_mean": float(np.mean(self.fit_error_mm)) if len(self.fit_error_mm) else float("nan"),
            "pca_error_mm_mean": float(np.mean(self.pca_error_mm)) if len(self.pca_error_mm) else float("nan"),
        }


def _smoothness_laplacian(F: np.ndarray) -> sp.csr_matrix:
    m = len(F)
    adj = face_adjacency(F)
    W = sp.coo_matrix((np.ones(2 * len(adj)), (np.r_[adj[:, 0], adj[:, 1]], np.r_[adj[:, 1], adj[:, 0]])),
                      shape=(m, m)).tocsr()
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()


def estimate_shape_deformations(
    model: Any,
    Ys: np.ndarray,
    *,
    R: np.ndarray | None = None,
    smoothness: float = 0.1,
    identity_weight: float = 1e-4,
    backend: str = "auto",
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle shape deformations S (N, m, 3, 3) of every instance (module docstring).

    ``model``: a :class:`~scape_core.model.scape_model.ScapeModel` (template, parts, pose regression);
    ``Ys`` (N, n, 3) m instances in the template's topology; ``R`` (N, L, 3, 3) part rotations
    (default: per-part Procrustes against the template); ``smoothness`` >= 0 and
    ``identity_weight`` > 0 (InputError otherwise). ``progress``: optional
    ``progress(done, total, what)`` after each instance (done = 1, ..., N; total N). Returns (S, R).
    """
    check_number("shape deformations: smoothness", smoothness, 0.0)
    check_number("shape deformations: identity_weight", identity_weight, 0.0, low_open=True)
    X = model.template_vertices
    F = model.faces
    Ys = np.asarray(Ys, np.float64)
    if Ys.ndim == 2:
        Ys = Ys[None]
    if Ys.shape[1:] != X.shape:
        raise InputError(f"body meshes have {Ys.shape[1]} vertices, the model's template has {len(X)}")
    N, m = len(Ys), len(F)
    if R is None:
        R, _ = part_motions(X, Ys, F, model.face_parts, model.n_parts)
    h = mean_edge_length(X, F)
    ws, eps = smoothness * h * h, identity_weight * h * h
    vh = template_edges(X, F)
    Lap = ws * sp.kron(_smoothness_laplacian(F), sp.eye(3)).tocsr()
    rows = np.repeat(np.arange(3 * m).reshape(m, 3), 3, axis=1).ravel()
    cols = np.tile(np.arange(3 * m).reshape(m, 3), (1, 3)).ravel()
    S = np.empty((N, m, 3, 3))
    for i in range(N):  # one factorization per instance (Q, hence the matrix, depends on its pose)
        Q = model.pose_deformations(R[i])
        u = np.einsum("kab,kjb->kja", Q, vh)                                 # (m, 2, 3)
        v = np.stack([Ys[i, F[:, 1]] - Ys[i, F[:, 0]], Ys[i, F[:, 2]] - Ys[i, F[:, 0]]], axis=1)
        t = np.einsum("kba,kjb->kja", R[i][model.face_parts], v)             # R^T v (m, 2, 3)
        D = np.einsum("kja,kjb->kab", u, u) + eps * np.eye(3)
        A = sp.coo_matrix((D.reshape(-1), (rows, cols)), shape=(3 * m, 3 * m)).tocsr() + Lap
        solve, _ = factorize_spd(A.tocsc(), backend, f"shape deformations (body mesh {i})",
                                 f"smoothness={smoothness:g} / identity_weight={identity_weight:g}, or the "
                                 f"pose model's deformations are degenerate")
        B = np.einsum("kjc,kjr->kcr", u, t) + eps * np.eye(3)                # [k, c, r]
        sol = np.asarray(solve(B.reshape(3 * m, 3))).reshape(m, 3, 3)        # [k, c, r] = S[r, c]
        S[i] = sol.transpose(0, 2, 1)
        if progress:
            progress(i + 1, N, f"S of mesh {i + 2} of {N}" if i + 1 < N else "done")
    return S, R


def learn_shape_model(model: Any, X: np.ndarray | None, F: np.ndarray | None, Ys: np.ndarray,
                      n_components: int = 10, settings: ShapeLearningSettings | None = None,
                      where: str = "body data set",
                      progress: Callable[[int, int, str], None] | None = None) -> tuple[Any, ShapeStats]:
    """Learn the body-shape PCA from registered body meshes and attach it to ``model``.

    ``model``: a ScapeModel with a pose model; ``X`` (n, 3), ``F`` (m, 3): the meshes' template
    (checked against the model's; None skips the check); ``Ys`` (N, n, 3) m: N >= 2 people (the
    same person twice adds nothing). Returns (model with ``shape_mean``/``shape_basis`` and
    ``settings["shape"]``, :class:`ShapeStats`). Raises InputError naming ``where`` (also when a
    learned array is not finite: nothing is attached then). ``progress``: optional
    ``progress(done, total, what)``, done = 0, 1, ..., N + 2: the N meshes' S, the PCA, the
    re-synthesis diagnostics (``what`` names the step then running, "done" at the end).
    """
    t0 = time.perf_counter()
    if settings is not None and not isinstance(settings, ShapeLearningSettings):
        raise InputError(f"{where}: settings must be ShapeLearningSettings, got {type(settings).__name__}")
    Ys = np.asarray(Ys, np.float64)
    if F is not None:
        F = np.asarray(F)
        if F.shape != model.faces.shape or not np.array_equal(F, model.faces):
            raise InputError(f"{where}: faces differ from the model's template (meshes must share its topology)")
    if X is not None and np.asarray(X).shape != model.template_vertices.shape:
        raise InputError(f"{where}: template has {len(X)} vertices, the model's has {model.n_vertices}")
    if Ys.ndim != 3 or Ys.shape[1:] != model.template_vertices.shape:
        raise InputError(f"{where}: body meshes must be (N, {model.n_vertices}, 3), got {Ys.shape}")
    if len(Ys) < 2:
        raise InputError(f"{where}: {len(Ys)} body mesh(es); the shape PCA needs at least 2 people")
    if not np.isfinite(Ys).all():
        raise InputError(f"{where}: body meshes contain NaN or infinite coordinates")
    if isinstance(n_components, (bool, np.bool_)) or not isinstance(n_components, (int, np.integer)) \
            or n_components < 1:
        raise InputError(f"{where}: n_components must be an integer >= 1, got {n_components!r}")
    s = settings or ShapeLearningSettings(n_components=n_components)
    s = replace(s, n_components=n_components)
    check_triangles(model.template_vertices, model.faces, where + " (template)")
    N, m = len(Ys), model.n_faces
    if progress:
        progress(0, N + 2, f"S of mesh 1 of {N}")
    S, R = estimate_shape_deformations(model, Ys, smoothness=s.smoothness, identity_weight=s.identity_weight,
                                       progress=None if progress is None else
                                       (lambda i, n, what: progress(i, N + 2, what if i < n else "PCA")))
    check_learned(where, "shape deformations S", S,
                   f"smoothness={s.smoothness:g} / identity_weight={s.identity_weight:g} make the S solve singular "
                   f"or overflow, the pose model's deformations are extreme, or the meshes have extreme coordinates")
    t1 = time.perf_counter()
    flat = S.reshape(N, m * 9)
    mu = flat.mean(axis=0)
    C = flat - mu
    # thin SVD through the N x N Gram matrix (N << 9m)
    Gm = C @ C.T
    evals, evecs = np.linalg.eigh(Gm)
    order = np.argsort(evals)[::-1]
    evals = np.maximum(evals[order], 0.0)
    evecs = evecs[:, order]
    var = evals / max(N - 1, 1)                              # component variances
    d = int(min(n_components, N - 1))
    if d < n_components:
        log.warning("%s: %d people give at most %d shape components (asked for %d)", where, N, d, n_components)
    total = var.sum()
    sig = np.sqrt(evals[:d])
    U = (evecs[:, :d].T @ C) / np.where(sig > 0, sig, 1.0)[:, None]   # (d, 9m) orthonormal rows
    basis = U * np.sqrt(var[:d])[:, None]                               # unit-variance coefficients
    coeffs = (C @ U.T) / np.where(var[:d] > 0, np.sqrt(var[:d]), 1.0)   # (N, d)
    frac = var[:d] / total if total > 0 else np.zeros(d)
    check_learned(where, "shape PCA (mean and basis)", np.concatenate([mu, basis.ravel()]),
                   "the shape deformations overflow in the PCA")
    t2 = time.perf_counter()
    if progress:
        progress(N + 1, N + 2, "re-synthesis diagnostics")
    # diagnostics: re-synthesis from the estimated S and from its projection
    Sd = (mu + coeffs @ basis).reshape(N, m, 3, 3)
    fit_err = np.empty(N)
    pca_err = np.empty(N)
    for i in range(N):
        for arr, Si in ((fit_err, S[i]), (pca_err, Sd[i])):
            V = model.synthesize(R[i], Si, translation=Ys[i].mean(axis=0) if model.anchor == "mean"
                                 else Ys[i][model.anchor_vertex])
            arr[i] = np.linalg.norm(V - Ys[i], axis=1).mean() * 1e3
    t3 = time.perf_counter()
    if progress:
        progress(N + 2, N + 2, "done")
    stats = ShapeStats(N, d, var, frac, np.cumsum(frac), coeffs, fit_err, pca_err,
                       {"estimate_S": t1 - t0, "pca": t2 - t1, "diagnostics": t3 - t2, "total": t3 - t0})
    info = dict(model.settings)
    info["shape"] = {"learning": {k: getattr(s, k) for k in s.__dataclass_fields__}, **stats.to_dict()}
    out = replace(model.with_shape_model(mu.reshape(m, 9), basis.reshape(d, m, 9)), settings=info)
    log.info("shape model: %d people, %d components (%.1f %% of the variance) in %.1f s", N, d,
             100 * frac.sum(), t3 - t0)
    return out, stats



def project_shape(model: Any, S: np.ndarray) -> np.ndarray:
    """PCA coefficients beta (d,) of per-triangle matrices S (m, 3, 3) (least squares)."""
    B = model.shape_basis.reshape(len(model.shape_basis), -1)
    r = np.asarray(S, np.float64).reshape(-1) - model.shape_mean.reshape(-1)
    return np.linalg.lstsq(B.T, r, rcond=None)[0]
