"""Segmentation of the template into rigid parts from example poses: over-segmentation, agglomeration, Potts labelling."""

from __future__ import annotations

import heapq

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import (
    connected_components,
    dijkstra,
)

from scape_core.geometry.pointcloud import farthest_point_sampling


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


def over_segment(X: np.ndarray, F: np.ndarray, adj: np.ndarray, n_patches: int, seed: int = 0) -> np.ndarray:
    """(m,) patch label of every triangle: farthest-point seeds on the centroids grown by
    multi-source Dijkstra over the face-adjacency graph (centroid distances, m)."""
    C = X[F].mean(axis=1)
    m = len(F)
    w = np.linalg.norm(C[adj[:, 0]] - C[adj[:, 1]], axis=1) + 1e-12
    g = sp.coo_matrix((w, (adj[:, 0], adj[:, 1])), shape=(m, m)).tocsr()
    # one seed per connected component at least
    n_comp, comp = connected_components(g, directed=False)
    seeds = list(farthest_point_sampling(C, n_patches, seed))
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


def data_costs(X: np.ndarray, Ys: np.ndarray, F: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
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
