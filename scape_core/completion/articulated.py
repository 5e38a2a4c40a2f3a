"""The model's template as rigid parts hinged at the joints, and the per-part scoring of the articulated pose search against a scan (data terms, pose prior, batched hypotheses)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import part_tree_order, vertex_part_labels
from scape_core.completion.search_settings import (
    FREE_SPACE_MARGIN,
    PRIOR_ANGLE_DEG,
    PRIOR_CAP,
    PRIOR_SD,
    PoseSearchSettings,
    ScoreSettings,
)
from scape_core.geometry.mesh import vertex_areas, vertex_normals
from scape_core.geometry.pointcloud import is_single_view
from scape_core.geometry.rotations import rotation_from_covariance


class ArticulatedTemplate:
    """The model's template as rigid parts hinged at the skeleton's joint centres.

    ``pose(R, t, scale)`` -> (n, 3) vertices: part l's vertices ``s R_l (X0 - c_l) + c'_l``, where
    c_l is the centre of the joint whose child is l (the root's: its vertex centroid) and c'_l its
    posed position, ``s R_parent (c_l - c_parent) + c'_parent`` (the root's: ``c_root + t``);
    ``s`` = ``scale`` (the body's size relative to the template; 1: the template's)."""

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

    def posed_pivots(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """(L, 3): every part's joint centre c'_l (m) posed by R (L, 3, 3), t (3,) at ``scale``."""
        P = np.zeros((self.L, 3))
        for l in self.order:
            p = self.parent[l]
            if l == self.root or p < 0:
                P[l] = self.pivot[l] + t
            else:
                P[l] = scale * R[p] @ (self.pivot[l] - self.pivot[p]) + P[p]
        return P

    def posed_pivots_many(self, Rs: np.ndarray, t: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """(K, L, 3): :meth:`posed_pivots` of K configurations Rs (K, L, 3, 3) at once."""
        P = np.zeros((len(Rs), self.L, 3))
        for l in self.order:
            p = self.parent[l]
            if l == self.root or p < 0:
                P[:, l] = self.pivot[l] + t
            else:
                P[:, l] = (scale * Rs[:, p]) @ (self.pivot[l] - self.pivot[p]) + P[:, p]
        return P

    def pose_parts(self, R: np.ndarray, t: np.ndarray, parts, members,
                   scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, normals) of ``members[l]`` (vertex ids per part) for l in ``parts``, concatenated."""
        P = self.posed_pivots(R, t, scale)
        Xs = [scale * (self.X0[members[l]] - self.pivot[l]) @ R[l].T + P[l] for l in parts]
        Ns = [self.N0[members[l]] @ R[l].T for l in parts]
        return np.concatenate(Xs), np.concatenate(Ns)

    def pose(self, R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (n, 3), normals (n, 3)) of the template posed by R (L, 3, 3) and t (3,) at ``scale``."""
        P = self.posed_pivots(R, t, scale)
        X = np.empty_like(self.X0)
        N = np.empty_like(self.N0)
        for l in range(self.L):
            m = self.members[l]
            X[m] = scale * (self.X0[m] - self.pivot[l]) @ R[l].T + P[l]
            N[m] = self.N0[m] @ R[l].T
        return X, N


class PartScorer:
    """The placement score of the module docstring, for one scan."""

    def __init__(self, art: ArticulatedTemplate, points: np.ndarray, normals: np.ndarray, s: PoseSearchSettings,
                 rng: np.random.Generator, free_space: Any = None):
        self.scoring = s.scoring
        self.free_space = free_space if s.scoring.free_space_weight > 0 else None
        self.tree = cKDTree(points, compact_nodes=False, balanced_tree=False)   # see small_tree
        sub = rng.choice(len(points), min(s.sampling.scan_points, len(points)), replace=False)
        self.S = points[sub]
        m = normals.mean(0)
        self.single_view = is_single_view(normals)
        self.view = m / max(np.linalg.norm(m), 1e-12)
        total = art.area.sum()
        self.w_s = total * (0.5 if self.single_view else 0.9) / len(self.S)
        self.tau = s.scoring.truncation
        self._distance_field(points, s.sampling.voxel)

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
        and areas aw (k,): their area in the scan's free space (:mod:`scape_core.completion.free_space`),
        weighted by how deep; 0 without a free-space map."""
        if self.free_space is None:
            return np.zeros(W.shape[:-2])
        v = self.free_space.violation(W.reshape(-1, 3), NW.reshape(-1, 3),
                                      margin=FREE_SPACE_MARGIN).reshape(W.shape[:-1])
        return self.scoring.free_space_weight * (v * aw).sum(-1)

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
            gain = float(self.gain(df, self._near_distances(W, self.S[local], np.minimum(df, tau))))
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
        return a - self.gain(df, self._near_distances(W, Q, np.broadcast_to(np.minimum(df, tau), Q.shape[:2])))

    def gain(self, df: np.ndarray, dp: np.ndarray) -> np.ndarray:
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


@dataclass(frozen=True)
class PartSamples:
    """The vertices the search scores, per part l (lists of length L): ``members[l]`` (k_l,)
    vertex ids (a random subsample of a large part, sorted); ``area[l]`` (k_l,) m^2 their areas,
    scaled so that they sum to the whole part's; ``free[l]`` (k_l,) m^2 the areas the free-space
    term weighs (zero on the trunk chain, whose misfit there is the template's body shape, not a
    pose error); ``frames[l]`` (k_l, 3) m the vertices about the part's own joint and
    ``normals[l]`` (k_l, 3) their normals, at rest; ``trees[l]`` a k-d tree of ``frames[l]`` (None
    for an empty part) and ``boxes[l]`` its bounding box (lo (3,), hi (3,)), built once per search."""

    members: list
    area: list
    free: list
    frames: list
    normals: list
    trees: list
    boxes: list


def sample_parts(art: ArticulatedTemplate, rng: np.random.Generator, max_vertices: int, trunk: list[int]) -> PartSamples:
    """:class:`PartSamples` with at most ``max_vertices`` vertices per part (drawn from rng, parts
    in order); ``trunk``: the trunk chain's parts."""
    members = [m if len(m) <= max_vertices else np.sort(rng.choice(m, max_vertices, replace=False))
               for m in art.members]
    area = [art.area[m] * (len(art.members[l]) / max(len(m), 1)) for l, m in enumerate(members)]
    frames = [art.X0[m] - art.pivot[l] for l, m in enumerate(members)]
    trunk_set = set(trunk)
    return PartSamples(members=members, area=area,
                       free=[np.zeros_like(a) if l in trunk_set else a for l, a in enumerate(area)],
                       frames=frames, normals=[art.N0[m] for m in members],
                       trees=[small_tree(x) if len(x) else None for x in frames],
                       boxes=[(x.min(0), x.max(0)) if len(x) else None for x in frames])


def relative_candidates(art: ArticulatedTemplate, pose_candidates_R: np.ndarray | None) -> np.ndarray | None:
    """(K, L, 3, 3) relative rotations R_parent^T R_l of each candidate pose's absolute part
    rotations (K, L, 3, 3) (the root's: R_root^T R_root); None without candidates."""
    if pose_candidates_R is None or not len(pose_candidates_R):
        return None
    C = np.asarray(pose_candidates_R, np.float64)
    par = np.where(art.parent < 0, np.arange(art.L), art.parent)
    return np.einsum("klba,klbc->klac", C[:, par], C)


class PriorCost:
    """The pose prior of a placement (m^3, like the score's data terms). With the model's learned
    prior (:mod:`scape_core.model.pose_prior`): a part costs ``prior_weight`` x tau x (its area) x
    min(PRIOR_CAP, m^2 / PRIOR_SD^2), m the Mahalanobis distance of its relative rotation from the
    learned mean. Else each part's relative rotation should be near that of some candidate pose:
    ``prior_weight`` x tau x (its area) x min(1, (angle to the nearest / PRIOR_ANGLE_DEG)^2); with
    neither, nothing. Halved for a single view; the root costs nothing."""

    def __init__(self, art: ArticulatedTemplate, learned: Any, rel_cands: np.ndarray | None, scoring: ScoreSettings,
                 tau: float, single_view: bool):
        self.art, self.learned, self.rel_cands, self.s = art, learned, rel_cands, scoring
        self.tau, self.single_view = tau, single_view
        self.part_area = np.array([art.area[m].sum() for m in art.members])

    def _priced(self, parts) -> list[int]:
        art = self.art
        return [p for p in parts if art.parent[p] >= 0 and p != art.root]

    def total(self, Rc: np.ndarray, parts) -> float:
        """The prior of the parts ``parts`` of one configuration Rc (L, 3, 3)."""
        s, art = self.s, self.art
        if s.prior_weight <= 0:
            return 0.0
        if self.learned is not None:
            ps_ = self._priced(parts)
            if not ps_:
                return 0.0
            ps_ = np.asarray(ps_)
            m2 = self.learned.part_squared_distances(np.einsum("pba,pbc->pac", Rc[art.parent[ps_]], Rc[ps_]), ps_)
            cost = np.minimum(PRIOR_CAP, m2 / PRIOR_SD ** 2)
            return s.prior_weight * self.tau * float((self.part_area[ps_] * cost).sum()) * (0.5 if self.single_view else 1.0)
        if self.rel_cands is None:
            return 0.0
        out = 0.0
        for p in parts:
            if art.parent[p] < 0 or p == art.root:
                continue
            rel = Rc[art.parent[p]].T @ Rc[p]
            cos = (np.einsum("kab,ab->k", self.rel_cands[:, p], rel) - 1) / 2
            ang = np.arccos(np.clip(cos.max(), -1, 1))
            out += self.part_area[p] * min(1.0, (ang / np.radians(PRIOR_ANGLE_DEG)) ** 2)
        return s.prior_weight * self.tau * out * (0.5 if self.single_view else 1.0)

    def many(self, Rs: np.ndarray, parts) -> np.ndarray:
        """(K,) :meth:`total` of each configuration Rs (K, L, 3, 3)."""
        s, art = self.s, self.art
        if s.prior_weight <= 0:
            return np.zeros(len(Rs))
        if self.learned is not None:
            ps_ = np.asarray(self._priced(parts), np.int64)
            if not len(ps_):
                return np.zeros(len(Rs))
            rel = np.einsum("kpba,kpbc->kpac", Rs[:, art.parent[ps_]], Rs[:, ps_])
            cost = np.minimum(PRIOR_CAP, self.learned.part_squared_distances(rel, ps_) / PRIOR_SD ** 2)
            return s.prior_weight * self.tau * (self.part_area[ps_] * cost).sum(1) * (0.5 if self.single_view else 1.0)
        return np.array([self.total(Rc, parts) for Rc in Rs])

    def rotated(self, Rb: np.ndarray, parts, D: np.ndarray) -> np.ndarray:
        """(h,) total(Rb with subtree(l) rotated by each of D (h, 3, 3) about l's joint, parts),
        l = parts[0], parts within subtree(l): only l's relative rotation changes."""
        s, art = self.s, self.art
        l = parts[0]
        h = len(D)
        if s.prior_weight <= 0:
            return np.zeros(h)
        others = [p for p in parts if p != l]
        base = self.total(Rb, others) if others else 0.0
        p = art.parent[l]
        if p < 0 or l == art.root or (self.learned is None and self.rel_cands is None):
            return np.full(h, base)
        rel = np.einsum("ba,hbc,cd->had", Rb[p], D, Rb[l])              # R_p^T (D R_l)
        if self.learned is not None:
            cost = np.minimum(PRIOR_CAP, self.learned.part_squared_distances(rel, l) / PRIOR_SD ** 2)
        else:
            cos = (np.einsum("kab,hab->hk", self.rel_cands[:, l], rel) - 1) / 2
            ang = np.arccos(np.clip(cos.max(1), -1, 1))
            cost = np.minimum(1.0, (ang / np.radians(PRIOR_ANGLE_DEG)) ** 2)
        return base + s.prior_weight * self.tau * self.part_area[l] * cost * (0.5 if self.single_view else 1.0)


class SubtreeScorer:
    """Scores (data + prior, lower is better) of hypotheses for the parts ``parts`` (parts[0]
    and parts of its subtree), the body at ``scale``, its root pivot at ``t`` (3,); d_fixed (p,):
    the scan samples' distance to the parts held fixed; c (3,): parts[0]'s joint centre (m).
    ``local``: the scan samples that can lie near the parts (within their reach of c plus tau);
    ``aw`` / ``fw``: the scored vertices' areas and free-space areas, concatenated."""

    def __init__(self, art: ArticulatedTemplate, sc: PartScorer, samples: PartSamples, prior: PriorCost,
                 t: np.ndarray, parts: list[int], d_fixed: np.ndarray, c: np.ndarray, scale: float):
        self.art, self.sc, self.samples, self.prior = art, sc, samples, prior
        self.t, self.parts, self.d_fixed, self.c, self.scale = t, parts, d_fixed, c, scale
        idx = np.concatenate([samples.members[p] for p in parts])
        self.aw = np.concatenate([samples.area[p] for p in parts])
        self.fw = np.concatenate([samples.free[p] for p in parts])
        reach = float(np.linalg.norm(art.X0[idx] - art.pivot[parts[0]], axis=1).max()) + sc.tau
        self.local = np.flatnonzero(np.linalg.norm(sc.S - c, axis=1) <= reach)

    def rotated(self, Rb: np.ndarray, D: np.ndarray) -> np.ndarray:
        """(h,) score of Rb (L, 3, 3) with subtree(parts[0]) rotated by each of D (h, 3, 3) about c, batched."""
        W, NW = self.art.pose_parts(Rb, self.t, self.parts, self.samples.members, self.scale)
        return (self.sc.score_rotated(W, NW, self.aw, self.d_fixed, self.local, self.c, D, self.fw)
                + self.prior.rotated(Rb, self.parts, D))

    def many(self, configs) -> np.ndarray:
        """(K,) score of each of K configurations (a list of (L, 3, 3)): the same as
        :meth:`PartScorer.score` + :meth:`PriorCost.total` per configuration, batched: the parts
        posed for all K at once, the model -> scan term from the distance field, the scan -> model
        term with the scan samples carried into each part's own frame and looked up in that part's
        tree (a sample whose distance to the part's box already reaches its bound is not queried)."""
        if not len(configs):
            return np.zeros(0)
        art, sc, smp, parts = self.art, self.sc, self.samples, self.parts
        Rs = np.asarray(configs, np.float64)
        K, k_s = len(Rs), self.scale
        Pv = art.posed_pivots_many(Rs, self.t, k_s)
        Ws, Ns = [], []
        for p in parts:
            Rt = np.swapaxes(Rs[:, p], 1, 2)
            Ws.append(np.matmul(k_s * smp.frames[p], Rt) + Pv[:, p, None])
            Ns.append(np.matmul(smp.normals[p], Rt))
        W, NW = np.concatenate(Ws, 1), np.concatenate(Ns, 1)            # (K, k, 3)
        tau, aw = sc.tau, self.aw
        expected = aw.sum() * (0.5 if sc.single_view else 1.0)
        fac = (NW @ sc.view > 0.0) if sc.single_view else np.ones(W.shape[:2], bool)
        d = sc.scan_distance(W.reshape(-1, 3)).reshape(K, -1)
        awf = aw[None, :] * fac
        den = awf.sum(1)
        a = np.where(den > 0, (awf * d).sum(1) / np.where(den > 0, den, 1.0) * expected, tau * expected)
        if sc.free_space is not None:
            a = a + sc.free_cost(W, NW, self.fw)
        if len(self.local):
            a = a - sc.gain(self.d_fixed[self.local], self._part_distances(Rs, Pv))
        return a + self.prior.many(Rs, parts)

    def _part_distances(self, Rs: np.ndarray, Pv: np.ndarray) -> np.ndarray:
        """(K, m) distance (m; inf beyond tau or where it cannot gain) of each local scan sample to
        the parts of each configuration Rs (K, L, 3, 3) with posed pivots Pv (K, L, 3)."""
        sc, smp, k_s, tau = self.sc, self.samples, self.scale, self.sc.tau
        Sl, df = sc.S[self.local], self.d_fixed[self.local]
        bound2 = (np.minimum(df, tau) / k_s) ** 2                     # in the template's units
        dp = np.full((len(Rs), len(self.local)), np.inf)
        for p in self.parts:
            if smp.trees[p] is None:
                continue
            Q = np.matmul(Sl[None] - Pv[:, p, None], Rs[:, p]) / k_s   # R_p^T (s - c'_p) / scale
            lo, hi = smp.boxes[p]
            gap = np.maximum(np.maximum(lo - Q, Q - hi), 0.0)
            near = np.einsum("kmi,kmi->km", gap, gap) < bound2
            if near.any():
                dq = smp.trees[p].query(Q[near], k=1, distance_upper_bound=tau / k_s)[0]
                dpp = np.full(near.shape, np.inf)
                dpp[near] = k_s * dq
                np.minimum(dp, dpp, out=dp)
        return dp
