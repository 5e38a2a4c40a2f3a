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
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from scape_core.deformation import triangle_areas, triangle_stretch
from scape_core.io import InputError
from scape_core.rotations import nearest_rotation

log = logging.getLogger(__name__)

MIN_SCAN_POINTS = 100


# ----------------------------------------------------------------------------------- solver
class SparseSPD:
    """Factor a symmetric positive definite sparse matrix; refactor with the same pattern.

    CHOLMOD (scikit-sparse) when importable: symbolic analysis once, numeric refactor per
    call to :meth:`refactor`. Otherwise ``scipy.sparse.linalg.splu``.
    """

    def __init__(self, A: sp.spmatrix, backend: str | None = None):
        self.backend = backend or ("cholmod" if _have_cholmod() else "splu")
        self.n_factor = 0
        self._factor = None
        self.refactor(A)

    def refactor(self, A: sp.spmatrix) -> None:
        A = sp.csc_matrix(A)
        if self.backend == "cholmod":
            from sksparse.cholmod import cholesky

            if self._factor is None:
                self._factor = cholesky(A)
            else:
                self._factor.cholesky_inplace(A)
        else:
            from scipy.sparse.linalg import splu

            self._factor = splu(A, permc_spec="MMD_AT_PLUS_A")
        self.n_factor += 1

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self.backend == "cholmod":
            return self._factor(b)
        return self._factor.solve(b)


_CHOLMOD: bool | None = None


def _have_cholmod() -> bool:
    global _CHOLMOD
    if _CHOLMOD is None:
        try:
            from sksparse.cholmod import cholesky  # noqa: F401

            _CHOLMOD = True
        except Exception:  # pragma: no cover - optional dependency
            _CHOLMOD = False
    return _CHOLMOD


# ----------------------------------------------------------------------------- mesh helpers
def check_template(V: np.ndarray, F: np.ndarray, where: str = "template") -> None:
    """Raise InputError unless (V, F) is a finite, edge-manifold triangle mesh without unused vertices."""
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 4:
        raise InputError(f"{where}: expected (n>=4, 3) vertices, got shape {V.shape}")
    if not np.isfinite(V).all():
        raise InputError(f"{where}: {int((~np.isfinite(V).all(1)).sum())} vertices are NaN or infinite")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
        raise InputError(f"{where}: expected a triangle mesh, got faces of shape {F.shape}")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise InputError(f"{where}: face indices out of range [0, {V.shape[0]})")
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e[:, 0] * np.int64(V.shape[0]) + e[:, 1], return_counts=True)   # 1-D edge keys
    if (counts > 2).any():
        raise InputError(f"{where}: not manifold ({int((counts > 2).sum())} edges shared by more than 2 triangles)")
    used = np.zeros(V.shape[0], bool)
    used[F.ravel()] = True
    if not used.all():
        raise InputError(f"{where}: not a clean mesh ({int((~used).sum())} vertices belong to no triangle)")
    if (np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1) <= 0).any():
        raise InputError(f"{where}: has zero-area triangles")


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    idx = np.asarray(F).ravel()               # each face's normal onto its 3 corners (bincount: no ufunc.at)
    N = np.column_stack([np.bincount(idx, weights=np.repeat(fn[:, d], 3), minlength=len(V)) for d in range(3)])
    nrm = np.linalg.norm(N, axis=1, keepdims=True)
    return N / np.maximum(nrm, 1e-20)


def cotangent_edges(V: np.ndarray, F: np.ndarray, floor: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) and their cotangent weights (E,), clamped below at ``floor``*mean."""
    n = V.shape[0]
    I, J, W = [], [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        u = V[F[:, b]] - V[F[:, a]]
        v = V[F[:, c]] - V[F[:, a]]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-20)
        I.append(F[:, b]); J.append(F[:, c]); W.append(0.5 * cot)  # angle at a weights edge (b, c)
    I = np.concatenate(I); J = np.concatenate(J); W = np.concatenate(W)
    lo, hi = np.minimum(I, J), np.maximum(I, J)
    M = sp.coo_matrix((W, (lo, hi)), shape=(n, n)).tocsr()
    M.sum_duplicates()
    M = M.tocoo()
    edges = np.column_stack([M.row, M.col]).astype(np.int64)
    w = np.asarray(M.data, dtype=np.float64)
    w = np.maximum(w, floor * max(np.abs(w).mean(), 1e-12))
    return edges, w


def mesh_key(V: np.ndarray, F: np.ndarray) -> tuple:
    """A hashable key of a mesh's contents (BLAKE2b of its float64 vertices and int64 faces, and
    their shapes): the per-template memos (geodesics, CC nodes, the proxy, the r-tree) use it."""
    import hashlib

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    return hashlib.blake2b(V.tobytes() + F.tobytes(), digest_size=16).hexdigest(), V.shape, F.shape


_SURFACE_CACHE: dict = {}


def _surface_mesh(V: np.ndarray, F: np.ndarray):
    """A trimesh of ``(V, F)`` memoised on their bytes (the last four): its triangles' r-tree,
    built on the first closest-point query (0.2 s at 25k triangles), is kept with it, so the
    template's and its proxy's are built once for all the scans registered to them."""
    import trimesh

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    key = mesh_key(V, F)
    mesh = _SURFACE_CACHE.get(key)
    if mesh is None:
        mesh = trimesh.Trimesh(V.copy(), F.copy(), process=False)
        if len(_SURFACE_CACHE) >= 4:
            _SURFACE_CACHE.pop(next(iter(_SURFACE_CACHE)))
        _SURFACE_CACHE[key] = mesh
    return mesh


def closest_surface_points(V: np.ndarray, F: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point on the mesh surface for each query point.

    Returns ``face`` (k,) int, ``bary`` (k, 3) barycentric coordinates, ``dist`` (k,) metres.
    """
    import trimesh

    mesh = _surface_mesh(V, F)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, P)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return np.asarray(tri, dtype=np.int64), bary, np.asarray(dist)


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


# ------------------------------------------------------------------------------- markers
@dataclass(frozen=True)
class MarkerPairs:
    """Markers as template surface points paired with scan positions.

    faces (k,) int template triangle; bary (k, 3) barycentric coordinates in it;
    targets (k, 3) scan positions (m); weights (k,) confidence in (0, 1]; names (k,) str.
    """

    faces: np.ndarray
    bary: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return int(len(self.faces))

    def positions(self, V: np.ndarray, F: np.ndarray) -> np.ndarray:
        """(k, 3) marker positions on a mesh with the template's topology."""
        return np.einsum("ka,kad->kd", self.bary, V[F[self.faces]])

    def matrix(self, F: np.ndarray, n: int) -> sp.csr_matrix:
        """(k, n) sparse matrix B with B @ V = positions(V)."""
        k = len(self)
        rows = np.repeat(np.arange(k), 3)
        return sp.csr_matrix((self.bary.ravel(), (rows, F[self.faces].ravel())), shape=(k, n))

    @staticmethod
    def concat(*items: "MarkerPairs") -> "MarkerPairs":
        items = [m for m in items if m is not None and len(m)]
        if not items:
            return MarkerPairs(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), ())
        return MarkerPairs(np.concatenate([m.faces for m in items]), np.concatenate([m.bary for m in items]),
                           np.concatenate([m.targets for m in items]), np.concatenate([m.weights for m in items]),
                           tuple(n for m in items for n in m.names))

    @staticmethod
    def from_vertices(F: np.ndarray, vertex_ids: np.ndarray, targets: np.ndarray,
                      weights: np.ndarray | None = None, names: tuple[str, ...] | None = None) -> "MarkerPairs":
        """Markers on template vertices (e.g. Correlated Correspondence output)."""
        vertex_ids = np.asarray(vertex_ids, dtype=np.int64)
        # a face containing each vertex, with the barycentric weight on that corner
        n = int(F.max()) + 1
        face_of = np.full(n, -1, np.int64)
        corner_of = np.zeros(n, np.int64)
        for a in (2, 1, 0):
            face_of[F[:, a]] = np.arange(len(F))
            corner_of[F[:, a]] = a
        faces = face_of[vertex_ids]
        bary = np.zeros((len(vertex_ids), 3))
        bary[np.arange(len(vertex_ids)), corner_of[vertex_ids]] = 1.0
        w = np.ones(len(vertex_ids)) if weights is None else np.asarray(weights, float)
        nm = names if names is not None else tuple(f"cc_{int(v)}" for v in vertex_ids)
        return MarkerPairs(faces, bary, np.asarray(targets, float).reshape(-1, 3), w, tuple(nm))


def bind_markers(V: np.ndarray, F: np.ndarray, template_markers: dict[str, Any], scan_markers: dict[str, Any],
                 where: str = "scan markers") -> MarkerPairs:
    """Pair named template markers (positions on/near the template) with the scan's markers of the same name.

    Every scan marker must name a template marker (InputError otherwise); template markers
    the scan lacks are ignored. Template positions are snapped to the closest surface point.
    """
    unknown = sorted(set(scan_markers) - set(template_markers))
    if unknown:
        raise InputError(f"{where}: marker(s) {', '.join(unknown)} not among the template markers "
                         f"({', '.join(sorted(template_markers))})")
    names = tuple(n for n in template_markers if n in scan_markers)
    if not names:
        return MarkerPairs.concat()
    tp = np.array([np.asarray(template_markers[n], float) for n in names])
    sp_ = np.array([np.asarray(scan_markers[n], float) for n in names])
    if not (np.isfinite(tp).all() and np.isfinite(sp_).all()):
        raise InputError(f"{where}: NaN or infinite marker coordinates")
    face, bary, _ = closest_surface_points(V, F, tp)
    return MarkerPairs(face, bary, sp_, np.ones(len(names)), names)


# ------------------------------------------------------------------------------- scan prep
def remove_outliers(points: np.ndarray, k: int = 8, ratio: float = 4.0) -> np.ndarray:
    """Boolean (p,) mask of inliers: mean distance to the k nearest neighbours within
    ``ratio`` x the median of that statistic (isolated returns and small floating clusters fail)."""
    # sliding-midpoint tree: builds ~3x faster and answers these exact queries faster on scans
    tree = cKDTree(points, balanced_tree=False)
    d, _ = tree.query(points, k=k + 1, workers=-1)
    md = d[:, 1:].mean(1)
    return md <= ratio * np.median(md)


@dataclass(frozen=True)
class PreparedScan:
    """A scan ready for :func:`register` (see :func:`prepare_scan`): points (p, 3) m after the
    outlier test and voxel averaging, normals (p, 3) unit (estimated when not given:
    ``normals_given`` False, then oriented against the fit), the closest-point tree, the median
    point spacing (m) and how many points the outlier test dropped."""

    points: np.ndarray
    normals: np.ndarray
    normals_given: bool
    tree: cKDTree
    spacing: float
    n_removed: int


def prepare_scan(points: np.ndarray, normals: np.ndarray | None,
                 config: "RegistrationConfig | None" = None) -> PreparedScan:
    """Validate a scan and apply ``config.remove_outliers`` and ``config.voxel`` once, build its
    search tree: what every :func:`register` pass over the scan needs."""
    cfg = config if config is not None else RegistrationConfig()
    P, N = validate_scan(points, normals)
    n_in = len(P)
    if cfg.remove_outliers:
        keep = remove_outliers(P)
        P = P[keep]
        N = N[keep] if N is not None else None
    n_removed = int(n_in - len(P))
    if cfg.voxel > 0:
        from scape_core.correspondence import voxel_downsample

        P, N = voxel_downsample(P, N, cfg.voxel)
    normals_given = N is not None
    if N is None:
        N = estimate_normals(P)
    # sliding-midpoint tree without compact nodes: the same (exact) neighbours, ~4x faster to build
    # and ~35 % faster per closest-point query than the default balanced tree on a scan
    tree = cKDTree(P, balanced_tree=False, compact_nodes=False)
    dnn, _ = tree.query(P[:: max(1, len(P) // 5000)], k=2, workers=-1)
    return PreparedScan(P, N, normals_given, tree, float(np.median(dnn[:, 1])), n_removed)


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unoriented unit normals by local PCA (open3d); orientation is fixed later against the template."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
    return np.asarray(pc.normals).copy()


def validate_scan(points: np.ndarray, normals: np.ndarray | None, where: str = "scan",
                  min_points: int = MIN_SCAN_POINTS) -> tuple[np.ndarray, np.ndarray | None]:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{where}: expected (p, 3) points, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise InputError(f"{where}: {int((~np.isfinite(P).all(1)).sum())} points are NaN or infinite")
    if P.shape[0] < min_points:
        raise InputError(f"{where}: only {P.shape[0]} points, need at least {min_points}")
    N = None
    if normals is not None:
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != P.shape:
            raise InputError(f"{where}: normals shape {N.shape} does not match points {P.shape}")
        if not np.isfinite(N).all():
            raise InputError(f"{where}: {int((~np.isfinite(N).all(1)).sum())} normals are NaN or infinite")
        nrm = np.linalg.norm(N, axis=1, keepdims=True)
        if (nrm < 1e-9).any():
            raise InputError(f"{where}: {int((nrm < 1e-9).sum())} zero-length normals")
        N = N / nrm
    return P, N


# ------------------------------------------------------------------------------- initial guess
def mesh_graph(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """(n, n) symmetric sparse matrix of edge lengths (for Dijkstra geodesics)."""
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    n = V.shape[0]
    key = np.unique(e[:, 0] * np.int64(n) + e[:, 1])          # 1-D keys: the rows of unique(axis=0), same order
    e = np.column_stack([key // n, key % n])
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    n = V.shape[0]
    G = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return G.tocsr()


def geodesic_from(V: np.ndarray, F: np.ndarray, sources: np.ndarray, limit: float = np.inf) -> np.ndarray:
    """(k, n) approximate geodesic distances (shortest edge paths) from vertex ``sources`` (k,)."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(mesh_graph(V, F), directed=False, indices=np.asarray(sources), limit=limit)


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


def mls_rigid_deform(X0: np.ndarray, F: np.ndarray, markers: "MarkerPairs", power: float = 3.0,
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


# ------------------------------------------------------------------------------- config / result
REST_SHAPES = ("template", "init", "level")


@dataclass(frozen=True)
class RegistrationConfig:
    """Knobs of :func:`register`. Lengths in metres; one entry per level in the tuples.

    stiffness        ARAP weight per level (coarse -> fine), relative to a data weight of 1
    marker_weight    marker weight per level (multiplies each marker's confidence: 1 for a hand
                     click, ``cc_weight`` x the CC confidence for a Correlated Correspondence
                     marker). Constant 30 by default: the clicks hold through the fine levels (with
                     a schedule fading to 0.1 the fit ended 15 mm from exact elbow clicks on
                     average, up to 39; docs/registration.md, "Twenty-first session")
    cc_weight        :func:`register_scan` only: the CC markers' confidences are scaled by this
    max_distance     data pairs further than this are rejected, per level
    iterations       ICP iterations per level (early exit when the largest vertex move < tol)
    marker_only_iterations  ARAP iterations driven by markers alone before any data is used
    inner            ARAP local/global iterations per ICP iteration (one factorisation)
    normal_angle_deg reject pairs whose normals differ by more than this
    tangential_factor  reject pairs whose tangential offset exceeds this x the scan spacing
                     (the nearest scan point is beside, not under, the vertex: a hole)
    robust_scale     Geman-McClure scale (m) on the normal distance
    point_to_point   blend of point-to-point into the point-to-plane target (0 = pure plane)
    tol              convergence: largest vertex move (m) within a level
    fail_residual    the run fails (converged=False) when the median data residual exceeds this (m)
    fail_coverage    ... or when fewer than this fraction of vertices have data at the end
    fail_distortion  ... or when the fit's distortion (:func:`registration_distortion`: area-weighted
                     mean of (s1 - 1)^2 + (s2 - 1)^2 over the triangles' principal stretches against
                     the template at the fit's size) exceeds this. The surface can fit while a limb
                     is misplaced (a squat registered 85 mm from the truth with a 0.4 mm residual);
                     such fits stretch the template far more than good fits do. 0.07 separates them
                     on the benchmark's 24 noise-free scans since the joints are softened further
                     (twenty-sixth session): registrations within 10 mm of the truth come to
                     0.005-0.064 (twenty-seventh session's passes), the squat (40 mm) and
                     random_013 (19 mm) to 0.103 and 0.105; random_006 (13.3 mm, 0.057) passes.
                     A symptom test tied to this regulariser: real skin stretches too (the anny
                     ground truth beyond 0.07 in some extreme poses, 0.185 with the arms raised
                     straight), and a fit that reproduced such stretch would be flagged
                     (docs/registration.md, "Flagging a misregistration", "Softer joints")
    allow_scale      the initial marker alignment may scale the template
    mls_init         start from a geodesic moving-least-squares rigid deformation by the markers
    rest_shape       the ARAP rest shape: "template" (the scaled template), "init" (the marker-driven
                     start, held through all levels) or "level" (the start of each level: each level
                     regularises only the change it makes)
    coarse_marker_fade  per-level factor on the coarse (CC) markers' weights
    coarse_marker_tau   per-level Geman-McClure scale (m) on the coarse markers' residuals (0 = off)
    mls_smoothing    MLS weights are 1 / (geodesic + this)^3 (m)
    mls_coarse       the MLS start uses the coarse (CC) markers too (else the hand markers only)
    mls_hand_weight  weight of the (fine) hand markers relative to the coarse ones in the MLS start
    voxel            the scan is averaged on this voxel grid first (0 = off): less noise, faster search
    remove_outliers  drop isolated scan points first
    stiff_passes     :func:`register_scan` only: after the first pass, this many stiff passes from
                     the fit, hand markers only (CC markers off): one level at ``stiff_stiffness``
                     (clicks at the first level's ``marker_weight``) with data pairs within
                     ``stiff_max_distance``, ``stiff_iterations`` ICP
                     iterations, Anderson-accelerated (``refine_anderson``). Each starts from the
                     last fit, so its joints are softened afresh (``joint_softening_deg``); what
                     they fix is whole limbs placed or twisted wrong, which the plain stiff ICP
                     moves only slowly (docs/registration.md, "Accelerated stiff passes"). All
                     but the last ``fine_stiff_passes`` run on the template's decimated proxy
                     (``coarse_vertices``): 16 passes, 14 of them on the proxy, for about the
                     cost of 7 on the full template
    coarse_vertices  the stiff passes run on the template decimated to about this many vertices
                     (:mod:`scape_core.proxy`), their stiffness ``stiff_stiffness`` times the
                     proxy's share of the template's vertices (the data term sums over vertices,
                     the ARAP term does not grow with resolution); the fit is carried back to the
                     full template after them. 0, or a template with fewer than twice as many
                     vertices: on the full template (docs/registration.md, "Stiff passes on a
                     proxy")
    fine_stiff_passes  with a proxy, the last this many of the stiff passes run on the full
                     template (the proxy's fit is coarse where the surface curves most)
    refine_passes    :func:`register_scan` only: then run the whole schedule this many more
                     times from the fit, hand markers only, Anderson-accelerated; 1 by default
                     (about 1 s each)
    anderson         Anderson acceleration depth of the ICP iterations of a :func:`register` call
                     (0 = plain iterations; the history restarts at every level)
    refine_anderson  the depth :func:`register_scan` uses in its stiff and refining passes
    joint_softening_deg  in a pass started from a fit (``initial_vertices``: the refining passes),
                     each ARAP edge's weight is divided by 1 + (theta / this)^2, theta the angle
                     between the fit's local rotations (against the template) at the edge's two
                     ends: where the fit bends (the joints) the skin may stretch and shear as the
                     truth's does, the limbs between stay stiff; not when the start's own
                     distortion exceeds ``fail_distortion`` (0 = off; docs/registration.md,
                     "Joint-softened refining passes"). 1.5 deg with the floor 0.02 since the
                     twenty-sixth session (3 deg and 0.1 before): the truth stretches its skin
                     up to 3.7x at the shoulders (95th percentile, arms raised), and a fit that
                     may do the same holds 4.1 mm from the truth against 5.2 ("Softer joints")
    joint_softening_floor  ... but never below this fraction of the edge's weight
    rotation_smoothing  the ARAP local step fits each vertex's rotation to its edge covariance
                     averaged over this many random-walk steps on the mesh (about sqrt(steps)
                     rings): limb-sized rigidity, and rotations that travel further per
                     iteration (0 = the classic one-ring ARAP)
    """

    stiffness: tuple[float, ...] = (10.0, 3.0, 1.0, 0.3, 0.1)
    marker_weight: tuple[float, ...] = (30.0, 30.0, 30.0, 30.0, 30.0)
    cc_weight: float = 0.3
    max_distance: tuple[float, ...] = (0.08, 0.04, 0.02, 0.015, 0.01)
    iterations: int = 4
    marker_only_iterations: int = 8
    inner: int = 1
    normal_angle_deg: float = 60.0
    tangential_factor: float = 3.0
    robust_scale: float = 0.01
    point_to_point: float = 0.1
    tol: float = 2e-4
    fail_residual: float = 0.005
    fail_coverage: float = 0.3
    fail_distortion: float = 0.07
    allow_scale: bool = True
    remove_outliers: bool = True
    mls_init: bool = True
    rest_shape: str = "template"
    coarse_marker_fade: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05, 0.0)
    coarse_marker_tau: tuple[float, ...] = (0.0, 0.03, 0.02, 0.015, 0.01)
    mls_smoothing: float = 0.02
    mls_coarse: bool = True
    mls_hand_weight: float = 1.0
    voxel: float = 0.003
    refine_passes: int = 1
    rotation_smoothing: int = 8
    joint_softening_deg: float = 1.5
    joint_softening_floor: float = 0.02
    anderson: int = 0
    stiff_passes: int = 16
    coarse_vertices: int = 3000
    fine_stiff_passes: int = 2
    stiff_stiffness: float = 10.0
    stiff_max_distance: float = 0.04
    stiff_iterations: int = 12
    refine_anderson: int = 5

    def __post_init__(self):
        L = len(self.stiffness)
        if L == 0 or len(self.marker_weight) != L or len(self.max_distance) != L:
            raise InputError("registration config: stiffness, marker_weight and max_distance need one entry per level")
        if min(self.stiffness) <= 0 or min(self.max_distance) <= 0 or min(self.marker_weight) < 0:
            raise InputError("registration config: stiffness and max_distance must be > 0, marker_weight >= 0")
        if not self.cc_weight >= 0:
            raise InputError(f"registration config: cc_weight {self.cc_weight}, expected >= 0")
        if not self.fail_distortion > 0:
            raise InputError(f"registration config: fail_distortion {self.fail_distortion}, expected > 0 "
                             "(a large value switches the test off)")
        if self.refine_passes < 0:
            raise InputError(f"registration config: refine_passes {self.refine_passes}, expected >= 0")
        if self.stiff_passes < 0 or self.fine_stiff_passes < 0:
            raise InputError(f"registration config: stiff_passes {self.stiff_passes} / fine_stiff_passes "
                             f"{self.fine_stiff_passes}, expected >= 0")
        if self.coarse_vertices != 0 and self.coarse_vertices < 100:
            raise InputError(f"registration config: coarse_vertices {self.coarse_vertices}, expected 0 (off) or >= 100")
        if not (self.stiff_stiffness > 0 and self.stiff_max_distance > 0):
            raise InputError(f"registration config: stiff_stiffness {self.stiff_stiffness} and stiff_max_distance "
                             f"{self.stiff_max_distance}, expected > 0")
        if self.stiff_iterations < 1:
            raise InputError(f"registration config: stiff_iterations {self.stiff_iterations}, expected >= 1")
        if self.anderson < 0 or self.refine_anderson < 0:
            raise InputError(f"registration config: anderson {self.anderson} / refine_anderson {self.refine_anderson}, "
                             "expected >= 0 (0 = off)")
        if not self.joint_softening_deg >= 0:
            raise InputError(f"registration config: joint_softening_deg {self.joint_softening_deg}, expected >= 0 (0 = off)")
        if not 0 < self.joint_softening_floor <= 1:
            raise InputError(f"registration config: joint_softening_floor {self.joint_softening_floor}, expected in (0, 1]")
        if self.rotation_smoothing < 0:
            raise InputError(f"registration config: rotation_smoothing {self.rotation_smoothing}, expected >= 0")
        if self.iterations < 1 or self.inner < 1:
            raise InputError("registration config: iterations and inner must be >= 1")
        if self.rest_shape not in REST_SHAPES:
            raise InputError(f"registration config: rest_shape {self.rest_shape!r}, expected one of {', '.join(REST_SHAPES)}")


@dataclass(frozen=True)
class RegistrationResult:
    """Output of :func:`register`.

    vertices (n, 3) the deformed template (the template's topology); converged; message;
    residual_median / residual_p95 (m): |normal distance| of the accepted data pairs at the end;
    coverage: fraction of vertices with an accepted data pair at the end; marker_rms (m);
    distortion: :func:`registration_distortion` of the result (unitless; nan when not measured);
    stretched_area: the share of the template's area stretched beyond 1.5x;
    levels: per-level diagnostics; times (s); iterations (total ICP iterations).
    """

    vertices: np.ndarray
    converged: bool
    message: str
    iterations: int
    residual_median: float
    residual_p95: float
    coverage: float
    marker_rms: float
    levels: tuple[dict, ...] = ()
    times: dict = field(default_factory=dict)
    solver: str = ""
    distortion: float = float("nan")
    stretched_area: float = float("nan")

    def diagnostics(self) -> dict:
        """JSON-able summary (no arrays)."""
        return {
            "converged": self.converged, "message": self.message, "iterations": self.iterations,
            "residual_median_m": self.residual_median, "residual_p95_m": self.residual_p95,
            "coverage": self.coverage, "marker_rms_m": self.marker_rms, "distortion": self.distortion,
            "stretched_area": self.stretched_area, "levels": list(self.levels),
            "times_s": dict(self.times), "solver": self.solver, "n_vertices": int(len(self.vertices)),
        }


# ------------------------------------------------------------------------------- the solver core
class Anderson:
    """Anderson acceleration of a fixed-point iteration x <- G(x) (Walker & Ni 2011, type II; as
    Peng et al. 2018 use it for local-global geometry solvers), with a restart safeguard.

    ``step(x, g)`` takes the current iterate x and its plain update g = G(x) (arrays of one shape)
    and returns the next iterate: g minus the combination of the last ``depth`` update differences
    that best cancels the residual f = g - x (a small least-squares problem). When a residual
    grows more than ``restart`` times (squared norm) over the previous one the history is dropped
    and the plain update g is taken, so a step that the extrapolation spoilt costs one iteration.
    """

    def __init__(self, depth: int, restart: float = 4.0):
        if depth < 1:
            raise ValueError(f"Anderson depth {depth}, expected >= 1")
        self.depth = int(depth)
        self.restart = float(restart)
        self.hist: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.restarts = 0

    def step(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        gv = np.array(g, dtype=np.float64).ravel()
        f = gv - np.asarray(x, dtype=np.float64).ravel()
        fn = float(f @ f)
        if not np.isfinite(fn):                     # nothing to extrapolate from
            self.hist.clear()
            return np.asarray(g)
        if self.hist and fn > self.restart * self.hist[-1][2]:
            self.hist.clear()
            self.restarts += 1
        self.hist.append((gv, f, fn))
        if len(self.hist) > self.depth + 1:
            self.hist.pop(0)
        if len(self.hist) < 2:
            return np.asarray(g)
        dF = np.stack([b[1] - a[1] for a, b in zip(self.hist[:-1], self.hist[1:])], 1)    # (d, m)
        dG = np.stack([b[0] - a[0] for a, b in zip(self.hist[:-1], self.hist[1:])], 1)
        gamma = np.linalg.lstsq(dF, f, rcond=None)[0]
        return (gv - dG @ gamma).reshape(np.shape(g))


class _ARAP:
    """Sparse ARAP + soft constraints; one pattern for every matrix it builds.

    ``smoothing`` random-walk steps average the per-vertex edge covariances before the
    rotations are fitted (see ``RegistrationConfig.rotation_smoothing``)."""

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
        self.BtB = (B.T @ B).tocsc() if B is not None and B.shape[0] else sp.csc_matrix((n, n))
        self.eye = sp.identity(n, format="csc")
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

    def _linear_ops(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """The local step's covariances and the global step's right-hand side are linear in X and
        in R: fold the rest edges and weights into one-ring sparse matrices once.

        K (3n, n): block a is inc diag(w2/2 e0[:, a]) D, so (K X) block a row v, column b is
        sum over v's edges of w2/2 e0[e, a] (X_i - X_j)[b] (vertex v's covariance entry (a, b)).
        J (n, 3n): block b is D^T diag(w2/2 e0[:, b]) |D|, so J applied to R stacked by column b
        gives D^T (w2 * (R_i + R_j) e0 / 2)."""
        n = self.n
        i, j = self.edges[:, 0], self.edges[:, 1]
        g = (0.5 * self.w2)[:, None] * self.e0                        # (E, 3)
        off = (np.arange(3) * n)[:, None]                             # (3, 1) block offsets
        # per edge and block: K (i, i) +g, (i, j) -g, (j, i) +g, (j, j) -g; J (i, i) +g, (i, j) +g,
        # (j, i) -g, (j, j) -g, J's columns offset by the block
        r4 = np.stack([i, i, j, j])                                   # (4, E)
        c4 = np.stack([i, j, i, j])
        sK = np.array([1.0, -1.0, 1.0, -1.0])[:, None, None]
        sJ = np.array([1.0, 1.0, -1.0, -1.0])[:, None, None]
        vals = g.T[None, :, :]                                        # (1, 3, E)
        self._K = sp.csr_matrix(((sK * vals).ravel(), ((r4[:, None, :] + off[None]).ravel(),
                                                       np.broadcast_to(c4[:, None, :], (4, 3, len(i))).ravel())),
                                shape=(3 * n, n))
        self._J = sp.csr_matrix(((sJ * vals).ravel(), (np.broadcast_to(r4[:, None, :], (4, 3, len(i))).ravel(),
                                                       (c4[:, None, :] + off[None]).ravel())),
                                shape=(n, 3 * n))
        return self._K, self._J

    def rescaled(self, scale: float) -> "_ARAP":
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
        self.L = (self.D.T @ sp.diags(self.w2) @ self.D).tocsc()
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

    def matrix(self, ws: float, wd: np.ndarray, wm: np.ndarray | float, Bw: sp.spmatrix | None) -> sp.csc_matrix:
        # identity * 0 keeps the diagonal in the pattern whatever wd is
        A = ws * self.L + sp.diags(wd + 1e-6) + (Bw if Bw is not None else 0 * self.BtB) + 0.0 * self.eye
        return sp.csc_matrix(A)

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
    arap_template: "_ARAP | None" = None,
) -> RegistrationResult:
    """Deform the template onto a scan.

    template_V (n, 3), template_F (m, 3): the template (checked manifold).
    points (p, 3), normals (p, 3) or None (estimated and oriented against the template); or
    points a :class:`PreparedScan` (from :func:`prepare_scan`, then ``normals`` is ignored and
    ``config.remove_outliers`` / ``voxel`` were applied when it was prepared): passes over one
    scan share its outlier test, averaging and search tree.
    initial_distortion: :func:`registration_distortion` of ``initial_vertices`` when the caller
    has it (a previous pass's result), else it is computed for the joint-softening gate.
    template_checked: the caller has run :func:`check_template` on this template already;
    arap_template: the ARAP term of the unscaled template with these ``markers`` (built once by
    :func:`refine` for all its passes; used when ``config.rest_shape`` is "template").
    markers: template surface points paired with scan positions (>= 3 for the initial
    similarity alignment; without markers the template must already be roughly aligned).
    initial_vertices (n, 3): start from this instead of the marker-aligned template.
    coarse_markers: approximate markers (e.g. Correlated Correspondence) that guide the coarse
    levels and fade out (``config.coarse_marker_fade`` per level) so the data decides the fine fit.
    Returns a :class:`RegistrationResult`; ``converged`` is False (with the residual
    recorded) when the final fit is poor.
    """
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    X0 = np.asarray(template_V, dtype=np.float64)
    F = np.asarray(template_F, dtype=np.int64)
    if not template_checked:
        check_template(X0, F)
    n = X0.shape[0]
    cfg = config
    n_fine = len(markers) if markers is not None else 0
    if coarse_markers is not None and len(coarse_markers):
        markers = MarkerPairs.concat(markers, coarse_markers)
    if markers is not None and len(markers) and not np.isfinite(markers.targets).all():
        raise InputError("markers: NaN or infinite target positions")

    t0 = time.perf_counter()
    scan = points if isinstance(points, PreparedScan) else prepare_scan(points, normals, cfg)
    P, N, tree, spacing = scan.points, scan.normals, scan.tree, scan.spacing
    normals_given, n_removed = scan.normals_given, scan.n_removed
    times["scan_prep"] = time.perf_counter() - t0

    # ---- initial alignment from markers (similarity)
    B = markers.matrix(F, n) if markers is not None and len(markers) else None
    scale = 1.0
    if initial_vertices is not None:
        X = np.asarray(initial_vertices, dtype=np.float64).copy()
        if X.shape != X0.shape:
            raise InputError(f"initial_vertices: shape {X.shape}, expected {X0.shape}")
        if cfg.allow_scale:
            # the start's size scales the template rest shape: sqrt of the surface-area ratio
            # (a marker similarity would read bent knees as a smaller body)
            scale = float(np.sqrt(triangle_areas(X, F).sum() / triangle_areas(X0, F).sum()))
    elif B is not None and len(markers) >= 3:
        scale, Rg, tg = similarity_transform(B @ X0, markers.targets, markers.weights, cfg.allow_scale)
        X = scale * X0 @ Rg.T + tg
        if cfg.mls_init and len(markers) >= 4:
            mls_m = markers
            if not cfg.mls_coarse and n_fine >= 4:
                mls_m = MarkerPairs(markers.faces[:n_fine], markers.bary[:n_fine], markers.targets[:n_fine],
                                    markers.weights[:n_fine], markers.names[:n_fine])
            if len(mls_m) > n_fine:
                w_mls = mls_m.weights.copy()
                w_mls[:n_fine] *= cfg.mls_hand_weight
                mls_m = MarkerPairs(mls_m.faces, mls_m.bary, mls_m.targets, w_mls, mls_m.names)
            X = mls_rigid_deform(X0, F, mls_m, scale=scale, h=cfg.mls_smoothing)
    else:
        X = X0.copy()
    # ARAP rest shape: the (scaled) template, so a global scale from the markers is not fought
    if cfg.rest_shape == "template" and arap_template is not None and arap_template.n == n \
            and arap_template.smoothing == cfg.rotation_smoothing:
        solver_A = arap_template.rescaled(scale)
    else:
        solver_A = _ARAP(X0 * scale if cfg.rest_shape == "template" else X, F, B, cfg.rotation_smoothing)
    edge_factor = None
    if initial_vertices is not None and cfg.joint_softening_deg > 0 and \
            (initial_distortion if initial_distortion is not None and np.isfinite(initial_distortion)
             else registration_distortion(X, X0, F)[0]) <= cfg.fail_distortion:
        # the start is a fit: soften the regulariser where it bends (rotations against the
        # template). Not from a start already too distorted to pass: its bends are not joints
        # rotations against the template: the solver's own when its rest shape is the (scaled)
        # template (a uniform scale leaves the rotations as they are), else the template's
        ref = solver_A if cfg.rest_shape == "template" else _ARAP(X0, F, None, cfg.rotation_smoothing)
        edge_factor = ref.joint_factors(X, np.radians(cfg.joint_softening_deg), cfg.joint_softening_floor)
        solver_A.scale_edges(edge_factor)
    k_m = len(markers) if markers is not None else 0

    def solve_level(ws: float, wd: np.ndarray, T: np.ndarray, wm: float, X: np.ndarray, inner: int,
                     factor: SparseSPD | None) -> tuple[np.ndarray, SparseSPD]:
        if B is not None:
            cw = wm * markers.weights * fade_vec
            Bw = (B.T @ sp.diags(cw) @ B)
            rhs_m = B.T @ (cw[:, None] * markers.targets)
        else:
            Bw, rhs_m = None, 0.0
        A = solver_A.matrix(ws, wd, wm, Bw)
        if factor is None:
            factor = SparseSPD(A)
        else:
            factor.refactor(A)
        base = wd[:, None] * T + rhs_m + 1e-6 * X     # tiny pull to the start: SPD even with no data
        for _ in range(inner):
            R = solver_A.rotations(X)
            X = factor.solve(ws * solver_A.rhs_arap(R) + base)
        return X, factor

    factor: SparseSPD | None = None
    fade_vec = np.ones(k_m)
    levels: list[dict] = []
    t0 = time.perf_counter()
    # ---- marker-only ARAP (pose), stiff
    if B is not None and k_m >= 3 and cfg.marker_only_iterations > 0 and initial_vertices is None:
        wd = np.zeros(n)
        X, factor = solve_level(cfg.stiffness[0], wd, np.zeros_like(X), cfg.marker_weight[0] * 10, X,
                                 cfg.marker_only_iterations, factor)
    times["marker_arap"] = time.perf_counter() - t0

    # ---- coarse-to-fine ICP
    t0 = time.perf_counter()
    cos_max = np.cos(np.radians(cfg.normal_angle_deg))
    tang_max = max(cfg.tangential_factor * spacing, 0.003)
    total_it = 0
    acc = np.zeros(n, bool)
    res = np.zeros(0)
    n_levels = len(cfg.stiffness)
    for lev, (ws, wm, dmax) in enumerate(zip(cfg.stiffness, cfg.marker_weight, cfg.max_distance)):
        fade_vec = np.ones(k_m)
        fade_vec[n_fine:] = cfg.coarse_marker_fade[min(lev, len(cfg.coarse_marker_fade) - 1)]
        tau = cfg.coarse_marker_tau[min(lev, len(cfg.coarse_marker_tau) - 1)]
        if cfg.rest_shape == "level" and lev > 0:
            # the ARAP rest shape becomes the previous level's fit: each level regularises the
            # *change* it makes, so stiffness never pulls back toward the template's pose
            solver_A = _ARAP(X, F, B, cfg.rotation_smoothing)
            if edge_factor is not None:
                solver_A.scale_edges(edge_factor)
            factor = None
        moved = np.inf
        it = 0
        accel = Anderson(cfg.anderson) if cfg.anderson > 0 else None   # history restarts every level
        for it in range(cfg.iterations):
            Nx = vertex_normals(X, F)
            d, idx = tree.query(X, k=1, workers=-1, distance_upper_bound=dmax)
            ok = np.isfinite(d)
            idx_c = np.where(ok, idx, 0)
            p = P[idx_c]
            nq = N[idx_c]
            if not normals_given:
                nq = np.where((np.einsum("ij,ij->i", nq, Nx) < 0)[:, None], -nq, nq)
            diff = X - p
            dn = np.einsum("ij,ij->i", diff, nq)
            tang = np.linalg.norm(diff - dn[:, None] * nq, axis=1)
            cosang = np.einsum("ij,ij->i", nq, Nx)
            ok &= (cosang >= cos_max) & (tang <= np.maximum(tang_max, 0.7 * np.abs(dn)))
            T = X - dn[:, None] * nq                              # foot on the scan's tangent plane
            T = (1 - cfg.point_to_point) * T + cfg.point_to_point * p
            rs = cfg.robust_scale
            wd = np.where(ok, rs ** 2 / (rs ** 2 + dn ** 2) ** 1, 0.0)
            if k_m > n_fine and tau > 0:
                # IRLS: approximate (CC) markers far from where the fit puts them lose weight
                rm = np.linalg.norm(B[n_fine:] @ X - markers.targets[n_fine:], axis=1)
                fade_vec[n_fine:] = cfg.coarse_marker_fade[min(lev, len(cfg.coarse_marker_fade) - 1)] * \
                    tau ** 2 / (tau ** 2 + rm ** 2)
            Xn, factor = solve_level(ws, wd, T, wm, X, cfg.inner, factor)
            if accel is not None:
                Xn = accel.step(X, Xn)
            moved = float(np.sqrt(((Xn - X) ** 2).sum(1)).max())
            X = Xn
            total_it += 1
            acc = ok
            res = np.abs(dn[ok])
            if progress:
                progress("register", lev * cfg.iterations + it + 1, n_levels * cfg.iterations)
            if moved < cfg.tol:
                break
        levels.append({"level": lev, "stiffness": ws, "marker_weight": wm, "max_distance_m": dmax,
                       "iterations": it + 1, "last_move_m": moved, "coverage": float(acc.mean()),
                       "anderson_restarts": accel.restarts if accel is not None else 0,
                       "residual_median_m": float(np.median(res)) if len(res) else float("nan")})
    times["icp"] = time.perf_counter() - t0

    # ---- final diagnostics: exact point-to-plane residual of the final mesh
    fit = assess_fit(X, X0, F, scan, markers, cfg)
    converged = not fit["problems"]
    msg = ("converged" if converged else "did not converge: " + "; ".join(fit["problems"])) + \
        f" (median residual {fit['residual_median'] * 1000:.2f} mm, coverage {fit['coverage']:.0%}, {total_it} ICP iterations)"
    times["total"] = time.perf_counter() - t_start
    return RegistrationResult(
        vertices=X, converged=converged, message=msg, iterations=total_it, residual_median=fit["residual_median"],
        residual_p95=fit["residual_p95"], coverage=fit["coverage"], marker_rms=fit["marker_rms"],
        levels=tuple(levels) + ({"outliers_removed": n_removed, "scan_spacing_m": spacing,
                                 "n_markers": k_m, "factorisations": factor.n_factor if factor else 0,
                                 "softened_edge_share": float((edge_factor < 0.5).mean()) if edge_factor is not None
                                 else 0.0},),
        times=times, solver=factor.backend if factor else "", distortion=fit["distortion"],
        stretched_area=fit["stretched_area"])


def assess_fit(X: np.ndarray, X0: np.ndarray, F: np.ndarray, scan: PreparedScan, markers: MarkerPairs | None,
               cfg: RegistrationConfig) -> dict:
    """The end-of-fit diagnostics of :func:`register` for vertices ``X`` (n, 3) of the template
    ``(X0, F)`` on ``scan``: the exact point-to-plane residual of the accepted data pairs (median,
    p95, m; the finest level's pair tests), the coverage, the markers' RMS (m), the distortion
    against the template and the list of ``problems`` that make the fit unconverged."""
    P, N, tree, spacing = scan.points, scan.normals, scan.tree, scan.spacing
    cos_max = np.cos(np.radians(cfg.normal_angle_deg))
    tang_max = max(cfg.tangential_factor * spacing, 0.003)
    Nx = vertex_normals(X, F)
    d, idx = tree.query(X, k=1, workers=-1, distance_upper_bound=cfg.max_distance[-1])
    ok = np.isfinite(d)
    idx_c = np.where(ok, idx, 0)
    nq = N[idx_c]
    if not scan.normals_given:
        nq = np.where((np.einsum("ij,ij->i", nq, Nx) < 0)[:, None], -nq, nq)
    diff = X - P[idx_c]
    dn = np.einsum("ij,ij->i", diff, nq)
    tang = np.linalg.norm(diff - dn[:, None] * nq, axis=1)
    ok &= (np.einsum("ij,ij->i", nq, Nx) >= cos_max) & (tang <= np.maximum(tang_max, 0.7 * np.abs(dn)))
    res = np.abs(dn[ok])
    coverage = float(ok.mean())
    r_med = float(np.median(res)) if len(res) else float("inf")
    r_p95 = float(np.percentile(res, 95)) if len(res) else float("inf")
    k_m = len(markers) if markers is not None else 0
    m_rms = float(np.sqrt(((markers.positions(X, F) - markers.targets) ** 2).sum(1).mean())) if k_m else float("nan")
    problems = []
    if not np.isfinite(X).all():
        problems.append("non-finite vertices")
    if r_med > cfg.fail_residual:
        problems.append(f"median residual {r_med * 1000:.1f} mm > {cfg.fail_residual * 1000:.1f} mm")
    if coverage < cfg.fail_coverage:
        problems.append(f"only {coverage:.0%} of vertices near the scan (< {cfg.fail_coverage:.0%})")
    distortion, stretched = (registration_distortion(X, X0, F) if np.isfinite(X).all() else (float("inf"), 1.0))
    if distortion > cfg.fail_distortion:
        problems.append(f"distortion {distortion:.3f} > {cfg.fail_distortion:.3f}: the fit stretches the template far "
                        f"more than good fits do ({stretched:.1%} of its area beyond 1.5x), likely misregistered")
    return {"residual_median": r_med, "residual_p95": r_p95, "coverage": coverage, "marker_rms": m_rms,
            "distortion": distortion, "stretched_area": stretched, "problems": problems}


def registration_distortion(X: np.ndarray, X0: np.ndarray, F: np.ndarray, stretch_limit: float = 1.5
                            ) -> tuple[float, float]:
    """How far a registered mesh X (n, 3) is stretched from the template X0 (n, 3), F (m, 3).

    The template is first scaled to X's surface area (a bigger person is not a distortion); then
    per triangle the principal stretches s1 >= s2 (:func:`scape_core.deformation.triangle_stretch`).
    Returns (distortion, stretched): the area-weighted mean of (s1 - 1)^2 + (s2 - 1)^2 (0 for an
    isometry; unitless) and the share of the template's area with s1 > ``stretch_limit``."""
    a0 = triangle_areas(X0, F)
    scale = float(np.sqrt(triangle_areas(X, F).sum() / a0.sum()))
    s = triangle_stretch(X, X0 * scale, F)
    w = a0 / a0.sum()
    return float((w * ((s[:, 0] - 1) ** 2 + (s[:, 1] - 1) ** 2)).sum()), float(w[s[:, 0] > stretch_limit].sum())


# ------------------------------------------------------------------------------- scan adapters
def scan_arrays(scan: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals or None) from a ``scape_core.scan.Scan``, a (points, normals) pair or an array."""
    if hasattr(scan, "points") and hasattr(scan, "normals"):
        return np.asarray(scan.points, float), np.asarray(scan.normals, float)
    if isinstance(scan, tuple) and len(scan) == 2:
        return np.asarray(scan[0], float), (None if scan[1] is None else np.asarray(scan[1], float))
    return np.asarray(scan, float), None


def load_scan_file(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and normals (or None) from any scan file.

    A ``scape-scan/1`` PLY (with its JSON sidecar) loads as a :class:`~scape_core.scan.Scan`;
    any other PLY/OBJ/OFF/STL point cloud or mesh gives its vertices, with ``nx ny nz``
    properties (PLY) or the mesh's vertex normals where present.
    """
    from pathlib import Path

    from scape_core.mesh_io import load_mesh, read_ply_vertex_attributes

    path = Path(path)
    side = path.with_suffix(".json")
    if path.suffix.lower() == ".ply" and side.exists():
        try:
            from scape_core.scan import Scan

            return scan_arrays(Scan.load(path))
        except InputError:
            pass
        except ImportError:  # pragma: no cover
            pass
    V, F = load_mesh(path, require_faces=False)
    Nrm = None
    if path.suffix.lower() == ".ply":
        a = read_ply_vertex_attributes(path)
        if all(k in a for k in ("nx", "ny", "nz")):
            Nrm = np.column_stack([a["nx"], a["ny"], a["nz"]]).astype(float)
    if Nrm is None and len(F):
        Nrm = vertex_normals(V, F)
        # unreferenced vertices of a mesh get no normal: estimate instead
        if not np.isfinite(Nrm).all() or (np.linalg.norm(Nrm, axis=1) < 0.5).any():
            Nrm = None
    return V, Nrm


# ------------------------------------------------------------------------------- the stage
def register_scan(
    template_V: np.ndarray,
    template_F: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray | None,
    template_markers: dict[str, Any],
    scan_markers: dict[str, Any],
    use_cc: bool = True,
    config: RegistrationConfig = RegistrationConfig(),
    cc_config=None,
) -> tuple[RegistrationResult, Any]:
    """Scenario stage "register one scan": hand markers -> Correlated Correspondence markers ->
    non-rigid registration. Returns (RegistrationResult, CCResult or None).

    template_markers / scan_markers: name -> (3,) positions (scan names must be template names).
    ``config.cc_weight`` scales the CC markers' confidences relative to the hand markers (weight 1).
    """
    points, normals = validate_scan(points, normals)
    n_raw = len(points)
    if config.remove_outliers:                  # once, for CC and registration
        keep = remove_outliers(points)
        points = points[keep]
        normals = normals[keep] if normals is not None else None
    n_removed = n_raw - len(points)
    hand = bind_markers(template_V, template_F, template_markers, scan_markers)
    if len(hand) < 3:
        raise InputError(f"scan markers: {len(hand)} usable markers, need at least 3")
    cc = None
    if use_cc:
        from scape_core.correspondence import CCConfig, correlated_correspondence

        cc = correlated_correspondence(template_V, template_F, points, normals, hand,
                                       replace(cc_config or CCConfig(), remove_outliers=False))
        ccm = cc.markers
        ccm = MarkerPairs(ccm.faces, ccm.bary, ccm.targets, ccm.weights * config.cc_weight, ccm.names)
    # every pass fits the same voxel-averaged scan with one search tree (CC above used the raw points)
    t0 = time.perf_counter()
    scan = replace(prepare_scan(points, normals, replace(config, remove_outliers=False)), n_removed=n_removed)
    t_prep = time.perf_counter() - t0
    res = register(template_V, template_F, scan, None, hand, config, coarse_markers=None if cc is None else ccm)
    res = refine(template_V, template_F, scan, None, hand, config, res, template_checked=True)
    res = replace(res, times={**res.times, "scan_prep": res.times.get("scan_prep", 0.0) + t_prep})
    return res, cc


def refine_schedule(config: RegistrationConfig) -> list[RegistrationConfig]:
    """The configs of the passes that follow the first one in :func:`register_scan`:
    ``config.stiff_passes`` stiff one-level passes, then ``config.refine_passes`` whole
    schedules, each Anderson-accelerated at depth ``config.refine_anderson``. (:func:`refine`
    runs all but the last ``fine_stiff_passes`` of the stiff ones on the template's proxy when it
    uses one, their stiffness scaled by the proxy's vertex share.)"""
    full = replace(config, anderson=config.refine_anderson)
    stiff = replace(full, stiffness=(config.stiff_stiffness,), marker_weight=(config.marker_weight[0],),
                    max_distance=(config.stiff_max_distance,), iterations=config.stiff_iterations)
    return [stiff] * config.stiff_passes + [full] * config.refine_passes


def _proxy_for(X0: np.ndarray, F: np.ndarray, config: RegistrationConfig):
    """The template's proxy for the stiff passes (:mod:`scape_core.proxy`), or None: not asked
    for, no stiff passes, a template too small to gain from one, or decimation failed (then the
    passes run on the full template, with a warning)."""
    if not config.coarse_vertices or config.stiff_passes <= config.fine_stiff_passes or \
            len(X0) < 2 * config.coarse_vertices:
        return None
    from scape_core.proxy import template_proxy

    try:
        proxy = template_proxy(X0, F, config.coarse_vertices)
    except InputError as e:
        log.warning("registration: no proxy of the template (%s); the stiff passes run on the full template", e)
        return None
    return proxy


def refine(template_V: np.ndarray, template_F: np.ndarray, points: "np.ndarray | PreparedScan",
           normals: np.ndarray | None,
           hand: MarkerPairs, config: RegistrationConfig, first: RegistrationResult,
           template_checked: bool = False) -> RegistrationResult:
    """Run :func:`refine_schedule`'s passes from the fit ``first`` with the hand markers ``hand``
    only (the CC markers are off: the fit now says more than they do). With the template as the
    ARAP rest shape each pass pulls out more of the slide the CC-driven start left, and each
    softens the prior afresh at the joints its start shows. The stiff passes but the last
    ``config.fine_stiff_passes`` run on the template's proxy (``config.coarse_vertices``): the
    fit is restricted to it, the passes move its limbs, and the proxy's fit is prolonged back to
    the full template, which the remaining passes refine. Returns the last pass's result with the iterations, times and
    levels of all of them (a proxy pass's levels carry ``proxy_vertices``). ``template_checked``:
    the caller has run :func:`check_template` on this template already."""
    res = first
    scan = points if isinstance(points, PreparedScan) else prepare_scan(points, normals, config)
    X0 = np.asarray(template_V, dtype=np.float64)
    F = np.asarray(template_F, dtype=np.int64)
    if not template_checked:
        check_template(X0, F)
    t0 = time.perf_counter()
    proxy = _proxy_for(X0, F, config)
    t_proxy = time.perf_counter() - t0
    # every pass has the template (scaled) as its ARAP rest shape and the same clicks: build the
    # term once per mesh (cotangent weights, Laplacian, random walk) and rescale it per pass
    B = hand.matrix(F, len(X0)) if hand is not None and len(hand) else None
    arap = _ARAP(X0, F, B, config.rotation_smoothing) if config.rest_shape == "template" else None
    n_proxy = config.stiff_passes - config.fine_stiff_passes if proxy is not None else 0
    if n_proxy:
        hand_c = proxy.markers(hand, X0)
        Bc = hand_c.matrix(proxy.F, proxy.n_vertices) if hand_c is not None and len(hand_c) else None
        arap_c = _ARAP(np.asarray(proxy.V), np.asarray(proxy.F), Bc, config.rotation_smoothing) \
            if config.rest_shape == "template" else None
        Xc, dist_c = proxy.restrict(res.vertices), None
        ratio = proxy.n_vertices / len(X0)
    for p, cfg in enumerate(refine_schedule(config)):
        if p < n_proxy:
            cfg_c = replace(cfg, stiffness=(cfg.stiffness[0] * ratio,))
            nxt = register(proxy.V, proxy.F, scan, None, hand_c, cfg_c, initial_vertices=Xc,
                           initial_distortion=dist_c, template_checked=True, arap_template=arap_c)
            Xc, dist_c = nxt.vertices, nxt.distortion
            nxt = replace(nxt, levels=tuple({**lv, "proxy_vertices": proxy.n_vertices} for lv in nxt.levels
                                            if "level" in lv))
            if p == n_proxy - 1:
                # back to the full template: the proxy's fit prolonged, assessed as a fit of it
                t1 = time.perf_counter()
                X = proxy.prolong(Xc)
                fit = assess_fit(X, X0, F, scan, hand, cfg)
                ok = not fit["problems"]
                nxt = replace(nxt, vertices=X, converged=ok, distortion=fit["distortion"],
                              stretched_area=fit["stretched_area"], residual_median=fit["residual_median"],
                              residual_p95=fit["residual_p95"], coverage=fit["coverage"],
                              marker_rms=fit["marker_rms"],
                              message=("converged" if ok else "did not converge: " + "; ".join(fit["problems"]))
                              + " (prolonged from the template proxy)",
                              times={**nxt.times, "proxy": t_proxy + time.perf_counter() - t1})
        else:
            nxt = register(X0, F, scan, None, hand, cfg, initial_vertices=res.vertices,
                           initial_distortion=res.distortion, template_checked=True, arap_template=arap)
        times = {k: res.times.get(k, 0.0) + nxt.times.get(k, 0.0) for k in set(res.times) | set(nxt.times)}
        times[f"refine_pass_{p + 1}"] = nxt.times.get("total", 0.0)
        res = replace(nxt, iterations=res.iterations + nxt.iterations, times=times,
                      levels=tuple(lv for lv in res.levels if "level" in lv) + nxt.levels)
    return res


def register_one_scan(template_V: np.ndarray, template_F: np.ndarray, scan: Any, template_markers: dict[str, Any],
                      scan_markers: dict[str, Any], use_cc: bool = True,
                      config: RegistrationConfig = RegistrationConfig()) -> tuple[np.ndarray, dict]:
    """Scenario-runner stage: register one scan (a ``Scan``, a (points, normals) pair or points).

    Returns (V (n, 3) in the template's topology, diagnostics dict for metrics.json; its
    ``converged`` says whether V may be used, its ``correlated_correspondence`` entry holds
    the CC summary)."""
    P, N = scan_arrays(scan)
    res, cc = register_scan(template_V, template_F, P, N, template_markers, scan_markers, use_cc=use_cc,
                            config=config)
    diag = res.diagnostics()
    if cc is not None:
        diag["correlated_correspondence"] = cc.diagnostics
    return res.vertices, diag
