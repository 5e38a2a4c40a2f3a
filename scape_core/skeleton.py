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
``R^i_parent^T R^i_child`` and its twist follows :func:`scape_core.rotations.twist`.
"""

from __future__ import annotations

import heapq
import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree, shortest_path

from scape_core.io import InputError
from scape_core.rotations import twist

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Mesh graph helpers
# ---------------------------------------------------------------------------------------------


def face_adjacency(F: np.ndarray) -> np.ndarray:
    """(a, 2) pairs of triangles sharing an edge (each pair once, f0 < f1). Non-manifold edges
    (more than two triangles) link consecutive triangles around the edge."""
    F = np.asarray(F, dtype=np.int64)
    m = len(F)
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    fid = np.repeat(np.arange(m), 3)
    key = e[:, 0] * (int(F.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    same = key[1:] == key[:-1]
    pairs = np.stack([fid[:-1][same], fid[1:][same]], axis=1)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0)


def vertex_face_counts(F: np.ndarray, labels: np.ndarray, n_vertices: int, n_labels: int) -> sp.csr_matrix:
    """Sparse (n, L): how many triangles of each label touch each vertex."""
    F = np.asarray(F, dtype=np.int64)
    return sp.csr_matrix(
        (np.ones(F.size), (F.ravel(), np.repeat(labels, 3))), shape=(n_vertices, n_labels)
    )


def vertex_labels(F: np.ndarray, labels: np.ndarray, n_vertices: int, n_labels: int | None = None) -> np.ndarray:
    """(n,) label of each vertex: the most common label of its incident triangles."""
    L = int(labels.max()) + 1 if n_labels is None else n_labels
    return np.asarray(vertex_face_counts(F, labels, n_vertices, L).argmax(axis=1)).ravel()


def make_parts_connected(labels: np.ndarray, adj: np.ndarray, n_labels: int, max_rounds: int = 20) -> np.ndarray:
    """Relabel so every label is one connected patch of the face graph: each part keeps its
    largest component; smaller islands join the neighbouring part they share most edges with."""
    labels = labels.copy()
    m = len(labels)
    for _ in range(max_rounds):
        changed = False
        for part in range(n_labels):
            sel = labels == part
            if sel.sum() == 0:
                continue
            mask = sel[adj[:, 0]] & sel[adj[:, 1]]
            g = sp.coo_matrix((np.ones(mask.sum()), (adj[mask, 0], adj[mask, 1])), shape=(m, m))
            _, comp = connected_components(g, directed=False)
            cids, counts = np.unique(comp[sel], return_counts=True)
            if len(cids) <= 1:
                continue
            keep = cids[np.argmax(counts)]
            stray = sel & (comp != keep)
            # assign each stray island (component) to its most common foreign neighbour
            border = adj[stray[adj[:, 0]] ^ stray[adj[:, 1]]]
            inside = np.where(stray[border[:, 0]], border[:, 0], border[:, 1])
            other = np.where(stray[border[:, 0]], labels[border[:, 1]], labels[border[:, 0]])
            ok = other != part
            if not ok.any():
                continue
            isl = comp[inside[ok]]
            votes = sp.coo_matrix((np.ones(ok.sum()), (isl, other[ok])), shape=(m, n_labels)).tocsr()
            best = np.asarray(votes.argmax(axis=1)).ravel()
            has = np.asarray(votes.sum(axis=1)).ravel() > 0
            move = stray & has[comp]
            labels[move] = best[comp[move]]
            changed = changed or bool(move.any())
        if not changed:
            break
    return labels


# ---------------------------------------------------------------------------------------------
# Rigid motions of labelled regions
# ---------------------------------------------------------------------------------------------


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


class _Moments:
    """Additive moment sums of vertex groups for exact O(N) Procrustes residuals of unions."""

    def __init__(self, X: np.ndarray, Ys: np.ndarray, groups: np.ndarray, n_groups: int):
        N, n, _ = Ys.shape
        W = sp.csr_matrix((np.ones(n), (groups, np.arange(n))), shape=(n_groups, n))
        self.w = np.asarray(W.sum(axis=1)).ravel()
        self.sx = W @ X
        self.sxx = W @ np.einsum("vi,vi->v", X, X)
        self.sy = (W @ np.moveaxis(Ys, 0, 1).reshape(n, N * 3)).reshape(n_groups, N, 3)
        self.syy = (W @ np.einsum("ivj,ivj->vi", Ys, Ys))            # (G, N)
        self.syx = (W @ np.einsum("ivj,vk->vijk", Ys, X).reshape(n, N * 9)).reshape(n_groups, N, 3, 3)

    def merge(self, a: int, b: int) -> None:
        for name in ("w", "sx", "sxx", "sy", "syy", "syx"):
            arr = getattr(self, name)
            arr[a] = arr[a] + arr[b]

    def residual(self, w, sx, sxx, sy, syy, syx) -> float:
        if w <= 0:
            return 0.0
        cx = sx / w
        cy = sy / w                                           # (N, 3)
        H = syx - w * cy[:, :, None] * cx[None, None, :]      # (N, 3, 3)
        U, S, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(U @ Vt))
        tr = S[:, 0] + S[:, 1] + np.where(d < 0, -1.0, 1.0) * S[:, 2]
        e = (sxx - w * cx @ cx) * len(sy) + (syy - w * np.einsum("ij,ij->i", cy, cy)).sum() - 2.0 * tr.sum()
        return max(float(e), 0.0)

    def group_residual(self, a: int) -> float:
        return self.residual(self.w[a], self.sx[a], self.sxx[a], self.sy[a], self.syy[a], self.syx[a])

    def union_residual(self, a: int, b: int) -> float:
        return self.residual(self.w[a] + self.w[b], self.sx[a] + self.sx[b], self.sxx[a] + self.sxx[b],
                             self.sy[a] + self.sy[b], self.syy[a] + self.syy[b], self.syx[a] + self.syx[b])


def _farthest_points(P: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k indices of a farthest-point sample of points P (p, 3), started at a seeded random point."""
    rng = np.random.default_rng(seed)
    k = min(k, len(P))
    idx = np.empty(k, np.int64)
    idx[0] = rng.integers(len(P))
    d = np.linalg.norm(P - P[idx[0]], axis=1)
    for i in range(1, k):  # k ~ hundreds of vectorised passes
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(P - P[idx[i]], axis=1))
    return idx


def over_segment(X: np.ndarray, F: np.ndarray, adj: np.ndarray, n_patches: int, seed: int = 0) -> np.ndarray:
    """(m,) patch label of every triangle: farthest-point seeds on the centroids grown by
    multi-source Dijkstra over the face-adjacency graph (centroid distances, m)."""
    C = X[F].mean(axis=1)
    m = len(F)
    w = np.linalg.norm(C[adj[:, 0]] - C[adj[:, 1]], axis=1) + 1e-12
    g = sp.coo_matrix((w, (adj[:, 0], adj[:, 1])), shape=(m, m)).tocsr()
    # one seed per connected component at least
    n_comp, comp = connected_components(g, directed=False)
    seeds = list(_farthest_points(C, n_patches, seed))
    have = set(comp[seeds].tolist())
    for c in range(n_comp):
        if c not in have:
            seeds.append(int(np.flatnonzero(comp == c)[0]))
    seeds = np.unique(np.asarray(seeds, np.int64))
    _, _, sources = dijkstra(g, directed=False, indices=seeds, min_only=True, return_predecessors=True)
    lut = np.full(m, -1, np.int64)
    lut[seeds] = np.arange(len(seeds))
    return lut[sources]


def agglomerate(
    X: np.ndarray, Ys: np.ndarray, F: np.ndarray, adj: np.ndarray, labels: np.ndarray, n_target: int
) -> np.ndarray:
    """Greedy merging of adjacent regions by the least increase of the rigid-fit residual (the
    module docstring's merge rule) until ``n_target`` regions remain. Returns labels 0..n_target-1.
    Vertices count once, in the region of their lowest-index triangle."""
    G = int(labels.max()) + 1
    n = len(X)
    vreg = np.full(n, -1, np.int64)
    order = np.arange(len(F))[::-1]
    for j in range(3):  # lowest-index incident triangle wins (writes in reverse order)
        vreg[F[order, j]] = labels[order]
    used = vreg >= 0
    Xu, Yu = X[used], Ys[:, used]
    mom = _Moments(Xu, Yu, vreg[used], G)
    own = np.array([mom.group_residual(g) for g in range(G)])
    a, b = labels[adj[:, 0]], labels[adj[:, 1]]
    diff = a != b
    pairs = np.unique(np.sort(np.stack([a[diff], b[diff]], 1), axis=1), axis=0)
    nbrs: list[set[int]] = [set() for _ in range(G)]
    for p, q in pairs.tolist():
        nbrs[p].add(q)
        nbrs[q].add(p)
    alive = np.ones(G, bool)
    version = np.zeros(G, np.int64)
    heap = []
    for p, q in pairs.tolist():
        heapq.heappush(heap, (mom.union_residual(p, q) - own[p] - own[q], p, q, 0, 0))
    parent = np.arange(G)
    n_alive = G
    while n_alive > n_target and heap:
        cost, p, q, vp, vq = heapq.heappop(heap)
        if not (alive[p] and alive[q]) or vp != version[p] or vq != version[q]:
            continue
        # merge q into p
        mom.merge(p, q)
        own[p] = mom.group_residual(p)
        alive[q] = False
        parent[q] = p
        version[p] += 1
        nbrs[p] |= nbrs[q]
        nbrs[p] -= {p, q}
        for r in nbrs[q]:
            nbrs[r].discard(q)
            if r != p:
                nbrs[r].add(p)
        nbrs[q] = set()
        n_alive -= 1
        for r in nbrs[p]:
            d = mom.union_residual(p, r) - own[p] - own[r]
            heapq.heappush(heap, (d, min(p, r), max(p, r), version[min(p, r)], version[max(p, r)]))
    # resolve merge chains
    root = parent.copy()
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    final = root[labels]
    _, out = np.unique(final, return_inverse=True)
    return out.astype(np.int64)


def _data_costs(X: np.ndarray, Ys: np.ndarray, F: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(m, L) sum over instances and the triangle's vertices of ||R_l x + t_l - y||^2 (m^2).

    Expanded as |x|^2 N + sum|y|^2 + sum|t|^2 + 2 x.(sum R^T t) - 2 sum y.(R x) - 2 sum y.t, so the
    instance sums are two matrix products instead of an (N, n, 3) residual per part."""
    N, L = R.shape[:2]
    n = len(X)
    Yf = np.moveaxis(Ys, 0, 1).reshape(n, N * 3)                        # (n, 3N)  [i, a]
    yy = np.einsum("va,va->v", Yf, Yf)                                  # (n,)
    xx = np.einsum("vb,vb->v", X, X) * N
    tt = np.einsum("ila,ila->l", t, t)                                  # (L,)
    Rt = np.einsum("ilab,ila->lb", R, t)                                # (L, 3)  sum_i R^T t
    YR = (Yf @ R.transpose(0, 2, 1, 3).reshape(N * 3, L * 3)).reshape(n, L, 3)  # sum_i y^T R
    yRx = np.einsum("vlb,vb->vl", YR, X)
    yt = Yf @ t.transpose(0, 2, 1).reshape(N * 3, L)                    # (n, L)
    cv = xx[:, None] + yy[:, None] + tt[None] + 2.0 * X @ Rt.T - 2.0 * yRx - 2.0 * yt
    cv = np.maximum(cv, 0.0)
    return cv[F].sum(axis=1)


def potts_icm(D: np.ndarray, adj: np.ndarray, labels: np.ndarray, lam: float, iters: int = 30,
              seed: int = 0) -> np.ndarray:
    """Iterated conditional modes for min sum_k D[k, l_k] + lam * #{adj pairs with l_k1 != l_k2}.

    D (m, L) data costs; adj (a, 2); labels (m,) initial. Each sweep updates a random half of the
    triangles (damping the oscillation of fully synchronous ICM); stops when nothing changes."""
    m, L = D.shape
    rng = np.random.default_rng(seed)
    Aadj = sp.coo_matrix((np.ones(2 * len(adj)), (np.r_[adj[:, 0], adj[:, 1]], np.r_[adj[:, 1], adj[:, 0]])),
                         shape=(m, m)).tocsr()
    deg = np.asarray(Aadj.sum(axis=1)).ravel()
    labels = labels.copy()
    for it in range(iters):
        onehot = sp.csr_matrix((np.ones(m), (np.arange(m), labels)), shape=(m, L))
        same = (Aadj @ onehot).toarray()              # (m, L) neighbours with each label
        E = D + lam * (deg[:, None] - same)
        best = E.argmin(axis=1)
        cur = E[np.arange(m), labels]
        better = E[np.arange(m), best] < cur - 1e-12
        upd = better & (rng.random(m) < 0.5)
        if not better.any():
            break
        labels[upd] = best[upd]
    return labels


# ---------------------------------------------------------------------------------------------
# The skeleton
# ---------------------------------------------------------------------------------------------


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
        from scape_core.rotations import rotation_from_twist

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
        D = _data_costs(X, Ys, F, R, t)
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
    D = _data_costs(X, Ys, F, R, t)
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
) -> tuple[Skeleton, SkeletonDiagnostics]:
    """Segment the template into ``n_parts`` rigid parts and build joints and tree (module docstring).

    X (n, 3) m template; Ys (N, n, 3) m registered instances (may include the template itself);
    F (m, 3). ``n_patches`` initial over-segmentation size; ``potts`` the dimensionless Potts weight
    (lambda = potts * N * h^2); ``em_iterations`` EM rounds; ``joint_ridge`` rad^2; ``seed`` for the
    farthest-point start and ICM's random halves. Raises InputError for bad arguments.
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
    labels = agglomerate(X, Ys, F, adj, patches, n_grow)
    from scape_core.deformation import mean_edge_length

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
    D = _data_costs(X, Ys, F, R, t)
    diag = SkeletonDiagnostics(
        n_patches=int(patches.max()) + 1, potts_lambda=float(lam), em_iterations=it,
        data_energy=float(D[np.arange(len(F)), labels].sum()),
        boundary_edges=int((labels[adj[:, 0]] != labels[adj[:, 1]]).sum()),
        part_sizes=tuple(int(s) for s in np.bincount(labels, minlength=L)), seconds=time.perf_counter() - t0,
    )
    log.info("skeleton: %d parts, %d joints, root %d, %.1f s", L, len(jp), root, diag.seconds)
    return Skeleton(labels.astype(np.int64), root, parent, jp, jc, centres), diag
