"""Marker-free pose initialisation: hierarchical articulated search of a rigidly posed template.

A user with one depth image usually has no markers, and the SCAPE alternation (closest points,
part rotations, mesh) only converges from a pose that is roughly right (limbs within a few tens
of degrees). This module finds such a pose from the scan alone, with the model's own skeleton:

1. **Articulated template.** Every part of the model's template moves rigidly about the joint
   that connects it to its parent (``X_l = R_l (X0_l - c_l) + c'_l``, ``c'_l`` the joint centre
   carried by the parent), so a pose is the part rotations ``R`` (L, 3, 3) -- the same absolute
   rotations SCAPE uses -- plus the root translation.
2. **Trunk.** The trunk chain (the root part and the parts down to the first branching part:
   chest, abdomen and pelvis for the human skeleton; ``trunk="root"``: the root alone) is aligned
   rigidly, as one body, from ``headings`` yaw angles about the world up axis z (the scanner
   convention), each also tilted forward/back/sideways, by trimmed rigid ICP (full 3-D
   rotation); the best distinct placements go on. (The chest alone is too flat from the front
   to fix its tilt: its kept placements were 30-40 degrees off on held-out front scans.) On an
   all-around scan each kept placement also goes on with its root part re-aligned alone by the
   same ICP (``root_polish``): on a strong lean or bend the chain, one rigid body, sits between
   its parts' tilts, and the whole-body score below picks between the two.
3. **Limbs, coarse to fine.** Parts in tree order (parents first); each part is scored with its
   whole subtree. Hypotheses: world rotations about the part's joint (identity and a grid of
   ``grid_axes`` Fibonacci axes x ``grid_angles_deg``) of the subtree's current configuration, and
   the subtree in the relative rotations of every stored pose candidate (the training poses).
   A part with one child (upper arm, thigh, ...) gets a one-level look-ahead: its ``beam`` best
   placements alone, each with the child's best coarse configuration, join the hypotheses (a
   straight limb cannot fit a bent one). The three best are refined by a finer grid and
   rotation-about-the-joint ICP.
4. **Selection.** Every kept trunk placement, and the best ones' twins turned 180 degrees about the
   trunk's up axis (a torso is nearly front-back symmetric, so the trunk score cannot tell them
   apart), gets a quick sweep. The ``full_searches`` best are each re-placed at the root with
   their quick limbs, searched in full, sized, and refined by a second sweep (every part with the
   rest of the body held); the best result, by the whole score below with the pose prior, wins.
   (Those are the all-around defaults; a single view, which already tells front from back,
   takes no twin, no root re-placement and one full search: :meth:`PoseSearchSettings.for_view`.)
   The placements that lost stay available: ``PoseSearchResult.alternative(k)`` searches the
   k-th runner-up in full on request (``complete`` retries a fit that left the scan unexplained
   from them).

Score of a placement (lower is better; areas in m^2, distances truncated at ``truncation`` m)::

    sum_{v in part, facing the sensor} a_v min(d(v, scan), tau)                  (data supports the part)
    - sum_{s in scan} w_s [min(d_fixed(s), tau) - min(d_fixed(s), d_part(s), tau)]   (the part explains new data)

``a_v``: vertex area (the facing sum is normalised to half the part's area for a single view, so
a part cannot lower its cost by turning away); ``w_s``: the scan's area per sample; ``d_fixed``:
distance to the parts placed so far. For an all-around scan (mean scan normal near zero) every
vertex counts as facing. Plus the pose prior: with the model's learned prior
(:mod:`scape_core.pose_prior`) each part costs ``prior_weight * tau * area * min(prior_cap,
m^2 / prior_sd^2)``, m the Mahalanobis distance of its relative rotation from the learned mean
(a body built backwards on a flipped trunk needs knees and elbows bent the wrong way: tens of
SDs); without one, a capped angle to the nearest stored pose candidate. Plus, for a single view
whose camera position is known, the free space (:mod:`scape_core.free_space`): ``w_f sum_{v in
part} a_v f(v)``, f(v) how far v lies in front of the measured surface or outside the silhouette
(a part swung toward the camera, or beside the body where the camera saw the background, is
near *some* scan point but contradicts the depth image); limbs and head only, not the trunk
chain, whose misfit there is the template's body shape rather than its pose.

Cost: hypotheses that are one configuration rotated about a joint (the coarse grid, the fine
grid, a part alone in every candidate's rotation) are scored in one batch
(:meth:`PartScorer.score_rotated`: one k-d tree of the unrotated vertices, the scan samples rotated
the other way); the subtree in every stored candidate's rotations (not one rotation about a
joint) is scored in one batch too, the scan samples carried into each part's own frame and
looked up in a tree of that part built once per search; and a scan sample whose distance to a
hypothesis's bounding box already exceeds what it could gain is not queried. All give the same
scores as one evaluation per hypothesis (the found poses agreed to 3e-15 on 8 held-out scans).
The independent stages (trunk starts, quick sweeps, full searches) run in forked worker processes
(``workers``), with the same result as in one.

Shapes: scan points / normals (p, 3) m; rotations (L, 3, 3); never imports scape_sim.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from scape_core.completion.articulated import (
    ArticulatedTemplate,
    PartScorer,
    icp_about,
    rotate_about,
    rotate_subtree,
    small_tree,
)
from scape_core.completion.search_settings import PoseSearchSettings
from scape_core.geometry.rotations import rotation_from_twist, rotation_grid
from scape_core.parallel import fork_map


@dataclass(frozen=True)
class PoseSearchResult:
    """part_rotations (L, 3, 3); translation (3,) of the root pivot; vertices (n, 3) of the posed
    articulated template; score (lower is better); scale: the body's size relative to the
    template; info: per-heading scores and timings. ``alternative(k)`` (0 <= k <
    ``n_alternatives``): the k-th runner-up hypothesis, a dict of part_rotations, translation,
    scale, score, heading_deg and center (the posed vertices' mean, m): the other trunk
    placements, searched in full on request (about 4 s each), for a caller that can tell a wrong
    pose from the fit (``complete``'s retry)."""

    part_rotations: np.ndarray
    translation: np.ndarray
    vertices: np.ndarray
    score: float
    scale: float
    info: dict
    alternative: Callable[[int], dict] | None = None
    n_alternatives: int = 0


def articulated_search(model: Any, points: np.ndarray, normals: np.ndarray,
                       pose_candidates_R: np.ndarray | None = None,
                       settings: PoseSearchSettings = PoseSearchSettings(),
                       start: tuple[np.ndarray, np.ndarray] | None = None,
                       pose_prior: Any = None, free_space: Any = None) -> PoseSearchResult:
    """Find the model's part rotations and placement for a scan without markers (module docstring).

    points, normals (p, 3): the scan (normals towards the sensor); pose_candidates_R (K, L, 3, 3):
    absolute part rotations of candidate poses (e.g. the training poses), whose relative joint
    rotations seed the per-part search; None: the grid alone. pose_prior: the model's learned
    :class:`~scape_core.pose_prior.PosePrior` (see ``learned_prior`` in the settings); start: a given
    trunk placement (R (L, 3, 3), t (3,)) instead of the heading search; free_space: the scan's
    :class:`~scape_core.free_space.FreeSpaceMap` (a single view whose sensor position is known):
    every placement also pays for its area in the free space the scan saw (``free_space_weight``)."""
    t_start = time.perf_counter()
    s = settings
    rng = np.random.default_rng(s.seed)
    art = ArticulatedTemplate(model)
    sc = PartScorer(art, np.asarray(points, np.float64), np.asarray(normals, np.float64), s, rng, free_space)
    L = art.L
    sub_members = [m if len(m) <= s.max_part_vertices else np.sort(rng.choice(m, s.max_part_vertices, replace=False))
                   for m in art.members]
    sub_area = [art.area[m] * (len(art.members[l]) / max(len(m), 1)) for l, m in enumerate(sub_members)]
    grid = rotation_grid(s.grid_axes, s.grid_angles_deg)
    fine = rotation_grid(s.refine_axes, s.refine_angles_deg)
    rel_cands = None
    if pose_candidates_R is not None and len(pose_candidates_R):
        C = np.asarray(pose_candidates_R, np.float64)
        par = np.where(art.parent < 0, np.arange(L), art.parent)
        rel_cands = np.einsum("klba,klbc->klac", C[:, par], C)        # R_parent^T R_l per candidate
    trunk = art.trunk() if s.trunk == "chain" else [art.root]
    learned = pose_prior if s.learned_prior else None
    st_sets = [set(art.subtree(l)) for l in range(L)]
    # each part's scored vertices about its own joint, and a k-d tree of them built once: the
    # batched score (``f_many`` below) measures scan samples in the part's frame, so no tree is
    # built per hypothesis
    part_frames = [art.X0[m] - art.pivot[l] for l, m in enumerate(sub_members)]
    part_normals = [art.N0[m] for m in sub_members]
    part_trees = [small_tree(x) if len(x) else None for x in part_frames]
    frame_box = [(x.min(0), x.max(0)) if len(x) else None for x in part_frames]

    # the free-space term weighs the limbs and the head, not the trunk chain: the trunk's own
    # misfit there is the template's body shape (wider, deeper than the person), not a pose error
    trunk_set = set(trunk)
    sub_free = [np.zeros_like(a) if l in trunk_set else a for l, a in enumerate(sub_area)]

    def gather(R, t, parts):
        X, N = art.pose(R, t)
        idx = np.concatenate([sub_members[l] for l in parts])
        aw = np.concatenate([sub_area[l] for l in parts])
        return X[idx], N[idx], aw

    def total_score(R, t):
        W, NW, aw = gather(R, t, range(L))
        fw = np.concatenate([sub_free[l] for l in range(L)])
        data = sc.score(W, NW, aw, sc.fixed_distances(None), np.arange(len(sc.S)), fw)
        return data + prior(R, range(L)) if s.prior_in_total else data

    # ---- trunk: headings x tilts, each refined by rigid ICP of the trunk parts (full rotation)
    scan_c = sc.S.mean(0)
    allS = np.arange(len(sc.S))
    d0 = sc.fixed_distances(None)
    trunk_ids = np.concatenate([art.members[l] for l in trunk])
    if len(trunk_ids) > s.trunk_points:
        trunk_ids = np.sort(rng.choice(trunk_ids, s.trunk_points, replace=False))
    Pt = sc.tree.data
    tree_t = sc.tree
    none = np.zeros(0, np.int64)

    def trunk_pose(R, t):
        X, N = art.pose_parts(R, t, trunk, art.members)
        order = np.concatenate([art.members[l] for l in trunk])
        keep = np.isin(order, trunk_ids)
        return X[keep], N[keep]

    def rigid_icp(R, t, iters, posed):
        """Rigid ICP of the whole body, driven by the vertices ``posed(R, t)`` -> (W, NW): rotation
        about their centroid, then translation; those vertices -> scan pairs only (limbs lie near
        the trunk and would pull it)."""
        for _ in range(iters):
            W, NW = posed(R, t)
            c = W.mean(0)
            D = icp_about(W, NW, c, sc, none, d0, 1, s.trim)
            W2 = rotate_about(W, D, c)
            d, j = tree_t.query(W2, k=1)
            keep = d <= np.quantile(d, s.trim)
            dt = (Pt[j[keep]] - W2[keep]).mean(0)
            R = np.einsum("ab,lbc->lac", D, R)
            t = D @ (art.pivot[art.root] + t - c) + c + dt - art.pivot[art.root]
        return R, t

    def trunk_icp(R, t, iters):
        return rigid_icp(R, t, iters, trunk_pose)

    root_ids = {art.root: art.members[art.root]}
    if s.root_polish and len(root_ids[art.root]) > s.trunk_points:
        root_ids[art.root] = np.sort(rng.choice(root_ids[art.root], s.trunk_points, replace=False))

    def root_icp(R, t, iters):
        """:func:`trunk_icp` driven by the root part's vertices alone (``root_polish``)."""
        return rigid_icp(R, t, iters, lambda R_, t_: art.pose_parts(R_, t_, [art.root], root_ids))

    def trunk_score(R, t):
        W, NW, aw = gather(R, t, trunk)
        return sc.score(W, NW, aw, d0, allS, np.zeros_like(aw))

    if start is not None:                                     # a given trunk placement (R (L,3,3), t (3,))
        heads = [(0.0, -1, np.asarray(start[0], np.float64), np.asarray(start[1], np.float64))]
    else:
        tilts = [np.zeros(3)] + [np.radians(a) * np.array(v, float) for a in s.tilt_deg
                                 for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))]
        def trunk_start(h, tilt):
            Rg = rotation_from_twist(tilt) @ rotation_from_twist(np.array([0.0, 0.0, 2 * np.pi * h / max(1, s.headings)]))
            R = np.tile(Rg, (L, 1, 1))
            Xall, Nall = art.pose(R, np.zeros(3))
            f = sc.facing(Nall)
            t = scan_c - Xall[f].mean(0) if f.any() else scan_c - Xall.mean(0)
            R, t = trunk_icp(R, t, s.trunk_iterations)
            return trunk_score(R, t), h, R, t

        starts = [(h, tilt) for h in range(max(1, s.headings)) for tilt in tilts]
        heads = fork_map(trunk_start, starts, s.workers)
        heads.sort(key=lambda x: x[0])
        distinct = []
        for hd in heads:                                       # keep placements more than 30 degrees apart
            if all(np.trace(hd[2][art.root] @ o[2][art.root].T) < 1 + 2 * np.cos(np.radians(30)) for o in distinct):
                distinct.append(hd)
            if len(distinct) >= max(1, s.keep_headings):
                break
        heads = []
        for _, h, R, t in distinct:                            # polish the kept ones
            R, t = trunk_icp(R, t, 3 * s.trunk_iterations)
            heads.append((trunk_score(R, t), h, R, t))
            if s.root_polish:                                  # and their root part aligned on its own
                Rr, tr = root_icp(R, t, 3 * s.trunk_iterations)
                heads.append((trunk_score(Rr, tr), h, Rr, tr))
        # a torso is nearly front-back symmetric, so the trunk score barely tells a placement from its
        # twin turned 180 degrees about the trunk's own up axis: the best ``flip_twins`` get theirs
        for _, h, R, t in sorted(heads, key=lambda x: x[0])[: max(0, s.flip_twins)]:
            c = trunk_pose(R, t)[0].mean(0)
            D = rotation_from_twist(np.pi * (R[art.root] @ art.up))
            Rf = np.einsum("ab,lbc->lac", D, R)
            tf = D @ (art.pivot[art.root] + t - c) + c - art.pivot[art.root]
            Rf, tf = trunk_icp(Rf, tf, 3 * s.trunk_iterations)
            if all(np.trace(Rf[art.root] @ o[2][art.root].T) < 1 + 2 * np.cos(np.radians(30)) for o in heads):
                heads.append((trunk_score(Rf, tf), h + 0.5 * max(1, s.headings), Rf, tf))
    head_scores = [[360.0 * h / max(1, s.headings), float(v)] for v, h, _, _ in heads]

    def subtree_configs(R, l):
        """(K, L, 3, 3): R with subtree(l) in each candidate's relative rotations (parents first)."""
        Rn = np.repeat(R[None], len(rel_cands), axis=0)
        for p in art.order:
            if p in st_sets[l]:
                Rn[:, p] = Rn[:, art.parent[p]] @ rel_cands[:, p]
        return Rn

    def coarse(R, l):
        """Coarse configurations of subtree(l): the grid about l's joint (the first len(grid),
        rigid rotations of the subtree) and the candidates."""
        configs = [rotate_subtree(R, D, st_sets[l]) for D in grid]
        if rel_cands is not None and art.parent[l] >= 0:
            configs += list(subtree_configs(R, l))
        return configs

    def scorer(t, parts, d_fixed, c):
        idx = np.concatenate([sub_members[p] for p in parts])
        aw = np.concatenate([sub_area[p] for p in parts])
        fw = np.concatenate([sub_free[p] for p in parts])
        reach = float(np.linalg.norm(art.X0[idx] - art.pivot[parts[0]], axis=1).max()) + sc.tau
        local = np.flatnonzero(np.linalg.norm(sc.S - c, axis=1) <= reach)

        def f_rot(Rb, D):
            """(h,) score (data + prior) of Rb with subtree(parts[0]) rotated by each of D (h, 3, 3) about c, batched."""
            W, NW = art.pose_parts(Rb, t, parts, sub_members)
            return sc.score_rotated(W, NW, aw, d_fixed, local, c, D, fw) + prior_rot(Rb, parts, D)

        def f_many(configs):
            """(K,) score (data + prior) of each of K configurations (a list of (L, 3, 3)): the
            same as :meth:`PartScorer.score` + :func:`prior` per configuration, batched: the parts posed
            for all K at once, the model -> scan term from the distance field, the scan -> model
            term with the scan samples carried into each part's own frame and looked up in that
            part's tree (a sample whose distance to the part's box already reaches its bound is
            not queried)."""
            if not len(configs):
                return np.zeros(0)
            Rs = np.asarray(configs, np.float64)
            K, k_s = len(Rs), art.scale
            Pv = art.posed_pivots_many(Rs, t)
            Ws, Ns = [], []
            for p in parts:
                Rt = np.swapaxes(Rs[:, p], 1, 2)
                Ws.append(np.matmul(k_s * part_frames[p], Rt) + Pv[:, p, None])
                Ns.append(np.matmul(part_normals[p], Rt))
            W, NW = np.concatenate(Ws, 1), np.concatenate(Ns, 1)            # (K, k, 3)
            tau = sc.tau
            expected = aw.sum() * (0.5 if sc.single_view else 1.0)
            fac = (NW @ sc.view > 0.0) if sc.single_view else np.ones(W.shape[:2], bool)
            d = sc.scan_distance(W.reshape(-1, 3)).reshape(K, -1)
            awf = aw[None, :] * fac
            den = awf.sum(1)
            a = np.where(den > 0, (awf * d).sum(1) / np.where(den > 0, den, 1.0) * expected, tau * expected)
            if sc.free_space is not None:
                a = a + sc.free_cost(W, NW, fw)
            if len(local):
                Sl, df = sc.S[local], d_fixed[local]
                bound2 = (np.minimum(df, tau) / k_s) ** 2                     # in the template's units
                dp = np.full((K, len(local)), np.inf)
                for p in parts:
                    if part_trees[p] is None:
                        continue
                    Q = np.matmul(Sl[None] - Pv[:, p, None], Rs[:, p]) / k_s   # R_p^T (s - c'_p) / scale
                    lo, hi = frame_box[p]
                    gap = np.maximum(np.maximum(lo - Q, Q - hi), 0.0)
                    near = np.einsum("kmi,kmi->km", gap, gap) < bound2
                    if near.any():
                        dq = part_trees[p].query(Q[near], k=1, distance_upper_bound=tau / k_s)[0]
                        dpp = np.full(near.shape, np.inf)
                        dpp[near] = k_s * dq
                        np.minimum(dp, dpp, out=dp)
                a = a - sc._gain(df, dp)
            return a + prior_many(Rs, parts)
        return f_many, f_rot, idx, aw, local, fw

    part_area = np.array([art.area[m].sum() for m in art.members])

    def prior(Rc, parts):
        """Pose prior. With the model's learned prior (:mod:`scape_core.pose_prior`): a part costs
        ``prior_weight`` x tau x (its area) x min(prior_cap, m^2 / prior_sd^2), m the Mahalanobis
        distance of its relative rotation from the learned mean. Else each part's relative rotation
        should be near that of some candidate pose: ``prior_weight`` x tau x (its area) x
        min(1, (angle to the nearest / prior_angle_deg)^2)."""
        if s.prior_weight <= 0:
            return 0.0
        if learned is not None:
            ps_ = [p for p in parts if art.parent[p] >= 0 and p != art.root]
            if not ps_:
                return 0.0
            ps_ = np.asarray(ps_)
            m2 = learned.part_squared_distances(np.einsum("pba,pbc->pac", Rc[art.parent[ps_]], Rc[ps_]), ps_)
            cost = np.minimum(s.prior_cap, m2 / s.prior_sd ** 2)
            return s.prior_weight * sc.tau * float((part_area[ps_] * cost).sum()) * (0.5 if sc.single_view else 1.0)
        if rel_cands is None:
            return 0.0
        out = 0.0
        for p in parts:
            if art.parent[p] < 0 or p == art.root:
                continue
            rel = Rc[art.parent[p]].T @ Rc[p]
            cos = (np.einsum("kab,ab->k", rel_cands[:, p], rel) - 1) / 2
            ang = np.arccos(np.clip(cos.max(), -1, 1))
            out += part_area[p] * min(1.0, (ang / np.radians(s.prior_angle_deg)) ** 2)
        return s.prior_weight * sc.tau * out * (0.5 if sc.single_view else 1.0)

    def prior_many(Rs, parts):
        """(K,) :func:`prior` of each configuration Rs (K, L, 3, 3)."""
        if s.prior_weight <= 0:
            return np.zeros(len(Rs))
        if learned is not None:
            ps_ = np.asarray([p for p in parts if art.parent[p] >= 0 and p != art.root], np.int64)
            if not len(ps_):
                return np.zeros(len(Rs))
            rel = np.einsum("kpba,kpbc->kpac", Rs[:, art.parent[ps_]], Rs[:, ps_])
            cost = np.minimum(s.prior_cap, learned.part_squared_distances(rel, ps_) / s.prior_sd ** 2)
            return s.prior_weight * sc.tau * (part_area[ps_] * cost).sum(1) * (0.5 if sc.single_view else 1.0)
        return np.array([prior(Rc, parts) for Rc in Rs])

    def prior_rot(Rb, parts, D):
        """(h,) prior(Rb with subtree(l) rotated by each of D (h, 3, 3) about l's joint, parts),
        l = parts[0], parts within subtree(l): only l's relative rotation changes."""
        l = parts[0]
        h = len(D)
        if s.prior_weight <= 0:
            return np.zeros(h)
        others = [p for p in parts if p != l]
        base = prior(Rb, others) if others else 0.0
        p = art.parent[l]
        if p < 0 or l == art.root or (learned is None and rel_cands is None):
            return np.full(h, base)
        rel = np.einsum("ba,hbc,cd->had", Rb[p], D, Rb[l])              # R_p^T (D R_l)
        if learned is not None:
            cost = np.minimum(s.prior_cap, learned.part_squared_distances(rel, l) / s.prior_sd ** 2)
        else:
            cos = (np.einsum("kab,hab->hk", rel_cands[:, l], rel) - 1) / 2
            ang = np.arccos(np.clip(cos.max(1), -1, 1))
            cost = np.minimum(1.0, (ang / np.radians(s.prior_angle_deg)) ** 2)
        return base + s.prior_weight * sc.tau * part_area[l] * cost * (0.5 if sc.single_view else 1.0)

    n_grid = len(grid)

    def search_part(R, t, l, fixed_parts, quick=False):
        """Best configuration of subtree(l), scored as a whole. Coarse hypotheses (:func:`coarse`);
        for a part with one child, a one-level look-ahead: the ``beam`` best placements of the part
        alone each get the child's best coarse configuration. The three best are refined by the
        fine grid and ICP about the joint (the subtree moving rigidly). Returns (R, score)."""
        X, _ = art.pose(R, t)
        fixed = np.concatenate([art.members[p] for p in fixed_parts]) if fixed_parts else np.zeros(0, np.int64)
        d_fixed = sc.fixed_distances(X[fixed] if len(fixed) else None)
        P = art.posed_pivots(R, t)
        c = P[l]
        scored = art.subtree(l)
        f_all_many, f_all_rot, idx, aw, local, fw = scorer(t, scored, d_fixed, c)
        configs = coarse(R, l)
        kids = art.children[l]
        if len(kids) == 1 and s.beam > 0:
            beam = 2 if quick else s.beam
            f_alone_rot = scorer(t, [l], d_fixed, c)[1]
            # every coarse configuration moves part l alone rigidly about its joint
            D_alone = np.concatenate([grid, np.reshape([Rc[l] @ R[l].T for Rc in configs[n_grid:]], (-1, 3, 3))])
            alone = f_alone_rot(R, D_alone)
            picked: list[int] = []
            for i in np.argsort(alone):
                if all(np.trace(configs[i][l] @ configs[j][l].T) < 1 + 2 * np.cos(np.radians(s.beam_separation_deg)) for j in picked):
                    picked.append(int(i))
                if len(picked) >= beam:
                    break
            k = kids[0]
            looked = []
            for i in picked:
                Rb = configs[i]
                d_b = np.minimum(d_fixed, sc.fixed_distances(art.pose_parts(Rb, t, [l], sub_members)[0]))
                f_k_many, f_k_rot = scorer(t, art.subtree(k), d_b, art.posed_pivots(Rb, t)[k])[:2]
                ck = coarse(Rb, k)
                sk = np.concatenate([f_k_rot(Rb, grid), f_k_many(ck[n_grid:])])
                looked.append(ck[int(np.argmin(sk))])
            configs = configs + looked
        scores = np.concatenate([f_all_rot(R, grid), f_all_many(configs[n_grid:])])
        best_R, best_s = R, float(scores[0])
        if quick:
            best_R, best_s = configs[int(np.argmin(scores))], float(scores.min())
        for i in ([] if quick else np.argsort(scores)[:3]):
            Rc = configs[i]
            W, NW = art.pose_parts(Rc, t, scored, sub_members)
            fs = sc.score_rotated(W, NW, aw, d_fixed, local, c, fine, fw) + prior_rot(Rc, [l], fine)
            D1 = fine[int(np.argmin(fs))]
            Dicp = icp_about(rotate_about(W, D1, c), NW @ D1.T, c, sc, local, d_fixed, s.icp_iterations, s.trim) @ D1
            for D, val in ((D1, float(fs.min())),
                           (Dicp, sc.score(rotate_about(W, Dicp, c), NW @ Dicp.T, aw, d_fixed, local, fw)
                            + prior(rotate_subtree(Rc, Dicp, st_sets[l]), [l]))):
                if val < best_s:
                    best_R, best_s = rotate_subtree(Rc, D, st_sets[l]), val
        return best_R, best_s

    n_evals = 0

    def sweep_first(R, t, quick):
        nonlocal n_evals
        placed = [art.root]
        for l in art.order:                                   # sweep 1: parents first, each with its subtree
            if l == art.root:
                continue
            R, _ = search_part(R, t, l, placed, quick)
            placed.append(l)
            n_evals += 1
        return R

    root_grid = rotation_grid(s.refine_axes, (15.0, 30.0))

    def refine_root(R, t):
        """The root part's own rotation (children keep their world rotations, their joints move
        with it), scored on the whole body, then the rigid placement of the whole posed body."""
        for _ in range(2):
            cands = []
            for D in root_grid:
                Rn = R.copy()
                Rn[art.root] = D @ R[art.root]
                cands.append(Rn)
            R = cands[int(np.argmin([total_score(Rn, t) for Rn in cands]))]
        # rigid placement of the whole posed body: pattern search on the score (1 cm / 2 deg, halved)
        best = total_score(R, t)
        for step_t, step_r in ((0.01, 2.0), (0.005, 1.0)):
            improved = True
            while improved:
                improved = False
                c = art.pose(R, t)[0].mean(0)
                for k in range(6):
                    for sgn in (1.0, -1.0):
                        if k < 3:
                            Rn, tn = R, t + sgn * step_t * np.eye(3)[k]
                        else:
                            D = rotation_from_twist(sgn * np.radians(step_r) * np.eye(3)[k - 3])
                            Rn = np.einsum("ab,lbc->lac", D, R)
                            tn = D @ (art.pivot[art.root] + t - c) + c - art.pivot[art.root]
                        v = total_score(Rn, tn)
                        if v < best - 1e-9:
                            best, R, t, improved = v, Rn, tn, True
        return R, t

    def sweep_refine(R, t):
        nonlocal n_evals
        for l in art.order:                                   # later sweeps: every part, the rest fixed
            if l == art.root:
                continue
            st = st_sets[l]
            R, _ = search_part(R, t, l, [p for p in range(L) if p not in st], False)
            n_evals += 1
        return R

    # every kept trunk placement gets a quick first sweep; the best full_searches are searched in full
    times = {"trunk": time.perf_counter() - t_start}
    def counted(fn):
        """fn's result and the part searches it ran, the counter left as it was (the same in a
        forked worker and in this process)."""
        def run(*a):
            nonlocal n_evals
            n0 = n_evals
            out = fn(*a)
            k, n_evals = n_evals - n0, n0
            return out, k
        return run

    def quick(h, R, t):
        Rq = sweep_first(R, t, quick=True)
        return total_score(Rq, t), h, Rq if s.root_before_full else R, t

    results = []
    for res, k in fork_map(counted(quick), [(h, R, t) for _, h, R, t in heads], s.workers):
        results.append(res)
        n_evals += k
    quick_scores = [float(v) for v, _, _, _ in results]
    results.sort(key=lambda x: x[0])
    times["quick"] = time.perf_counter() - t_start - sum(times.values())
    def finish(R, t):
        """The full first sweep, then (sweeps - 1) x [body size, root, refining sweep]."""
        art.scale = 1.0
        if s.root_before_full:                                # the trunk, re-placed with the quick limbs
            R, t = refine_root(R, t)
        R = sweep_first(R, t, quick=False)
        first = total_score(R, t)
        scale_scores: dict = {}
        for _ in range(max(0, s.sweeps - 1)):
            if len(s.scales) > 1:                             # body size, with the pose found held
                for k in s.scales:
                    art.scale = float(k)
                    scale_scores[float(k)] = total_score(R, t)
                art.scale = min(scale_scores, key=scale_scores.get)
            R, t = refine_root(R, t)
            R = sweep_refine(R, t)
        return total_score(R, t), first, R, t, art.scale, scale_scores

    # the best quick ones are searched in full (with the refining sweeps); the best result wins
    full = []
    for f, k in fork_map(counted(lambda R, t, h: (*finish(R, t), h)),
                          [(R, t, h) for _, h, R, t in results[: max(1, s.full_searches)]], s.workers):
        full.append(f)
        n_evals += k
    full_scores = [[float(f[1]), float(f[0])] for f in full]
    ranked = sorted(full, key=lambda f: f[0])
    _, _, R, t, art.scale, scale_scores, h = ranked[0]
    winner_scale = art.scale
    pending = list(results[max(1, s.full_searches):])

    def hypothesis(f):
        art.scale = f[4]
        return {"part_rotations": f[2], "translation": f[3], "scale": f[4], "score": float(f[0]),
                "heading_deg": 360.0 * f[6] / max(1, s.headings), "center": art.pose(f[2], f[3])[0].mean(0)}

    alts = [hypothesis(f) for f in ranked[1:]]
    art.scale = winner_scale

    def alternative(k: int) -> dict:
        """The k-th runner-up (0-based): the other hypotheses searched in full, best first, then
        the remaining quick results in their order, each searched in full on first request."""
        while k >= len(alts) and pending:
            _, hq, Rq, tq = pending.pop(0)
            alts.append(hypothesis((*finish(Rq, tq), hq)))
        art.scale = winner_scale
        return alts[k]
    times["full"] = time.perf_counter() - t_start - sum(times.values())
    best_s = total_score(R, t)
    X, _ = art.pose(R, t)
    return PoseSearchResult(R, t, X, best_s, art.scale, {
        "method": "articulated", "trunk_scores": head_scores, "heading_deg": 360.0 * h / max(1, s.headings),
        "quick_scores": quick_scores, "full_scores": full_scores, "trunk_rotations": [hd[2][art.root].tolist() for hd in heads], "part_searches": n_evals,
        "single_view": sc.single_view, "learned_prior": learned is not None, "scale": art.scale, "scale_scores": scale_scores, "stage_seconds": times, "seconds": time.perf_counter() - t_start},
        alternative, len(ranked) - 1 + len(pending))
