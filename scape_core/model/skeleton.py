"""Articulated skeleton recovery from registered meshes (after Anguelov et al. 2004).

Input: a template ``X`` (n, 3) m with faces ``F`` (m, 3) and instances ``Ys`` (N, n, 3) m of the
same topology (vertex i of every instance corresponds to vertex i of the template). No ground
truth, no hand labels. Output: a :class:`Skeleton` -- a segmentation of the template's triangles
into rigid parts that are spatially contiguous and move alike across the instances, the joints
between adjacent parts and the kinematic tree -- and, per instance, every part's absolute rigid
motion (R^i_l, t^i_l) and the twists of the joints' relative rotations.

The segmentation minimises, like Anguelov et al. 2004's EM + graph cuts, the energy

    E(labels, motions) = sum_k sum_{v in k} sum_i || R^i_{l_k} x_v + t^i_{l_k} - y^i_v ||^2
                         + lambda * #{adjacent triangle pairs with different labels}   (Potts)

in three steps:

1. **Over-segmentation.** ``n_patches`` farthest-point seeds on the triangle centroids, grown
   into patches by multi-source Dijkstra over the face-adjacency graph (so patches are
   contiguous and never bridge touching limbs).
2. **Agglomeration (the merge rule).** Repeatedly merge the *adjacent* pair of regions whose
   union's rigid (Procrustes, all instances) residual exceeds the sum of the two regions'
   residuals the least -- a Ward-like criterion on the motion, evaluated exactly and in O(N)
   from additive moment sums -- until ``n_parts`` regions remain. Pieces that move together
   (e.g. the two halves of a forearm) merge long before pieces separated by a moving joint.
3. **EM with a Potts term.** Alternate (M) the parts' rigid motions by weighted Procrustes and
   (E) the triangle labels by iterated conditional modes on the data cost above plus the Potts
   term, ``lambda = potts * N * h^2`` with ``h`` the mean edge length (the mesh resolution):
   a label boundary edge costs as much as an extra residual of ``sqrt(potts) * h`` per instance.
   Finally every part is made one connected patch (stray islands join the neighbour they share
   most edges with).

Joints: for each pair of adjacent parts (p, c), the point ``c`` that both parts' motions move
alike, ``argmin_c sum_i ||(R^i_p c + t^i_p) - (R^i_c c + t^i_c)||^2 + mu ||c - c_0||^2`` with
``c_0`` the centroid of the parts' shared boundary and ``mu = joint_ridge * N`` (rad^2), which
fixes the free direction of a hinge. The kinematic tree is the maximum spanning tree of the part
adjacency graph weighted by shared boundary length, rooted at the most central part (least total
hop distance to the others; ties to the larger part). Joint j links parent part
``joint_parent[j]`` to child part ``joint_child[j]``; its relative rotation in instance i is
``R^i_parent^T R^i_child`` and its twist follows :func:`scape_core.geometry.rotations.twist`.

**Motion checks.** Parts can only be found where the meshes move. Before segmenting,
:func:`region_rotations_deg` measures how far every over-segmentation patch turns in every mesh
relative to the template, once each mesh's overall rigid motion is removed; when no patch turns
by ``MIN_MOTION_DEG`` (1 deg) the data set is refused (the same pose N times, or one pose turned
rigidly). Measured: the anny pose data sets (``scape subjects --poses 8`` and ``--poses 12``,
seed 1) turn their patches by up to 175-178 deg (median patch 4-37 deg); 9 identical meshes by
2.4e-6 deg; 9 identical meshes with 1 mm vertex noise by 3.5 deg. After segmenting, joints that
never rotate by ``MIN_JOINT_MOTION_DEG`` (5 deg) across the meshes and parts with fewer than
``TINY_PART_FRACTION`` of the triangles are reported as warnings (logged, and kept in the
diagnostics): on those data sets the least-moving joint turns by 8.9 deg (8 poses) and 27.7 deg
(12 poses), the smallest part has 42 and 167 of 26692 triangles; with 1 mm noise alone every
joint stays under 1.9 deg, and the identical meshes give parts of 6-23 triangles.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import (
    minimum_spanning_tree,
    shortest_path,
)

from scape_core.errors import InputError
from scape_core.geometry.mesh import (
    face_adjacency,
    mean_edge_length,
    vertex_face_counts,
)
from scape_core.geometry.rotations import rotation_from_twist, twist
from scape_core.model.segmentation import (
    data_costs,
    agglomerate,
    make_parts_connected,
    over_segment,
    potts_icm,
)

log = logging.getLogger(__name__)


#: The data set is refused when no surface patch turns by this much (deg) in any mesh relative
#: to the template, after removing each mesh's overall rigid motion (module docstring).
MIN_MOTION_DEG = 1.0

#: A joint that never rotates by this much (deg) across the meshes is reported (module docstring).
MIN_JOINT_MOTION_DEG = 5.0

#: Parts with fewer triangles than this fraction of the template's (at least 3) are reported.
TINY_PART_FRACTION = 0.001


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angles (deg) of rotations (..., 3, 3)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def region_rotations_deg(X: np.ndarray, Ys: np.ndarray, F: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(N, G) how far (deg) every region (triangle label 0..G-1) turns in every instance relative
    to the template, after removing the instance's overall rigid motion: the angle of
    ``R_all^T R_region`` where both are Procrustes rotations (the region's vertices, each weighted
    by how many of the region's triangles it touches, as :func:`part_motions`; the whole mesh's
    with the same weights summed over the regions). Regions without triangles give 0. Sparse sums, one instance at a time
    (memory O(n))."""
    X = np.asarray(X, np.float64)
    Ys = np.asarray(Ys, np.float64)
    F = np.asarray(F, np.int64)
    labels = np.asarray(labels, np.int64)
    n, N, G = len(X), len(Ys), int(labels.max()) + 1
    W = vertex_face_counts(F, labels, n, G).T.tocsr()                 # (G, n)
    total = np.asarray(W.sum(axis=0))                                 # (1, n): the same weights, all regions
    Wt = sp.vstack([W, sp.csr_matrix(total)]).tocsr()                 # row G: the whole mesh
    w = np.asarray(Wt.sum(axis=1)).ravel()
    wsafe = np.where(w > 0, w, 1.0)
    cx = (Wt @ X) / wsafe[:, None]                                   # (G+1, 3)
    out = np.empty((N, G))
    for i in range(N):
        Y = Ys[i]
        cy = (Wt @ Y) / wsafe[:, None]
        syx = (Wt @ (Y[:, :, None] * X[:, None, :]).reshape(n, 9)).reshape(-1, 3, 3)
        H = syx - w[:, None, None] * cy[:, :, None] * cx[:, None, :]
        U, _, Vt = np.linalg.svd(H)
        d = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
        U[:, :, 2] *= d[:, None]
        R = U @ Vt                                                   # (G+1, 3, 3): y ~ R x
        out[i] = _rotation_angle_deg(np.einsum("ba,gbc->gac", R[G], R[:G]))
    out[:, w[:G] <= 0] = 0.0
    return out


def weighted_part_motions(
    X: np.ndarray, Ys: np.ndarray, W: sp.spmatrix
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted Procrustes of every region in every instance.

    X (n, 3) template m; Ys (N, n, 3) instances m; W (n, L) sparse non-negative vertex weights.
    Returns R (N, L, 3, 3), t (N, L, 3) m, and residual (N, L) m^2 (sum of weighted squared
    residuals) such that R x + t ~ y on each region.
    """
    W = sp.csr_matrix(W)
    N, n, _ = Ys.shape
    Wt = W.T.tocsr()                                    # (L, n)
    w = np.asarray(W.sum(axis=0)).ravel()               # (L,)
    wsafe = np.where(w > 0, w, 1.0)
    sx = Wt @ X                                         # (L, 3)
    sxx = Wt @ np.einsum("vi,vi->v", X, X)             # (L,)
    Yf = np.moveaxis(Ys, 0, 1).reshape(n, N * 3)        # (n, 3N)
    sy = (Wt @ Yf).reshape(-1, N, 3).transpose(1, 0, 2)  # (N, L, 3)
    syy = (Wt @ np.einsum("ivj,ivj->vi", Ys, Ys)).T      # (N, L)
    L = W.shape[1]
    WX = (W.toarray()[:, :, None] * X[:, None, :]).reshape(n, L * 3)   # (n, 3L)
    syx = (Yf.T @ WX).reshape(N, 3, L, 3).transpose(0, 2, 1, 3)        # (N, L, 3, 3) sum w y x^T
    cx = sx / wsafe[:, None]
    cy = sy / wsafe[None, :, None]
    H = syx - w[None, :, None, None] * cy[..., :, None] * cx[None, :, None, :]
    U, S, Vt = np.linalg.svd(H)
    d = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
    U[..., :, 2] *= d[..., None]
    R = U @ Vt
    t = cy - np.einsum("ilab,lb->ila", R, cx)
    tr = S[..., 0] + S[..., 1] + d * S[..., 2]
    ex = sxx - w * np.einsum("li,li->l", cx, cx)
    ey = syy - w[None] * np.einsum("ilj,ilj->il", cy, cy)
    res = np.maximum(ex[None] + ey - 2.0 * tr, 0.0)
    return R, t, res


def part_motions(
    X: np.ndarray, Ys: np.ndarray, F: np.ndarray, face_parts: np.ndarray, n_parts: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute rigid motion of every part in every instance by orthogonal Procrustes on the
    part's vertices (each vertex weighted by how many of the part's triangles it touches).

    X (n, 3), Ys (N, n, 3) or (n, 3), F (m, 3), face_parts (m,) -> R (N, L, 3, 3), t (N, L, 3) m
    (leading N dropped when Ys is (n, 3)); y ~ R_l x + t_l on part l.
    """
    Ys = np.asarray(Ys, dtype=np.float64)
    single = Ys.ndim == 2
    if single:
        Ys = Ys[None]
    L = int(face_parts.max()) + 1 if n_parts is None else n_parts
    W = vertex_face_counts(F, face_parts, len(X), L)
    R, t, _ = weighted_part_motions(np.asarray(X, np.float64), Ys, W)
    return (R[0], t[0]) if single else (R, t)


@dataclass(frozen=True, eq=False)  # array fields: compare explicitly
class Skeleton:
    """Rigid parts, joints and kinematic tree of a template.

    face_parts (m,) int part of every triangle (0..L-1); root: the root part; part_parent (L,)
    parent part (-1 for the root); joint_parent, joint_child (J,) = (L-1,) the parts each joint
    links, parents before children; joint_centres (J, 3) m in template coordinates.
    """

    face_parts: np.ndarray
    root: int
    part_parent: np.ndarray
    joint_parent: np.ndarray
    joint_child: np.ndarray
    joint_centres: np.ndarray

    @property
    def n_parts(self) -> int:
        return len(self.part_parent)

    @property
    def n_joints(self) -> int:
        return len(self.joint_parent)

    def joint_rotations(self, R: np.ndarray) -> np.ndarray:
        """Relative joint rotations R_parent^T R_child: R (..., L, 3, 3) -> (..., J, 3, 3)."""
        R = np.asarray(R, np.float64)
        return np.einsum("...jba,...jbc->...jac", R[..., self.joint_parent, :, :], R[..., self.joint_child, :, :])

    def joint_twists(self, R: np.ndarray) -> np.ndarray:
        """Twists (rad) of the relative joint rotations: R (..., L, 3, 3) -> (..., J, 3)."""
        return twist(self.joint_rotations(R))

    def rotations_from_twists(self, twists: np.ndarray, root_rotation: np.ndarray | None = None) -> np.ndarray:
        """Forward kinematics: joint twists (J, 3) rad and the root part's rotation (3, 3) (default I)
        -> absolute part rotations (L, 3, 3)."""

        twists = np.asarray(twists, np.float64)
        if twists.shape != (self.n_joints, 3):
            raise ValueError(f"joint twists must be ({self.n_joints}, 3), got {twists.shape}")
        rel = rotation_from_twist(twists)
        R = np.zeros((self.n_parts, 3, 3))
        R[self.root] = np.eye(3) if root_rotation is None else np.asarray(root_rotation, np.float64)
        for j in range(self.n_joints):  # J ~ 15, parents first
            R[self.joint_child[j]] = R[self.joint_parent[j]] @ rel[j]
        return R


def build_tree(X: np.ndarray, F: np.ndarray, face_parts: np.ndarray, n_parts: int,
               adj: np.ndarray | None = None) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kinematic tree from a segmentation: (root, part_parent (L,), joint_parent (J,), joint_child (J,),
    boundary centroids (J, 3) m). See the module docstring for the rule."""
    adj = face_adjacency(F) if adj is None else adj
    L = n_parts
    a, b = face_parts[adj[:, 0]], face_parts[adj[:, 1]]
    diff = a != b
    B = sp.coo_matrix((np.ones(diff.sum()), (a[diff], b[diff])), shape=(L, L)).toarray()
    B = B + B.T
    sizes = np.bincount(face_parts, minlength=L)
    C = np.stack([X[F[face_parts == l]].reshape(-1, 3).mean(axis=0) if sizes[l] else np.zeros(3) for l in range(L)])
    # weights: adjacent pairs 1/(1+boundary) in (0, 1); non-adjacent pairs 10 + distance (only to connect forests)
    D = np.linalg.norm(C[:, None] - C[None], axis=2)
    Wt = np.where(B > 0, 1.0 / (1.0 + B), 10.0 + D)
    np.fill_diagonal(Wt, 0.0)
    T = minimum_spanning_tree(sp.csr_matrix(np.triu(Wt))).toarray()
    T = (T + T.T) > 0
    hops = shortest_path(sp.csr_matrix(T.astype(float)), unweighted=True, directed=False)
    total = hops.sum(axis=1)
    root = int(np.lexsort((-sizes, total))[0])
    parent = np.full(L, -1, np.int64)
    seen = np.zeros(L, bool)
    seen[root] = True
    queue = [root]
    jp, jc = [], []
    while queue:
        p = queue.pop(0)
        for c in np.flatnonzero(T[p]):
            if not seen[c]:
                seen[c] = True
                parent[c] = p
                jp.append(p)
                jc.append(int(c))
                queue.append(int(c))
    jp, jc = np.asarray(jp, np.int64), np.asarray(jc, np.int64)
    # boundary centroid of each joint: vertices shared by triangles of both parts
    counts = vertex_face_counts(F, face_parts, len(X), L).toarray() > 0
    centres0 = np.empty((len(jp), 3))
    for j, (p, c) in enumerate(zip(jp, jc)):
        shared = counts[:, p] & counts[:, c]
        if shared.any():
            centres0[j] = X[shared].mean(axis=0)
        else:  # parts that do not touch: midpoint of their closest vertices' centroids
            centres0[j] = 0.5 * (C[p] + C[c])
    return root, parent, jp, jc, centres0


def estimate_joint_centres(R: np.ndarray, t: np.ndarray, joint_parent: np.ndarray, joint_child: np.ndarray,
                           centres0: np.ndarray, joint_ridge: float = 0.01) -> np.ndarray:
    """Joint centres (J, 3) m: the point both adjacent parts' motions agree on (module docstring).

    R (N, L, 3, 3), t (N, L, 3) part motions; centres0 (J, 3) priors; joint_ridge (rad^2 per instance)."""
    N = R.shape[0]
    dR = R[:, joint_parent] - R[:, joint_child]                  # (N, J, 3, 3)
    dt = t[:, joint_child] - t[:, joint_parent]                  # (N, J, 3)
    mu = joint_ridge * N
    A = np.einsum("ijba,ijbc->jac", dR, dR) + mu * np.eye(3)
    b = np.einsum("ijba,ijb->ja", dR, dt) + mu * centres0
    return np.linalg.solve(A, b[..., None])[..., 0]


def _em(X, Ys, F, adj, labels, lam, iterations, seed):
    """EM rounds (Procrustes motions, then Potts ICM and connectivity); labels kept contiguous."""
    it = 0
    for it in range(1, iterations + 1):
        L = int(labels.max()) + 1
        W = vertex_face_counts(F, labels, len(X), L)
        R, t, _ = weighted_part_motions(X, Ys, W)
        D = data_costs(X, Ys, F, R, t)
        new = potts_icm(D, adj, labels, lam, seed=seed + it)
        new = make_parts_connected(new, adj, L)
        _, new = np.unique(new, return_inverse=True)
        moved = int((new != labels).sum()) if new.max() == labels.max() else -1
        labels = new.astype(np.int64)
        if moved == 0:
            break
    return labels, it


def _dissolve_cheapest(X, Ys, F, adj, labels):
    """The dissolving rule: remove the part whose triangles, each moved to its best *adjacent*
    part, raise the data energy least; returns contiguous labels with one part fewer."""
    L = int(labels.max()) + 1
    W = vertex_face_counts(F, labels, len(X), L)
    R, t, _ = weighted_part_motions(X, Ys, W)
    D = data_costs(X, Ys, F, R, t)
    a, b = labels[adj[:, 0]], labels[adj[:, 1]]
    diff = a != b
    B = np.zeros((L, L), bool)
    B[a[diff], b[diff]] = True
    B |= B.T
    cur = D[np.arange(len(labels)), labels]
    Dn = np.where(B[labels], D, np.inf)               # only parts adjacent to the triangle's part
    alt = Dn.argmin(axis=1)
    inc = Dn[np.arange(len(labels)), alt] - cur
    cost = np.bincount(labels, weights=np.where(np.isfinite(inc), inc, 1e30), minlength=L)
    p = int(np.argmin(cost))
    new = labels.copy()
    sel = labels == p
    new[sel] = alt[sel]
    new = make_parts_connected(new, adj, L)
    _, new = np.unique(new, return_inverse=True)
    log.debug("skeleton: dissolved part %d (%d triangles, cost %.3g m^2)", p, int(sel.sum()), cost[p])
    return new.astype(np.int64)


@dataclass(frozen=True, eq=False)  # array fields: compare explicitly
class SkeletonDiagnostics:
    """What :func:`recover_skeleton` did: timings (s), the Potts weight (m^2), energies (m^2)."""

    n_patches: int
    potts_lambda: float
    em_iterations: int
    data_energy: float
    boundary_edges: int
    part_sizes: tuple[int, ...]
    seconds: float
    #: the largest turn (deg) of any over-segmentation patch in any instance, overall rigid
    #: motion removed (:func:`region_rotations_deg`)
    largest_patch_rotation_deg: float = float("nan")
    #: (J,) the largest rotation (deg) of every joint across the instances
    joint_max_rotation_deg: tuple[float, ...] = ()
    #: what the motion checks found questionable (also logged as warnings)
    warnings: tuple[str, ...] = ()


def recover_skeleton(
    X: np.ndarray,
    Ys: np.ndarray,
    F: np.ndarray,
    n_parts: int = 16,
    *,
    n_patches: int = 400,
    potts: float = 0.5,
    em_iterations: int = 6,
    extra_parts: int | None = None,
    joint_ridge: float = 0.01,
    seed: int = 0,
    where: str = "pose data set",
) -> tuple[Skeleton, SkeletonDiagnostics]:
    """Segment the template into ``n_parts`` rigid parts and build joints and tree (module docstring).

    X (n, 3) m template; Ys (N, n, 3) m registered instances (may include the template itself);
    F (m, 3). ``n_patches`` initial over-segmentation size; ``potts`` the dimensionless Potts weight
    (lambda = potts * N * h^2); ``em_iterations`` EM rounds; ``joint_ridge`` rad^2; ``seed`` for the
    farthest-point start and ICM's random halves. Raises InputError for bad arguments, and
    (naming ``where``) when the instances do not move (module docstring, motion checks); logs a
    warning for joints that barely move and for tiny parts.
    """
    t0 = time.perf_counter()
    X = np.asarray(X, np.float64)
    Ys = np.asarray(Ys, np.float64)
    F = np.asarray(F, np.int64)
    if Ys.ndim != 3 or Ys.shape[1:] != X.shape:
        raise InputError(f"instances must be (N, {len(X)}, 3), got {Ys.shape}")
    if n_parts < 1 or n_parts > len(F):
        raise InputError(f"--parts must be in [1, {len(F)}], got {n_parts}")
    if len(Ys) < 2:
        raise InputError(f"skeleton recovery needs at least 2 instances, got {len(Ys)}")
    N = len(Ys)
    adj = face_adjacency(F)
    n_grow = n_parts + (max(2, n_parts // 4) if extra_parts is None else int(extra_parts))
    n_grow = min(n_grow, len(F))
    n_patches = max(min(n_patches, len(F)), n_grow)
    patches = over_segment(X, F, adj, n_patches, seed)
    largest = float(region_rotations_deg(X, Ys, F, patches).max())
    if not largest >= MIN_MOTION_DEG:
        raise InputError(
            f"{where}: the meshes do not move, so no parts can be found: {N} meshes, largest rotation of a "
            f"surface patch {largest:.2g} deg relative to the template (each mesh's overall rigid motion "
            f"removed; at least {MIN_MOTION_DEG:g} deg needed); a pose data set needs the person in different poses")
    labels = agglomerate(X, Ys, F, adj, patches, n_grow)

    h = mean_edge_length(X, F)
    lam = potts * N * h * h
    labels, it = _em(X, Ys, F, adj, labels, lam, em_iterations, seed)
    dissolved = 0
    while int(labels.max()) + 1 > n_parts:
        labels = _dissolve_cheapest(X, Ys, F, adj, labels)
        labels, k = _em(X, Ys, F, adj, labels, lam, max(2, em_iterations // 2), seed + 100 + dissolved)
        it += k
        dissolved += 1
    L = int(labels.max()) + 1
    if L < n_parts:
        log.warning("skeleton: %d of %d parts survived EM", L, n_parts)
    R, t = part_motions(X, Ys, F, labels, L)
    root, parent, jp, jc, c0 = build_tree(X, F, labels, L, adj)
    centres = estimate_joint_centres(R, t, jp, jc, c0, joint_ridge)
    D = data_costs(X, Ys, F, R, t)
    skel = Skeleton(labels.astype(np.int64), root, parent, jp, jc, centres)
    sizes = np.bincount(labels, minlength=L)
    jmax = np.degrees(np.linalg.norm(skel.joint_twists(R), axis=-1)).max(axis=0) if len(jp) else np.zeros(0)
    warnings = _motion_warnings(where, N, len(F), sizes, jmax, jp, jc)
    for w in warnings:
        log.warning("%s", w)
    diag = SkeletonDiagnostics(
        n_patches=int(patches.max()) + 1, potts_lambda=float(lam), em_iterations=it,
        data_energy=float(D[np.arange(len(F)), labels].sum()),
        boundary_edges=int((labels[adj[:, 0]] != labels[adj[:, 1]]).sum()),
        part_sizes=tuple(int(s) for s in sizes), seconds=time.perf_counter() - t0,
        largest_patch_rotation_deg=largest, joint_max_rotation_deg=tuple(float(a) for a in jmax),
        warnings=tuple(warnings),
    )
    log.info("skeleton: %d parts, %d joints, root %d, %.1f s", L, len(jp), root, diag.seconds)
    return skel, diag


def _motion_warnings(where: str, n_instances: int, n_faces: int, sizes: np.ndarray, jmax: np.ndarray,
                     jp: np.ndarray, jc: np.ndarray) -> list[str]:
    """The questionable parts of a segmentation (module docstring): joints that barely rotate,
    tiny parts. One message per kind, with the numbers."""
    out = []
    still = np.flatnonzero(jmax < MIN_JOINT_MOTION_DEG)
    if len(still):
        pairs = ", ".join(f"{int(jp[j])}-{int(jc[j])} ({jmax[j]:.2g} deg)" for j in still[np.argsort(jmax[still])][:6])
        out.append(
            f"{where}: {len(still)} of {len(jmax)} joints never rotate by {MIN_JOINT_MOTION_DEG:g} deg across the "
            f"{n_instances} meshes (parent-child parts: {pairs}{', ...' if len(still) > 6 else ''}): the parts they "
            f"separate barely move relative to each other, so those boundaries are guesses; use poses that bend "
            f"every joint, or fewer parts")
    thr = max(3, int(np.ceil(TINY_PART_FRACTION * n_faces)))
    tiny = np.flatnonzero(sizes < thr)
    if len(tiny):
        out.append(
            f"{where}: {len(tiny)} of {len(sizes)} parts have fewer than {thr} triangles (sizes "
            f"{', '.join(str(int(sizes[p])) for p in tiny[np.argsort(sizes[tiny])][:8])}{', ...' if len(tiny) > 8 else ''}"
            f" of {n_faces}): the data set does not support that many parts; use more varied poses, or fewer parts")
    return out
