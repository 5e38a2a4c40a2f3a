"""Non-rigid registration of the template mesh to a scan (Hähnel et al. 2003 / non-rigid ICP family).

The template ``(X0, F)`` is deformed into close alignment with a scan (points, optional
normals) while a set of markers (hand-placed and/or Correlated Correspondence markers,
each a point on the template surface paired with a position on the scan) is aligned.
The output has the template's topology.

Energy (solved for the deformed vertices ``X`` (n, 3) by alternating a local step, the
best rotation ``R_i`` per vertex, and a global sparse linear solve)::

    E(X) = ws * sum_{(i,j) in edges} w_ij ||(x_i - x_j) - (R_i + R_j)/2 (x0_i - x0_j)||^2   (as-rigid-as-possible)
         + sum_i  wd_i ||x_i - t_i||^2                                                  (data: closest scan point,
                                                                                          projected on its tangent plane)
         + wm * sum_k c_k ||sum_a b_ka x_{f_k,a} - z_k||^2                                (markers)

Coarse to fine: ``ws`` starts stiff (the template moves almost rigidly per region, driven by
the markers) and is relaxed level by level, so detail is fitted last. Robustness: a data
pair is kept only where the scan is *under* the vertex (small tangential offset, so no vertex
is pulled across a hole's rim into a void), the normals agree, the distance is within the
level's threshold, and isolated points (outliers) are removed up front; weights are
Geman-McClure in the normal distance. Vertices with no data (holes) are carried by the
ARAP term, i.e. they follow their neighbours smoothly and keep the template's local shape.

The system matrix keeps one sparsity pattern for the whole run, so CHOLMOD (scikit-sparse,
when installed) analyses it once and refactors numerically per ICP iteration; the inner
ARAP iterations of one ICP step reuse one factor (back-substitution only). Without
scikit-sparse, ``scipy.sparse.linalg.splu`` is used.

Shapes: template ``V`` (n, 3) float64 metres, ``F`` (m, 3) int; scan points (p, 3).
Never imports scape_sim; knows nothing about ground truth.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import scipy.sparse as sp

from scape_core.errors import InputError
from scape_core.geometry.mesh import (
    cotangent_edges,
    triangle_areas,
    triangle_stretch,
    vertex_normals,
)
from scape_core.geometry.rigid import similarity_transform
from scape_core.geometry.rotations import nearest_rotation
from scape_core.geometry.sparse import SparseSPD, TripletPattern
from scape_core.parallel import one_blas_thread
from scape_core.registration.anderson import Anderson
from scape_core.registration.config import RegistrationConfig, RegistrationResult
from scape_core.registration.geodesics import mls_rigid_deform
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.prepared import PreparedTemplate, prepared_template
from scape_core.registration.scan_input import PreparedScan, prepare_scan

log = logging.getLogger(__name__)


class ArapSolver:
    """Sparse ARAP + soft constraints; one pattern for every matrix it builds.

    ``smoothing`` random-walk steps average the per-vertex edge covariances before the
    rotations are fitted (see ``ArapPrior.rotation_smoothing``)."""

    def __init__(self, X0: np.ndarray, F: np.ndarray, B: sp.csr_matrix | None, smoothing: int = 0):
        self.X0 = X0
        self.n = n = X0.shape[0]
        self.edges, w = cotangent_edges(X0, F)
        self.w2 = 2.0 * w
        i, j = self.edges[:, 0], self.edges[:, 1]
        E = len(i)
        self.D = sp.csr_matrix((np.r_[np.ones(E), -np.ones(E)], (np.r_[np.arange(E), np.arange(E)], np.r_[i, j])),
                               shape=(E, n))
        self.L = (self.D.T @ sp.diags(self.w2) @ self.D).tocsc()
        self.e0 = X0[i] - X0[j]                      # (E, 3) rest edge vectors
        self.B = B
        self.solver: SparseSPD | None = None
        # incidence (n, E): sums the edge covariances onto both ends in one product
        self.inc = sp.csr_matrix((np.ones(2 * E), (np.r_[i, j], np.r_[np.arange(E), np.arange(E)])), shape=(n, E))
        self.smoothing = int(smoothing)
        if self.smoothing:
            # random walk on the one-ring (self loop included): row-stochastic (n, n)
            A = (self.inc @ self.inc.T).tocsr()
            A.data[:] = 1.0
            self.walk = sp.diags(1.0 / np.asarray(A.sum(1)).ravel()) @ A
        self._K = self._J = None                      # built on first use (_linear_ops)
        self._patterns: dict[str, TripletPattern] = {}    # shared with rescaled copies (same edges)

    def _linear_ops(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """The local step's covariances and the global step's right-hand side are linear in X and
        in R: fold the rest edges and weights into one-ring sparse matrices once.

        K (3n, n): block a is inc diag(w2/2 e0[:, a]) D, so (K X) block a row v, column b is
        sum over v's edges of w2/2 e0[e, a] (X_i - X_j)[b] (vertex v's covariance entry (a, b)).
        J (n, 3n): block b is D^T diag(w2/2 e0[:, b]) |D|, so J applied to R stacked by column b
        gives D^T (w2 * (R_i + R_j) e0 / 2)."""
        g = (0.5 * self.w2)[:, None] * self.e0                        # (E, 3)
        sK = np.array([1.0, -1.0, 1.0, -1.0])[:, None, None]
        sJ = np.array([1.0, 1.0, -1.0, -1.0])[:, None, None]
        vals = g.T[None, :, :]                                        # (1, 3, E)
        pK, pJ = self._op_patterns()
        self._K = pK.matrix(sK * vals)
        self._J = pJ.matrix(sJ * vals)
        return self._K, self._J

    def _op_patterns(self) -> tuple[TripletPattern, TripletPattern]:
        """The triplet patterns of K and J (their positions depend on the edges only): found once and
        shared by :meth:`rescaled` copies and kept through :meth:`scale_edges`."""
        if "K" not in self._patterns:
            n = self.n
            i, j = self.edges[:, 0], self.edges[:, 1]
            E = len(i)
            off = (np.arange(3) * n)[:, None]                         # (3, 1) block offsets
            # per edge and block: K (i, i) +g, (i, j) -g, (j, i) +g, (j, j) -g; J (i, i) +g, (i, j) +g,
            # (j, i) -g, (j, j) -g, J's columns offset by the block
            r4 = np.stack([i, i, j, j])                               # (4, E)
            c4 = np.stack([i, j, i, j])
            self._patterns["K"] = TripletPattern(r4[:, None, :] + off[None], np.broadcast_to(c4[:, None, :], (4, 3, E)),
                                                 (3 * n, n))
            self._patterns["J"] = TripletPattern(np.broadcast_to(r4[:, None, :], (4, 3, E)), c4[:, None, :] + off[None],
                                                 (n, 3 * n))
        return self._patterns["K"], self._patterns["J"]

    def rescaled(self, scale: float) -> "ArapSolver":
        """The same ARAP term with its rest shape scaled by ``scale``: the cotangent weights, the
        Laplacian, the incidence and the random walk do not change with scale and are shared; the
        rest edges scale (the passes of :func:`refine` build the template's term once)."""
        new = copy.copy(self)
        new.X0 = self.X0 * scale
        new.e0 = self.e0 * scale
        new.solver = None
        new._K = new._J = None
        return new

    def scale_edges(self, factor: np.ndarray) -> None:
        """Multiply every edge's ARAP weight by ``factor`` (E,) (in the energy and in the local step)."""
        self.w2 = self.w2 * factor
        if "L" not in self._patterns:                 # D^T diag(w2) D: (i, i) (j, j) +w, (i, j) (j, i) -w
            i, j = self.edges[:, 0], self.edges[:, 1]
            self._patterns["L"] = TripletPattern(np.r_[i, j, i, j], np.r_[i, j, j, i], (self.n, self.n))
        self.L = self._patterns["L"].matrix(np.r_[self.w2, self.w2, -self.w2, -self.w2]).tocsc()
        self._K = self._J = None

    def joint_factors(self, X: np.ndarray, theta0: float, floor: float) -> np.ndarray:
        """(E,) edge-weight factors 1 / (1 + (theta / theta0)^2), at least ``floor``: theta (rad) is
        the angle between the local rotations (rest -> X, :meth:`rotations`) at an edge's two ends,
        large where X bends (a joint) and near 0 along a limb that moved rigidly."""
        R = self.rotations(X)
        i, j = self.edges[:, 0], self.edges[:, 1]
        cos = (np.einsum("eab,eab->e", R[i], R[j]) - 1.0) / 2.0       # (trace(R_i^T R_j) - 1) / 2
        theta = np.arccos(np.clip(cos, -1.0, 1.0))
        return np.maximum(1.0 / (1.0 + (theta / theta0) ** 2), floor)

    def rotations(self, X: np.ndarray) -> np.ndarray:
        """Local step: per-vertex best rotations (n, 3, 3) mapping rest edges onto current edges."""
        n = self.n
        # (n, 9) covariances, entry 3a + b = sum over the edges of w2/2 e0[a] (X_i - X_j)[b]
        K = self._K if self._K is not None else self._linear_ops()[0]
        Sf = (K @ X).reshape(3, n, 3).transpose(1, 0, 2).reshape(n, 9)
        for _ in range(self.smoothing):
            Sf = self.walk @ Sf
        # S = U s V^T -> R = V U^T (det +1), the polar factor of S^T
        return nearest_rotation(Sf.reshape(-1, 3, 3).transpose(0, 2, 1))

    def rhs_arap(self, R: np.ndarray) -> np.ndarray:
        """(n, 3) D^T (w2 * (R_i + R_j) e0 / 2) for rotations R (n, 3, 3)."""
        J = self._J if self._J is not None else self._linear_ops()[1]
        return J @ np.ascontiguousarray(R.transpose(2, 0, 1)).reshape(3 * self.n, 3)


def data_pairs(X: np.ndarray, F: np.ndarray, scan: PreparedScan, max_distance: float, cfg: RegistrationConfig,
               workers: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The data pairs of the mesh ``(X, F)`` on ``scan``: each vertex's closest scan point within
    ``max_distance`` (m), kept when the normals agree (``data.normal_angle_deg``) and the scan is
    under the vertex (tangential offset within ``data.tangential_factor`` x the spacing, at least
    3 mm, or 0.7 x the normal distance); ``workers``: the k-d tree query's threads (default: two or
    more on meshes of 8,000 vertices or more, else one). Returns ok (n,) bool, dn (n,) signed normal distance (m),
    nq (n, 3) the scan normals (oriented against the mesh when the scan had none), p (n, 3) the
    scan points."""
    if workers is None:             # threads pay for themselves on the full template, not on its proxy
        workers = -1 if len(X) >= 8000 else 1
    d, idx = scan.tree.query(X, k=1, workers=workers, distance_upper_bound=max_distance)
    return pairs_from_query(X, F, scan, d, idx, cfg)


def pairs_from_query(X: np.ndarray, F: np.ndarray, scan: PreparedScan, d: np.ndarray, idx: np.ndarray,
                     cfg: RegistrationConfig, Nx: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`data_pairs` from its closest-point query: ``d`` (n,) distances (inf beyond the
    limit) and ``idx`` (n,) scan point ids of X's vertices (``scan.tree.query``); ``Nx`` (n, 3):
    X's vertex normals when the caller has them."""
    P, N, spacing = scan.points, scan.normals, scan.spacing
    cos_max = np.cos(np.radians(cfg.data.normal_angle_deg))
    tang_max = max(cfg.data.tangential_factor * spacing, 0.003)
    if Nx is None:
        Nx = vertex_normals(X, F)
    ok = np.isfinite(d)
    idx_c = np.where(ok, idx, 0)
    p = P[idx_c]
    nq = N[idx_c]
    if not scan.normals_given:
        nq = np.where((np.einsum("ij,ij->i", nq, Nx) < 0)[:, None], -nq, nq)
    diff = X - p
    dn = np.einsum("ij,ij->i", diff, nq)
    tang = np.linalg.norm(diff - dn[:, None] * nq, axis=1)
    cosang = np.einsum("ij,ij->i", nq, Nx)
    ok &= (cosang >= cos_max) & (tang <= np.maximum(tang_max, 0.7 * np.abs(dn)))
    return ok, dn, nq, p


_PAIRS_POOL: tuple[int, ThreadPoolExecutor] | None = None     # (the process that made it, the pool)


def pairs_and_rotations(X: np.ndarray, F: np.ndarray, scan: PreparedScan, max_distance: float,
                        cfg: RegistrationConfig, arap: ArapSolver
                        ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """:func:`data_pairs` of X (n, 3) and ``arap.rotations(X)`` (n, 3, 3): the two halves of an ICP
    iteration that depend only on X. When the machine has two cores or more the closest-point
    query (which releases the GIL) runs in a worker thread while this thread fits the rotations
    and X's vertex normals, and the pairs are made from it here afterwards. The results do not
    depend on the concurrency."""
    global _PAIRS_POOL
    if (os.cpu_count() or 1) < 2:
        return data_pairs(X, F, scan, max_distance, cfg), arap.rotations(X)
    if _PAIRS_POOL is None or _PAIRS_POOL[0] != os.getpid():   # a forked child gets no thread: a new pool
        _PAIRS_POOL = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="scape-data-pairs"))
    fut = _PAIRS_POOL[1].submit(scan.tree.query, X, k=1, workers=1, distance_upper_bound=max_distance)
    R = arap.rotations(X)
    Nx = vertex_normals(X, F)
    d, idx = fut.result()
    return pairs_from_query(X, F, scan, d, idx, cfg, Nx), R


class LevelSolver:
    """The coarse-to-fine solve of one :func:`register` call on a mesh of the template's faces F.

    Holds the ARAP term (``arap``, rebuilt at each level's start for ``arap.rest_shape`` "level",
    its edges scaled by ``edge_factor`` (E,) when the joints are softened), the marker matrix
    ``B`` (k, n) of ``markers`` (the first ``n_fine`` hand markers, the rest coarse), the coarse
    markers' current weight factors ``fade`` (k,) and one sparse factor, refactored per ICP
    iteration (its pattern never changes). :meth:`marker_only` runs the markers-only start,
    :meth:`run_levels` the levels; ``levels`` collects their diagnostics.
    """

    def __init__(self, F: np.ndarray, arap: ArapSolver, B: sp.csr_matrix | None, markers: MarkerPairs | None,
                 n_fine: int, cfg: RegistrationConfig, edge_factor: np.ndarray | None):
        self.F, self.arap, self.B, self.markers = F, arap, B, markers
        self.n_fine, self.cfg, self.edge_factor = n_fine, cfg, edge_factor
        self.k_m = len(markers) if markers is not None else 0
        self.fade = np.ones(self.k_m)
        self.factor: SparseSPD | None = None
        self.total_iterations = 0
        self.levels: list[dict] = []
        # the system ws L + diag(wd) + B^T diag(cw) B keeps one pattern for the whole call: its
        # triplets (L's four per edge, the diagonal, nine per marker) are placed once, every ICP
        # iteration sums its values into it (no sparse sums)
        n = arap.n
        i, j = arap.edges[:, 0], arap.edges[:, 1]
        rows, cols = [i, j, i, j, np.arange(n)], [i, j, j, i, np.arange(n)]
        self._bb = self._bk = np.zeros(0, np.int64)
        if B is not None:                   # marker k: bary_a bary_b at its face's corners (v_a, v_b)
            v = F[markers.faces]                                        # (k, 3)
            k = len(v)
            bb = (markers.bary[:, :, None] * markers.bary[:, None, :]).ravel()
            nz = bb != 0
            rows.append(np.broadcast_to(v[:, :, None], (k, 3, 3)).ravel()[nz])
            cols.append(np.broadcast_to(v[:, None, :], (k, 3, 3)).ravel()[nz])
            self._bb, self._bk = bb[nz], np.repeat(np.arange(k), 9)[nz]
        self.system = TripletPattern(np.concatenate(rows), np.concatenate(cols), (n, n))

    def solve(self, ws: float, wd: np.ndarray, T: np.ndarray, wm: float, X: np.ndarray, inner: int,
              R0: np.ndarray | None = None) -> np.ndarray:
        """``inner`` local/global ARAP iterations from X (n, 3) at stiffness ``ws``, data weights
        wd (n,) toward targets T (n, 3) and marker weight ``wm`` (times each marker's confidence
        and fade); one factorisation. ``R0``: the rotations of X (n, 3, 3) when the caller has them
        (the first inner iteration's local step). Returns the new X (n, 3)."""
        B, markers = self.B, self.markers
        wl = ws * self.arap.w2
        if B is not None:
            cw = wm * markers.weights * self.fade
            wb = self._bb * cw[self._bk]                                # B^T diag(cw) B
            rhs_m = B.T @ (cw[:, None] * markers.targets)
        else:
            wb, rhs_m = np.zeros(0), 0.0
        # (the diagonal stays in the pattern whatever wd is; the matrix is symmetric, so its CSR
        # arrays are its CSC arrays too)
        A = self.system.matrix(np.concatenate([wl, wl, -wl, -wl, wd + 1e-6, wb])).T.tocsc()
        if self.factor is None:
            self.factor = SparseSPD(A)
        else:
            self.factor.refactor(A)
        base = wd[:, None] * T + rhs_m + 1e-6 * X     # tiny pull to the start: SPD even with no data
        for it in range(inner):
            R = R0 if it == 0 and R0 is not None else self.arap.rotations(X)
            X = self.factor.solve(ws * self.arap.rhs_arap(R) + base)
        return X

    def marker_only(self, X: np.ndarray) -> np.ndarray:
        """The markers-only ARAP start (pose), stiff: the first level's stiffness, 10 x its marker
        weight, ``levels.marker_only_iterations`` inner iterations, no data."""
        L = self.cfg.levels
        n = len(X)
        return self.solve(L.stiffness[0], np.zeros(n), np.zeros_like(X), L.marker_weight[0] * 10, X,
                          L.marker_only_iterations)

    def _start_level(self, lev: int, X: np.ndarray) -> float:
        """Set the coarse markers' fade for level ``lev`` (and, for rest shape "level", the ARAP
        term's rest shape to X); returns the level's coarse-marker scale tau (m, 0 = off)."""
        L = self.cfg.levels
        self.fade = np.ones(self.k_m)
        self.fade[self.n_fine:] = L.coarse_marker_fade[min(lev, len(L.coarse_marker_fade) - 1)]
        if self.cfg.arap.rest_shape == "level" and lev > 0:
            # the ARAP rest shape becomes the previous level's fit: each level regularises the
            # *change* it makes, so stiffness never pulls back toward the template's pose
            self.arap = ArapSolver(X, self.F, self.B, self.cfg.arap.rotation_smoothing)
            if self.edge_factor is not None:
                self.arap.scale_edges(self.edge_factor)
            self.factor = None
        return L.coarse_marker_tau[min(lev, len(L.coarse_marker_tau) - 1)]

    def run_level(self, lev: int, X: np.ndarray, scan: PreparedScan,
                  progress: Callable[[str, int, int], None] | None) -> np.ndarray:
        """The ICP iterations of level ``lev`` from X (n, 3): data pairs, robust weights,
        (IRLS) coarse-marker weights, one solve each, Anderson-accelerated when ``levels.anderson``;
        until the largest vertex move is below ``levels.tol``. Appends the level's diagnostics."""
        cfg, L = self.cfg, self.cfg.levels
        ws, wm, dmax = L.stiffness[lev], L.marker_weight[lev], L.max_distance[lev]
        tau = self._start_level(lev, X)
        n_fine = self.n_fine
        moved = np.inf
        it = 0
        acc = np.zeros(len(X), bool)
        res = np.zeros(0)
        accel = Anderson(L.anderson) if L.anderson > 0 else None   # history restarts every level
        for it in range(L.iterations):
            (ok, dn, nq, p), R0 = pairs_and_rotations(X, self.F, scan, dmax, cfg, self.arap)
            T = X - dn[:, None] * nq                              # foot on the scan's tangent plane
            T = (1 - cfg.data.point_to_point) * T + cfg.data.point_to_point * p
            rs = cfg.data.robust_scale
            wd = np.where(ok, rs ** 2 / (rs ** 2 + dn ** 2) ** 1, 0.0)
            if self.k_m > n_fine and tau > 0:
                # IRLS: approximate (CC) markers far from where the fit puts them lose weight
                rm = np.linalg.norm(self.B[n_fine:] @ X - self.markers.targets[n_fine:], axis=1)
                self.fade[n_fine:] = L.coarse_marker_fade[min(lev, len(L.coarse_marker_fade) - 1)] * \
                    tau ** 2 / (tau ** 2 + rm ** 2)
            Xn = self.solve(ws, wd, T, wm, X, L.inner, R0)
            if accel is not None:
                Xn = accel.step(X, Xn)
            moved = float(np.sqrt(((Xn - X) ** 2).sum(1)).max())
            X = Xn
            self.total_iterations += 1
            acc = ok
            res = np.abs(dn[ok])
            if progress:
                progress("register", lev * L.iterations + it + 1, L.n_levels * L.iterations)
            if moved < L.tol:
                break
        self.levels.append({"level": lev, "stiffness": ws, "marker_weight": wm, "max_distance_m": dmax,
                            "iterations": it + 1, "last_move_m": moved, "coverage": float(acc.mean()),
                            "anderson_restarts": accel.restarts if accel is not None else 0,
                            "residual_median_m": float(np.median(res)) if len(res) else float("nan")})
        return X

    def run_levels(self, X: np.ndarray, scan: PreparedScan,
                   progress: Callable[[str, int, int], None] | None = None) -> np.ndarray:
        """Every level of ``levels``, coarse to fine, from X (n, 3); returns the fit (n, 3)."""
        for lev in range(self.cfg.levels.n_levels):
            X = self.run_level(lev, X, scan, progress)
        return X


def merged_markers(markers: MarkerPairs | None, coarse_markers: MarkerPairs | None
                   ) -> tuple[MarkerPairs | None, int]:
    """The hand markers followed by the coarse ones, and how many hand (fine) markers lead.
    Raises :class:`InputError` on non-finite targets."""
    n_fine = len(markers) if markers is not None else 0
    if coarse_markers is not None and len(coarse_markers):
        markers = MarkerPairs.concat(markers, coarse_markers)
    if markers is not None and len(markers) and not np.isfinite(markers.targets).all():
        raise InputError("markers: NaN or infinite target positions")
    return markers, n_fine


def initial_shape(X0: np.ndarray, F: np.ndarray, markers: MarkerPairs | None, B: sp.csr_matrix | None, n_fine: int,
                  initial_vertices: np.ndarray | None, cfg: RegistrationConfig, template: PreparedTemplate
                  ) -> tuple[np.ndarray, float]:
    """The start (n, 3) of a :func:`register` call and the rest shape's scale: ``initial_vertices``
    (scale: the surface-area ratio when ``start.allow_scale``), else a marker similarity (>= 3
    markers), then the geodesic MLS deformation (``start.mls_init``, >= 4 markers), else the
    template."""
    st = cfg.start
    scale = 1.0
    if initial_vertices is not None:
        X = np.asarray(initial_vertices, dtype=np.float64).copy()
        if X.shape != X0.shape:
            raise InputError(f"initial_vertices: shape {X.shape}, expected {X0.shape}")
        if st.allow_scale:
            # the start's size scales the template rest shape: sqrt of the surface-area ratio
            # (a marker similarity would read bent knees as a smaller body)
            scale = float(np.sqrt(triangle_areas(X, F).sum() / triangle_areas(X0, F).sum()))
    elif B is not None and len(markers) >= 3:
        scale, Rg, tg = similarity_transform(B @ X0, markers.targets, markers.weights, st.allow_scale)
        X = scale * X0 @ Rg.T + tg
        if st.mls_init and len(markers) >= 4:
            mls_m = markers
            if not st.mls_coarse and n_fine >= 4:
                mls_m = MarkerPairs(markers.faces[:n_fine], markers.bary[:n_fine], markers.targets[:n_fine],
                                    markers.weights[:n_fine], markers.names[:n_fine])
            if len(mls_m) > n_fine:
                w_mls = mls_m.weights.copy()
                w_mls[:n_fine] *= st.mls_hand_weight
                mls_m = MarkerPairs(mls_m.faces, mls_m.bary, mls_m.targets, w_mls, mls_m.names)
            X = mls_rigid_deform(X0, F, mls_m, scale=scale, h=st.mls_smoothing, template=template)
    else:
        X = X0.copy()
    return X, scale


def arap_term(X0: np.ndarray, F: np.ndarray, X: np.ndarray, B: sp.csr_matrix | None, scale: float,
              cfg: RegistrationConfig, from_fit: bool, initial_distortion: float | None,
              arap_template: "ArapSolver | None") -> tuple[ArapSolver, np.ndarray | None]:
    """The ARAP term of a :func:`register` call and its joint-softening edge factors (E,) or None.

    Rest shape: the template scaled by ``scale`` (``arap_template`` rescaled when it fits), else
    the start X. In a pass started from a fit (``from_fit``) whose distortion (``initial_distortion``
    or measured) is within ``checks.fail_distortion``, the edges are softened where the fit bends
    (``arap.joint_softening_deg``; rotations against the template)."""
    ap = cfg.arap
    n = X0.shape[0]
    # ARAP rest shape: the (scaled) template, so a global scale from the markers is not fought
    if ap.rest_shape == "template" and arap_template is not None and arap_template.n == n \
            and arap_template.smoothing == ap.rotation_smoothing:
        solver_A = arap_template.rescaled(scale)
    else:
        solver_A = ArapSolver(X0 * scale if ap.rest_shape == "template" else X, F, B, ap.rotation_smoothing)
    edge_factor = None
    if from_fit and ap.joint_softening_deg > 0 and \
            (initial_distortion if initial_distortion is not None and np.isfinite(initial_distortion)
             else registration_distortion(X, X0, F)[0]) <= cfg.checks.fail_distortion:
        # the start is a fit: soften the regulariser where it bends. Not from a start already too
        # distorted to pass: its bends are not joints. Rotations against the template: the
        # solver's own when its rest shape is the (scaled) template (a uniform scale leaves the
        # rotations as they are), else the template's
        ref = solver_A if ap.rest_shape == "template" else ArapSolver(X0, F, None, ap.rotation_smoothing)
        edge_factor = ref.joint_factors(X, np.radians(ap.joint_softening_deg), ap.joint_softening_floor)
        solver_A.scale_edges(edge_factor)
    return solver_A, edge_factor


@one_blas_thread               # its worker thread's closest-point queries need the second core
def register(
    template_V: np.ndarray,
    template_F: np.ndarray,
    points: "np.ndarray | PreparedScan",
    normals: np.ndarray | None = None,
    markers: MarkerPairs | None = None,
    config: RegistrationConfig = RegistrationConfig(),
    coarse_markers: MarkerPairs | None = None,
    initial_vertices: np.ndarray | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    initial_distortion: float | None = None,
    template_checked: bool = False,
    arap_template: "ArapSolver | None" = None,
    template: PreparedTemplate | None = None,
    initial_is_fit: bool | None = None,
) -> RegistrationResult:
    """Deform the template onto a scan.

    template_V (n, 3), template_F (m, 3): the template (checked manifold).
    points (p, 3), normals (p, 3) or None (estimated and oriented against the template); or
    points a :class:`PreparedScan` (from :func:`prepare_scan`, then ``normals`` is ignored and
    ``config.scan`` was applied when it was prepared): passes over one scan share its outlier
    test, averaging and search tree.
    initial_distortion: :func:`registration_distortion` of ``initial_vertices`` when the caller
    has it (a previous pass's result), else it is computed for the joint-softening gate.
    template_checked: the caller has run :func:`check_template` on this template already;
    arap_template: the ARAP term of the unscaled template with these ``markers`` (built once by
    :func:`refine` for all its passes; used when ``config.arap.rest_shape`` is "template").
    template: a :class:`PreparedTemplate` of ``(template_V, template_F)`` (its geodesic rows serve
    the MLS start and are kept; else one is built for this call).
    markers: template surface points paired with scan positions (>= 3 for the initial
    similarity alignment; without markers the template must already be roughly aligned).
    initial_vertices (n, 3): start from this instead of the marker-aligned template.
    initial_is_fit: whether ``initial_vertices`` is a previous fit (default: whenever it is
    given). A fit gets no markers-only start and has its joints softened; a start that is not a
    fit (the marker-aligned template carried to another mesh) gets the markers-only start and
    no softening, as the marker-aligned template does.
    coarse_markers: approximate markers (e.g. Correlated Correspondence) that guide the coarse
    levels and fade out (``config.levels.coarse_marker_fade`` per level) so the data decides the
    fine fit. Returns a :class:`RegistrationResult`; ``converged`` is False (with the residual
    recorded) when the final fit is poor.
    """
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    X0 = np.asarray(template_V, dtype=np.float64)
    F = np.asarray(template_F, dtype=np.int64)
    pt = prepared_template(X0, F, template)
    if not template_checked:
        pt.check()
    n = X0.shape[0]
    cfg = config
    markers, n_fine = merged_markers(markers, coarse_markers)

    t0 = time.perf_counter()
    scan = points if isinstance(points, PreparedScan) else prepare_scan(points, normals, cfg)
    times["scan_prep"] = time.perf_counter() - t0

    B = markers.matrix(F, n) if markers is not None and len(markers) else None
    X, scale = initial_shape(X0, F, markers, B, n_fine, initial_vertices, cfg, pt)
    from_fit = initial_vertices is not None if initial_is_fit is None else bool(initial_is_fit)
    solver_A, edge_factor = arap_term(X0, F, X, B, scale, cfg, from_fit, initial_distortion, arap_template)
    run = LevelSolver(F, solver_A, B, markers, n_fine, cfg, edge_factor)
    t0 = time.perf_counter()
    if B is not None and run.k_m >= 3 and cfg.levels.marker_only_iterations > 0 and not from_fit:
        X = run.marker_only(X)
    times["marker_arap"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    X = run.run_levels(X, scan, progress)
    times["icp"] = time.perf_counter() - t0

    # ---- final diagnostics: exact point-to-plane residual of the final mesh
    fit = assess_fit(X, X0, F, scan, markers, cfg)
    converged = not fit["problems"]
    total_it, factor = run.total_iterations, run.factor
    msg = ("converged" if converged else "did not converge: " + "; ".join(fit["problems"])) + \
        f" (median residual {fit['residual_median'] * 1000:.2f} mm, coverage {fit['coverage']:.0%}, {total_it} ICP iterations)"
    times["total"] = time.perf_counter() - t_start
    return RegistrationResult(
        vertices=X, converged=converged, message=msg, iterations=total_it, residual_median=fit["residual_median"],
        residual_p95=fit["residual_p95"], coverage=fit["coverage"], marker_rms=fit["marker_rms"],
        levels=tuple(run.levels) + ({"outliers_removed": scan.n_removed, "scan_spacing_m": scan.spacing,
                                     "n_markers": run.k_m, "factorisations": factor.n_factor if factor else 0,
                                     "softened_edge_share": float((edge_factor < 0.5).mean())
                                     if edge_factor is not None else 0.0},),
        times=times, solver=factor.backend if factor else "", distortion=fit["distortion"],
        stretched_area=fit["stretched_area"])


def assess_fit(X: np.ndarray, X0: np.ndarray, F: np.ndarray, scan: PreparedScan, markers: MarkerPairs | None,
               cfg: RegistrationConfig) -> dict:
    """The end-of-fit diagnostics of :func:`register` for vertices ``X`` (n, 3) of the template
    ``(X0, F)`` on ``scan``: the exact point-to-plane residual of the accepted data pairs (median,
    p95, m; the finest level's pair tests), the coverage, the markers' RMS (m), the distortion
    against the template and the list of ``problems`` that make the fit unconverged
    (``config.checks``)."""
    ok, dn, _, _ = data_pairs(X, F, scan, cfg.levels.max_distance[-1], cfg)
    res = np.abs(dn[ok])
    coverage = float(ok.mean())
    r_med = float(np.median(res)) if len(res) else float("inf")
    r_p95 = float(np.percentile(res, 95)) if len(res) else float("inf")
    k_m = len(markers) if markers is not None else 0
    m_rms = float(np.sqrt(((markers.positions(X, F) - markers.targets) ** 2).sum(1).mean())) if k_m else float("nan")
    chk = cfg.checks
    problems = []
    if not np.isfinite(X).all():
        problems.append("non-finite vertices")
    if r_med > chk.fail_residual:
        problems.append(f"median residual {r_med * 1000:.1f} mm > {chk.fail_residual * 1000:.1f} mm")
    if coverage < chk.fail_coverage:
        problems.append(f"only {coverage:.0%} of vertices near the scan (< {chk.fail_coverage:.0%})")
    distortion, stretched = (registration_distortion(X, X0, F) if np.isfinite(X).all() else (float("inf"), 1.0))
    if distortion > chk.fail_distortion:
        problems.append(f"distortion {distortion:.3f} > {chk.fail_distortion:.3f}: the fit stretches the template far "
                        f"more than good fits do ({stretched:.1%} of its area beyond 1.5x), likely misregistered")
    return {"residual_median": r_med, "residual_p95": r_p95, "coverage": coverage, "marker_rms": m_rms,
            "distortion": distortion, "stretched_area": stretched, "problems": problems}


def registration_distortion(X: np.ndarray, X0: np.ndarray, F: np.ndarray, stretch_limit: float = 1.5
                            ) -> tuple[float, float]:
    """How far a registered mesh X (n, 3) is stretched from the template X0 (n, 3), F (m, 3).

    The template is first scaled to X's surface area (a bigger person is not a distortion); then
    per triangle the principal stretches s1 >= s2 (:func:`scape_core.model.deformation.triangle_stretch`).
    Returns (distortion, stretched): the area-weighted mean of (s1 - 1)^2 + (s2 - 1)^2 (0 for an
    isometry; unitless) and the share of the template's area with s1 > ``stretch_limit``."""
    a0 = triangle_areas(X0, F)
    scale = float(np.sqrt(triangle_areas(X, F).sum() / a0.sum()))
    s = triangle_stretch(X, X0 * scale, F)
    w = a0 / a0.sum()
    return float((w * ((s[:, 0] - 1) ** 2 + (s[:, 1] - 1) ** 2)).sum()), float(w[s[:, 0] > stretch_limit].sum())
