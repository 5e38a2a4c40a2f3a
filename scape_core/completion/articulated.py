"""The model's template as rigid parts hinged at the joints, and the per-part scoring of the articulated pose search against a scan."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import part_tree_order, vertex_part_labels
from scape_core.completion.search_settings import PoseSearchSettings
from scape_core.geometry.mesh import vertex_areas, vertex_normals
from scape_core.geometry.pointcloud import is_single_view
from scape_core.geometry.rotations import rotation_from_covariance


class ArticulatedTemplate:
    """The model's template as rigid parts hinged at the skeleton's joint centres.

    ``pose(R, t)`` -> (n, 3) vertices: part l's vertices ``s R_l (X0 - c_l) + c'_l``, where c_l is
    the centre of the joint whose child is l (the root's: its vertex centroid) and c'_l its
    posed position, ``s R_parent (c_l - c_parent) + c'_parent`` (the root's: ``c_root + t``);
    ``s`` = :attr:`scale` (the body's size relative to the template)."""

    def __init__(self, model: Any):

        self.X0 = np.asarray(model.template_vertices, np.float64)
        self.F = np.asarray(model.faces)
        self.N0 = vertex_normals(self.X0, self.F)
        self.area = vertex_areas(self.X0, self.F)
        self.vp = vertex_part_labels(model)
        self.L = model.n_parts
        self.root = int(model.root)
        self.parent = np.asarray(model.part_parent, np.int64)
        self.order = part_tree_order(model)
        self.members = [np.flatnonzero(self.vp == l) for l in range(self.L)]
        self.pivot = np.zeros((self.L, 3))
        jc = np.asarray(model.joint_child)
        for l in range(self.L):
            j = np.flatnonzero(jc == l)
            self.pivot[l] = model.joint_centres[j[0]] if len(j) else self.X0[self.members[l]].mean(0)
        self.children = {l: [c for c in range(self.L) if self.parent[c] == l and c != l] for l in range(self.L)}
        self.scale = 1.0
        self.up = np.array([0.0, 0.0, 1.0])        # the template stands along z (the scanner convention)

    def subtree(self, l: int) -> list[int]:
        out, stack = [], [l]
        while stack:
            x = stack.pop()
            out.append(x)
            stack.extend(self.children[x])
        return out

    def trunk(self) -> list[int]:
        """The root and the parts on the single-child path to the first branching part."""
        out, l = [self.root], self.root
        while True:
            branching = [c for c in self.children[l] if len(self.children[c]) >= 2]
            chain = [c for c in self.children[l] if len(self.subtree(c)) >= 3 and c not in out]
            nxt = branching[0] if branching else None
            if nxt is None:
                # follow the child with the largest subtree that itself leads to a branching part
                cands = [c for c in chain if any(len(self.children[x]) >= 2 for x in self.subtree(c))]
                nxt = cands[0] if cands else None
            if nxt is None:
                return out
            out.append(nxt)
            if len(self.children[nxt]) >= 2:
                return out
            l = nxt

    def posed_pivots(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        P = np.zeros((self.L, 3))
        for l in self.order:
            p = self.parent[l]
            if l == self.root or p < 0:
                P[l] = self.pivot[l] + t
            else:
                P[l] = self.scale * R[p] @ (self.pivot[l] - self.pivot[p]) + P[p]
        return P

    def posed_pivots_many(self, Rs: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(K, L, 3): :meth:`posed_pivots` of K configurations Rs (K, L, 3, 3) at once."""
        P = np.zeros((len(Rs), self.L, 3))
        for l in self.order:
            p = self.parent[l]
            if l == self.root or p < 0:
                P[:, l] = self.pivot[l] + t
            else:
                P[:, l] = (self.scale * Rs[:, p]) @ (self.pivot[l] - self.pivot[p]) + P[:, p]
        return P

    def pose_parts(self, R: np.ndarray, t: np.ndarray, parts, members) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, normals) of ``members[l]`` (vertex ids per part) for l in ``parts``, concatenated."""
        P = self.posed_pivots(R, t)
        Xs = [self.scale * (self.X0[members[l]] - self.pivot[l]) @ R[l].T + P[l] for l in parts]
        Ns = [self.N0[members[l]] @ R[l].T for l in parts]
        return np.concatenate(Xs), np.concatenate(Ns)

    def pose(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (n, 3), normals (n, 3)) of the template posed by R (L, 3, 3) and t (3,)."""
        P = self.posed_pivots(R, t)
        X = np.empty_like(self.X0)
        N = np.empty_like(self.N0)
        for l in range(self.L):
            m = self.members[l]
            X[m] = self.scale * (self.X0[m] - self.pivot[l]) @ R[l].T + P[l]
            N[m] = self.N0[m] @ R[l].T
        return X, N


class PartScorer:
    """The placement score of the module docstring, for one scan."""

    def __init__(self, art: ArticulatedTemplate, points: np.ndarray, normals: np.ndarray, s: PoseSearchSettings,
                 rng: np.random.Generator, free_space: Any = None):
        self.s = s
        self.free_space = free_space if s.free_space_weight > 0 else None
        self.tree = cKDTree(points, compact_nodes=False, balanced_tree=False)   # see small_tree
        sub = rng.choice(len(points), min(s.scan_points, len(points)), replace=False)
        self.S = points[sub]
        m = normals.mean(0)
        self.single_view = is_single_view(normals)
        self.view = m / max(np.linalg.norm(m), 1e-12)
        total = art.area.sum()
        self.w_s = total * (0.5 if self.single_view else 0.9) / len(self.S)
        self.tau = s.truncation
        self._distance_field(points, s.voxel)

    def _distance_field(self, points: np.ndarray, h: float) -> None:
        """Truncated distance to the scan on a voxel grid (spacing h m): O(1) model -> scan lookups."""
        from scipy.ndimage import distance_transform_edt

        pad = self.tau + 2 * h
        self.lo = points.min(0) - pad
        shape = np.ceil((points.max(0) + pad - self.lo) / h).astype(int) + 1
        occ = np.zeros(shape, bool)
        ijk = np.floor((points - self.lo) / h + 0.5).astype(int)
        occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        self.field = np.minimum(distance_transform_edt(~occ) * h, self.tau).astype(np.float32)
        self.h = h
        # lookup table: the field (float64) inside one extra layer holding tau, so that a point
        # outside the grid reads the layer through its clipped index (no bounds mask per lookup)
        framed = np.full(shape + 2, self.tau, np.float64)
        framed[1:-1, 1:-1, 1:-1] = self.field
        self._flat = framed.ravel()
        self._index_max = shape + 1
        self._strides = np.array([(shape[1] + 2) * (shape[2] + 2), shape[2] + 2, 1])

    def scan_distance(self, W: np.ndarray) -> np.ndarray:
        """(k,) truncated distance (m) of points W (k, 3) to the scan, from the voxel field."""
        ijk = np.floor((W - self.lo) / self.h + 0.5).astype(np.int64) + 1
        np.clip(ijk, 0, self._index_max, out=ijk)
        return self._flat[ijk @ self._strides]

    def facing(self, N: np.ndarray) -> np.ndarray:
        return (N @ self.view > 0.0) if self.single_view else np.ones(len(N), bool)

    def free_cost(self, W: np.ndarray, NW: np.ndarray, aw: np.ndarray) -> np.ndarray:
        """(...,) free_space_weight x sum of a_v v(v) over the points W (..., k, 3) with normals NW
        and areas aw (k,): their area in the scan's free space (:mod:`scape_core.free_space`),
        weighted by how deep; 0 without a free-space map."""
        if self.free_space is None:
            return np.zeros(W.shape[:-2])
        v = self.free_space.violation(W.reshape(-1, 3), NW.reshape(-1, 3),
                                      margin=self.s.free_space_margin).reshape(W.shape[:-1])
        return self.s.free_space_weight * (v * aw).sum(-1)

    def score(self, W: np.ndarray, NW: np.ndarray, aw: np.ndarray, d_fixed: np.ndarray, local: np.ndarray,
              fw: np.ndarray | None = None) -> float:
        """W (k, 3) scored vertices, NW normals, aw (k,) areas; d_fixed (p,) distance of the scan
        subsample to the fixed parts (truncated); local: indices of scan samples that can be near W;
        fw (k,): the areas the free-space term weighs (None: aw)."""
        tau = self.tau
        f = self.facing(NW)
        expected = aw.sum() * (0.5 if self.single_view else 1.0)
        if f.any():
            d = self.scan_distance(W[f])
            a = float((aw[f] * d).sum() / aw[f].sum() * expected)
        else:
            a = tau * expected
        if len(local):
            df = d_fixed[local]
            gain = float(self._gain(df, self._near_distances(W, self.S[local], np.minimum(df, tau))))
        else:
            gain = 0.0
        return a - gain + float(self.free_cost(W, NW, aw if fw is None else fw))

    def _near_distances(self, W: np.ndarray, Q: np.ndarray, bound: np.ndarray) -> np.ndarray:
        """Distances (..., m) of query points Q (..., m, 3) to the point set W (k, 3), up to tau
        (inf beyond), computed only where they can matter: a point whose distance to W's bounding
        box is already at least its ``bound`` (..., m) gets inf without a query (its gain term is
        then zero either way)."""
        lo, hi = W.min(0), W.max(0)
        gap = np.maximum(np.maximum(lo - Q, Q - hi), 0.0)
        near = np.einsum("...i,...i->...", gap, gap) < bound * bound
        dp = np.full(bound.shape, np.inf)
        if near.any():
            Qn = Q[near]
            dp[near] = small_tree(W).query(Qn, k=1, distance_upper_bound=self.tau,
                                            workers=-1 if len(Qn) > 20000 else 1)[0]
        return dp

    def score_rotated(self, W: np.ndarray, NW: np.ndarray, aw: np.ndarray, d_fixed: np.ndarray, local: np.ndarray,
                      c: np.ndarray, D: np.ndarray, fw: np.ndarray | None = None) -> np.ndarray:
        """(h,) :meth:`score` of W (k, 3) rotated by each of D (h, 3, 3) about c (3,), in one pass.

        The same score, batched: the model -> scan term looks the rotated vertices up in the
        distance field; the scan -> model term builds one k-d tree of the unrotated W and queries
        the scan samples rotated the other way (``D^T (s - c) + c``), which gives the same
        distances without a tree per hypothesis."""
        tau = self.tau
        D = np.asarray(D, np.float64)
        h, k = len(D), len(W)
        expected = aw.sum() * (0.5 if self.single_view else 1.0)
        Dt = np.swapaxes(D, 1, 2)
        Wh = np.matmul(W - c, Dt) + c                                      # (h, k, 3)
        if self.single_view:
            f = (NW @ (Dt @ self.view).T).T > 0.0                          # (D n) . view > 0
        else:
            f = np.ones((h, k), bool)
        d = self.scan_distance(Wh.reshape(-1, 3)).reshape(h, k)
        awf = aw[None, :] * f
        den = awf.sum(1)
        a = np.where(den > 0, (awf * d).sum(1) / np.where(den > 0, den, 1.0) * expected, tau * expected)
        if self.free_space is not None:
            a = a + self.free_cost(Wh, np.matmul(NW, Dt), aw if fw is None else fw)
        if not len(local):
            return a
        Sl = self.S[local] - c
        Q = np.matmul(Sl, D) + c                                           # D^T (s - c) + c
        df = d_fixed[local]
        return a - self._gain(df, self._near_distances(W, Q, np.broadcast_to(np.minimum(df, tau), Q.shape[:2])))

    def _gain(self, df: np.ndarray, dp: np.ndarray) -> np.ndarray:
        """Scan area newly explained: sum over samples of w_s [min(d_fixed, tau) - min(d_fixed,
        d_part, tau)], d_fixed = df (m,) (already truncated), d_part = dp (..., m) -> (...,)."""
        return self.w_s * (df - np.minimum(df, np.minimum(dp, self.tau))).sum(-1)

    def fixed_distances(self, X: np.ndarray | None) -> np.ndarray:
        if X is None or not len(X):
            return np.full(len(self.S), self.tau)
        d, _ = small_tree(X).query(self.S, k=1, distance_upper_bound=self.tau)
        return np.minimum(d, self.tau)


def small_tree(X: np.ndarray) -> cKDTree:
    """k-d tree of a few hundred posed vertices, built for one score. Built with the sliding
    midpoint rule (``balanced_tree=False``): about half the build-and-query time of the default
    median split for these trees; the scan's own tree also skips ``compact_nodes``, which made
    its queries from posed vertices 3-5x faster (measured on a Kinect scan: 1000 trunk vertices
    against 26k scan points, 7.0 -> 1.4 ms). Same nearest neighbours either way."""
    return cKDTree(X, balanced_tree=False)


def rotate_about(W: np.ndarray, D: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (W - c) @ D.T + c


def rotate_subtree(R: np.ndarray, D: np.ndarray, parts: set) -> np.ndarray:
    """R (L, 3, 3) with the rotations of ``parts`` premultiplied by D (a rotation about their root joint)."""
    Rn = R.copy()
    for p in parts:
        Rn[p] = D @ R[p]
    return Rn


def icp_about(W: np.ndarray, NW: np.ndarray, c: np.ndarray, sc: PartScorer, local: np.ndarray, d_fixed: np.ndarray,
               iters: int, trim: float) -> np.ndarray:
    """Rotation D about c (3,) fitting W (k, 3) to the scan: closest points both ways, trimmed."""
    D = np.eye(3)
    tau = sc.tau
    for _ in range(iters):
        Wh = rotate_about(W, D, c)
        Nh = NW @ D.T
        f = np.flatnonzero(sc.facing(Nh))
        src, dst = [], []
        if len(f):
            d, j = sc.tree.query(Wh[f], k=1, distance_upper_bound=tau)
            ok = np.isfinite(d)
            if ok.sum() >= 3:
                keep = d[ok] <= np.quantile(d[ok], trim)
                src.append(Wh[f][ok][keep])
                dst.append(sc.tree.data[j[ok][keep]])
        if len(local):
            dp, k = small_tree(Wh).query(sc.S[local], k=1, distance_upper_bound=tau)
            own = np.isfinite(dp) & (dp < d_fixed[local])
            if own.sum() >= 3:
                src.append(Wh[k[own]])
                dst.append(sc.S[local][own])
        if not src:
            break
        A = np.concatenate(src) - c
        B = np.concatenate(dst) - c
        if len(A) < 3:
            break
        dD = rotation_from_covariance(B.T @ A)
        D = dD @ D
    return D
