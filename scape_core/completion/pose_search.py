"""Marker-free pose initialisation: hierarchical articulated search of a rigidly posed template.

A user with one depth image usually has no markers, and the SCAPE alternation (closest points,
part rotations, mesh) only converges from a pose that is roughly right (limbs within a few tens
of degrees). This module finds such a pose from the scan alone, with the model's own skeleton:

1. **Articulated template.** Every part of the model's template moves rigidly about the joint
   that connects it to its parent (``X_l = R_l (X0_l - c_l) + c'_l``, ``c'_l`` the joint centre
   carried by the parent), so a pose is the part rotations ``R`` (L, 3, 3) -- the same absolute
   rotations SCAPE uses -- plus the root translation.
2. **Trunk.** The trunk chain (the root part and the parts down to the first branching part:
   chest, abdomen and pelvis for the human skeleton; ``trunk.rigid="root"``: the root alone) is aligned
   rigidly, as one body, from ``trunk.headings`` yaw angles about the world up axis z (the scanner
   convention), each also tilted forward/back/sideways, by trimmed rigid ICP (full 3-D
   rotation); the best distinct placements go on. (The chest alone is too flat from the front
   to fix its tilt: its kept placements were 30-40 degrees off on held-out front scans.) On an
   all-around scan each kept placement also goes on with its root part re-aligned alone by the
   same ICP (``trunk.root_polish``): on a strong lean or bend the chain, one rigid body, sits between
   its parts' tilts, and the whole-body score below picks between the two.
3. **Limbs, coarse to fine.** Parts in tree order (parents first); each part is scored with its
   whole subtree. Hypotheses: world rotations about the part's joint (identity and a grid of
   ``GRID_AXES`` Fibonacci axes x ``GRID_ANGLES_DEG``) of the subtree's current configuration, and
   the subtree in the relative rotations of every stored pose candidate (the training poses).
   A part with one child (upper arm, thigh, ...) gets a one-level look-ahead: its ``BEAM`` best
   placements alone, each with the child's best coarse configuration, join the hypotheses (a
   straight limb cannot fit a bent one). The three best are refined by a finer grid and
   rotation-about-the-joint ICP.
4. **Selection.** Every kept trunk placement, and the best ones' twins turned 180 degrees about the
   trunk's up axis (a torso is nearly front-back symmetric, so the trunk score cannot tell them
   apart), gets a quick sweep. The ``selection.full_searches`` best are each re-placed at the root with
   their quick limbs, searched in full, sized, and refined by a second sweep (every part with the
   rest of the body held); the best result, by the whole score below with the pose prior, wins.
   (Those are the all-around defaults; a single view, which already tells front from back,
   takes no twin, no root re-placement and one full search: :meth:`PoseSearchSettings.for_view`.)
   The placements that lost stay available: ``PoseSearchResult.alternative(k)`` searches the
   k-th runner-up in full on request (``complete`` retries a fit that left the scan unexplained
   from them).

Score of a placement (lower is better; areas in m^2, distances truncated at ``scoring.truncation`` m)::

    sum_{v in part, facing the sensor} a_v min(d(v, scan), tau)                  (data supports the part)
    - sum_{s in scan} w_s [min(d_fixed(s), tau) - min(d_fixed(s), d_part(s), tau)]   (the part explains new data)

``a_v``: vertex area (the facing sum is normalised to half the part's area for a single view, so
a part cannot lower its cost by turning away); ``w_s``: the scan's area per sample; ``d_fixed``:
distance to the parts placed so far. For an all-around scan (mean scan normal near zero) every
vertex counts as facing. Plus the pose prior: with the model's learned prior
(:mod:`scape_core.model.pose_prior`) each part costs ``prior_weight * tau * area * min(PRIOR_CAP,
m^2 / PRIOR_SD^2)``, m the Mahalanobis distance of its relative rotation from the learned mean
(a body built backwards on a flipped trunk needs knees and elbows bent the wrong way: tens of
SDs); without one, a capped angle to the nearest stored pose candidate. Plus, for a single view
whose camera position is known, the free space (:mod:`scape_core.completion.free_space`): ``w_f sum_{v in
part} a_v f(v)``, f(v) how far v lies in front of the measured surface or outside the silhouette
(a part swung toward the camera, or beside the body where the camera saw the background, is
near *some* scan point but contradicts the depth image); limbs and head only, not the trunk
chain, whose misfit there is the template's body shape rather than its pose.

Cost: hypotheses that are one configuration rotated about a joint (the coarse grid, the fine
grid, a part alone in every candidate's rotation) are scored in one batch
(:meth:`~scape_core.completion.articulated.PartScorer.score_rotated`: one k-d tree of the unrotated vertices, the scan samples rotated
the other way); the subtree in every stored candidate's rotations (not one rotation about a
joint) is scored in one batch too, the scan samples carried into each part's own frame and
looked up in a tree of that part built once per search; and a scan sample whose distance to a
hypothesis's bounding box already exceeds what it could gain is not queried. All give the same
scores as one evaluation per hypothesis (tested). The independent stages (trunk starts, quick sweeps, full searches) run in forked worker processes
(``parallel.workers``), with the same result as in one. Code: :class:`PoseSearch` holds one scan's search: the data built once (articulated template,
scorer, subsampled parts, rotation grids, candidates' relative rotations, prior) and one method
per step (trunk placement, part search, sweeps, root refinement, full search, runners-up); the
body's size is an explicit ``scale`` argument of every step that poses the body (the trunk
placement and the quick sweeps run at the template's size). :func:`articulated_search` builds
one and runs it. The scores of a part's hypotheses are a
:class:`~scape_core.completion.articulated.SubtreeScorer`, the prior a
:class:`~scape_core.completion.articulated.PriorCost`.

Shapes: scan points / normals (p, 3) m; rotations (L, 3, 3); the hypotheses and the result are in
:mod:`scape_core.completion.search_results`; never imports scape_sim.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from scape_core.completion.articulated import (
    ArticulatedTemplate,
    PartScorer,
    PriorCost,
    SubtreeScorer,
    icp_about,
    relative_candidates,
    rotate_about,
    rotate_subtree,
    sample_parts,
)
from scape_core.completion.search_results import FullSearch, Placement, PoseSearchResult, heading_or_none
from scape_core.completion.search_settings import (BEAM, BEAM_SEPARATION_DEG, GRID_ANGLES_DEG, GRID_AXES,
                                                   ICP_ITERATIONS, MAX_PART_VERTICES, PRIOR_IN_TOTAL,
                                                   REFINE_ANGLES_DEG, REFINE_AXES, TRUNK_ITERATIONS,
                                                   TRUNK_POINTS, PoseSearchSettings)
from scape_core.geometry.rotations import rotation_from_twist, rotation_grid
from scape_core.parallel import fork_map

#: the body's size (relative to the template) of the trunk placement, the quick sweeps and the
#: start of every full search; a full search then tries ``selection.scales``
TEMPLATE_SIZE = 1.0

#: two placements whose root rotations differ by less than this (degrees) are one (the kept trunk
#: placements, their twins)
DISTINCT_DEG = 30.0

#: each kept trunk placement (and twin) gets this many times ``TRUNK_ITERATIONS`` ICP steps
POLISH_ITERATIONS = 3

#: look-ahead placements of a part with one child in a quick sweep
QUICK_BEAM = 2

#: coarse hypotheses of a part refined by the fine grid and ICP about its joint
REFINED_HYPOTHESES = 3

#: the root refinement: this many passes over ``REFINE_AXES`` axes x these angles (degrees)
ROOT_TURNS = 2
ROOT_TURN_DEG = (15.0, 30.0)

#: the rigid placement of the whole posed body: pattern search steps (m, degrees), then halved;
#: a step is taken when it lowers the score by more than RIGID_MIN_GAIN
RIGID_STEPS = ((0.01, 2.0), (0.005, 1.0))
RIGID_MIN_GAIN = 1e-9


def _subsample(ids: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """ids, or n of them drawn from rng (sorted) when there are more."""
    return np.sort(rng.choice(ids, n, replace=False)) if len(ids) > n else ids


class PoseSearch:
    """The articulated search of one scan (module docstring). ``__init__`` builds what every step
    shares; :meth:`run` searches once and returns the :class:`PoseSearchResult`; its runners-up
    come from :meth:`alternative` afterwards. ``n_evals``: the part searches run so far (a stage
    run in forked workers adds theirs, :meth:`counted`).

    Arguments as :func:`articulated_search`'s."""

    def __init__(self, model: Any, points: np.ndarray, normals: np.ndarray,
                 pose_candidates_R: np.ndarray | None = None, settings: PoseSearchSettings = PoseSearchSettings(),
                 pose_prior: Any = None, free_space: Any = None):
        self.t_start = time.perf_counter()
        self.s = s = settings
        rng = np.random.default_rng(s.sampling.seed)
        self.art = art = ArticulatedTemplate(model)
        self.sc = sc = PartScorer(art, np.asarray(points, np.float64), np.asarray(normals, np.float64), s, rng,
                                  free_space)
        self.trunk = art.trunk() if s.trunk.rigid == "chain" else [art.root]
        self.samples = sample_parts(art, rng, MAX_PART_VERTICES, self.trunk)
        self.grid = rotation_grid(GRID_AXES, GRID_ANGLES_DEG)
        self.fine = rotation_grid(REFINE_AXES, REFINE_ANGLES_DEG)
        self.root_grid = rotation_grid(REFINE_AXES, ROOT_TURN_DEG)
        self.rel_cands = relative_candidates(art, pose_candidates_R)
        self.learned = pose_prior if s.scoring.learned_prior else None
        self.prior = PriorCost(art, self.learned, self.rel_cands, s.scoring, sc.tau, sc.single_view)
        self.st_sets = [set(art.subtree(l)) for l in range(art.L)]
        self.scan_c = sc.S.mean(0)
        self.all_samples = np.arange(len(sc.S))
        self.d0 = sc.fixed_distances(None)
        # the trunk ICP's vertices (a subsample of the trunk's), and the root's for root_polish
        order = np.concatenate([art.members[l] for l in self.trunk])
        self.trunk_keep = np.isin(order, _subsample(order, TRUNK_POINTS, rng))
        root = art.members[art.root]
        self.root_ids = {art.root: _subsample(root, TRUNK_POINTS, rng) if s.trunk.root_polish else root}
        self.distinct_trace = 1 + 2 * np.cos(np.radians(DISTINCT_DEG))
        self.n_evals = 0
        self.alts: list[dict] = []
        self.pending: list[Placement] = []

    # ---- scores ---------------------------------------------------------------------------------

    def gather(self, R: np.ndarray, t: np.ndarray, parts, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (k, 3), normals (k, 3), areas (k,)) of the scored vertices of ``parts``."""
        X, N = self.art.pose(R, t, scale)
        idx = np.concatenate([self.samples.members[l] for l in parts])
        aw = np.concatenate([self.samples.area[l] for l in parts])
        return X[idx], N[idx], aw

    def total_score(self, R: np.ndarray, t: np.ndarray, scale: float) -> float:
        """The whole body's score, with the pose prior when ``PRIOR_IN_TOTAL``."""
        L = self.art.L
        W, NW, aw = self.gather(R, t, range(L), scale)
        fw = np.concatenate([self.samples.free[l] for l in range(L)])
        data = self.sc.score(W, NW, aw, self.sc.fixed_distances(None), np.arange(len(self.sc.S)), fw)
        return data + self.prior.total(R, range(L)) if PRIOR_IN_TOTAL else data

    def trunk_score(self, R: np.ndarray, t: np.ndarray) -> float:
        """The trunk parts' score alone (no prior, no free space), at the template's size."""
        W, NW, aw = self.gather(R, t, self.trunk, TEMPLATE_SIZE)
        return self.sc.score(W, NW, aw, self.d0, self.all_samples, np.zeros_like(aw))

    # ---- trunk placement ------------------------------------------------------------------------

    def trunk_pose(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, normals) of the trunk ICP's vertices, at the template's size."""
        X, N = self.art.pose_parts(R, t, self.trunk, self.art.members, TEMPLATE_SIZE)
        return X[self.trunk_keep], N[self.trunk_keep]

    def root_pose(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, normals) of the root's ICP vertices (``trunk.root_polish``)."""
        return self.art.pose_parts(R, t, [self.art.root], self.root_ids, TEMPLATE_SIZE)

    def rigid_icp(self, R: np.ndarray, t: np.ndarray, iters: int,
                  posed: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """Rigid ICP of the whole body, driven by the vertices ``posed(R, t)`` -> (W, NW): rotation
        about their centroid, then translation; those vertices -> scan pairs only (limbs lie near
        the trunk and would pull it). Returns (R, t)."""
        art, sc, trim = self.art, self.sc, self.s.parts.trim
        none = np.zeros(0, np.int64)
        for _ in range(iters):
            W, NW = posed(R, t)
            c = W.mean(0)
            D = icp_about(W, NW, c, sc, none, self.d0, 1, trim)
            W2 = rotate_about(W, D, c)
            d, j = sc.tree.query(W2, k=1)
            keep = d <= np.quantile(d, trim)
            dt = (sc.tree.data[j[keep]] - W2[keep]).mean(0)
            R = np.einsum("ab,lbc->lac", D, R)
            t = D @ (art.pivot[art.root] + t - c) + c + dt - art.pivot[art.root]
        return R, t

    def start_yaws_deg(self) -> list[float]:
        """The trunk's start yaws (degrees): ``trunk.start_yaws_deg``, else ``trunk.headings``
        evenly spaced from 0."""
        st = self.s.trunk
        return list(st.start_yaws_deg) if st.start_yaws_deg else [360.0 * h / st.headings for h in range(st.headings)]

    def trunk_start(self, yaw_deg: float, tilt: np.ndarray) -> Placement:
        """The trunk placed from yaw ``yaw_deg`` about z, tilted by the twist tilt (3,) rad: centred
        on the scan (its facing vertices), then rigid ICP of the trunk."""
        art, sc = self.art, self.sc
        Rg = rotation_from_twist(tilt) @ rotation_from_twist(np.array([0.0, 0.0, np.radians(yaw_deg)]))
        R = np.tile(Rg, (art.L, 1, 1))
        Xall, Nall = art.pose(R, np.zeros(3), TEMPLATE_SIZE)
        f = sc.facing(Nall)
        t = self.scan_c - Xall[f].mean(0) if f.any() else self.scan_c - Xall.mean(0)
        R, t = self.rigid_icp(R, t, TRUNK_ITERATIONS, self.trunk_pose)
        return Placement(self.trunk_score(R, t), float(yaw_deg), R, t)

    def trunk_placements(self, start: tuple[np.ndarray, np.ndarray] | None) -> list[Placement]:
        """The trunk placements that go on: the given start, or every heading x tilt
        (:meth:`trunk_start`, in the workers), the ``selection.keep_headings`` best distinct ones
        polished (:meth:`polish`) and the best ones' twins (:meth:`add_twins`)."""
        if start is not None:
            return [Placement(0.0, float("nan"), np.asarray(start[0], np.float64), np.asarray(start[1], np.float64))]
        root, st = self.art.root, self.s.trunk
        tilts = [np.zeros(3)] + [np.radians(a) * np.array(v, float) for a in st.tilt_deg
                                 for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))]
        starts = [(a, tilt) for a in self.start_yaws_deg() for tilt in tilts]
        heads = fork_map(self.trunk_start, starts, self.s.parallel.workers)
        heads.sort(key=lambda p: p.score)
        distinct: list[Placement] = []
        for hd in heads:                                       # keep placements more than 30 degrees apart
            if all(np.trace(hd.R[root] @ o.R[root].T) < self.distinct_trace for o in distinct):
                distinct.append(hd)
            if len(distinct) >= self.s.selection.keep_headings:
                break
        return self.add_twins(self.polish(distinct))

    def polish(self, distinct: list[Placement]) -> list[Placement]:
        """Each placement after longer ICP; with ``trunk.root_polish`` also after ICP of its root
        part alone (on a strong lean or bend the chain, one rigid body, sits between its parts'
        tilts)."""
        iters = POLISH_ITERATIONS * TRUNK_ITERATIONS
        heads = []
        for p in distinct:
            R, t = self.rigid_icp(p.R, p.t, iters, self.trunk_pose)
            heads.append(Placement(self.trunk_score(R, t), p.heading, R, t))
            if self.s.trunk.root_polish:
                Rr, tr = self.rigid_icp(R, t, iters, self.root_pose)
                heads.append(Placement(self.trunk_score(Rr, tr), p.heading, Rr, tr))
        return heads

    def add_twins(self, heads: list[Placement]) -> list[Placement]:
        """heads and the twins of the ``selection.flip_twins`` best, each turned 180 degrees about
        the trunk's own up axis and aligned again, where distinct from all before it: a torso is
        nearly front-back symmetric, so the trunk score barely tells a placement from its twin."""
        art, root = self.art, self.art.root
        out = list(heads)
        for p in sorted(heads, key=lambda x: x.score)[: self.s.selection.flip_twins]:
            c = self.trunk_pose(p.R, p.t)[0].mean(0)
            D = rotation_from_twist(np.pi * (p.R[root] @ art.up))
            Rf = np.einsum("ab,lbc->lac", D, p.R)
            tf = D @ (art.pivot[root] + p.t - c) + c - art.pivot[root]
            Rf, tf = self.rigid_icp(Rf, tf, POLISH_ITERATIONS * TRUNK_ITERATIONS, self.trunk_pose)
            if all(np.trace(Rf[root] @ o.R[root].T) < self.distinct_trace for o in out):
                out.append(Placement(self.trunk_score(Rf, tf), (p.heading + 180.0) % 360.0, Rf, tf))
        return out

    # ---- one part with its subtree --------------------------------------------------------------

    def coarse(self, R: np.ndarray, l: int) -> list[np.ndarray]:
        """Coarse configurations of subtree(l): the grid about l's joint (the first len(grid),
        rigid rotations of the subtree) and the subtree in every candidate's relative rotations
        (parents first)."""
        art = self.art
        configs = [rotate_subtree(R, D, self.st_sets[l]) for D in self.grid]
        if self.rel_cands is not None and art.parent[l] >= 0:
            Rn = np.repeat(R[None], len(self.rel_cands), axis=0)
            for p in art.order:
                if p in self.st_sets[l]:
                    Rn[:, p] = Rn[:, art.parent[p]] @ self.rel_cands[:, p]
            configs += list(Rn)
        return configs

    def scorer(self, t: np.ndarray, parts: list[int], d_fixed: np.ndarray, c: np.ndarray, scale: float) -> SubtreeScorer:
        """The batched scores of hypotheses for ``parts`` (:class:`SubtreeScorer`)."""
        return SubtreeScorer(self.art, self.sc, self.samples, self.prior, t, parts, d_fixed, c, scale)

    def search_part(self, R: np.ndarray, t: np.ndarray, l: int, fixed_parts: list[int], quick: bool,
                    scale: float) -> tuple[np.ndarray, float]:
        """Best configuration of subtree(l), scored as a whole, the parts ``fixed_parts`` held.
        Coarse hypotheses (:meth:`coarse`); for a part with one child, a look-ahead
        (:meth:`look_ahead`). quick: the best of those; else the best after the
        ``REFINED_HYPOTHESES`` best are refined (:meth:`refined`). Returns (R, score)."""
        art, sc = self.art, self.sc
        X, _ = art.pose(R, t, scale)
        fixed = np.concatenate([art.members[p] for p in fixed_parts]) if fixed_parts else np.zeros(0, np.int64)
        d_fixed = sc.fixed_distances(X[fixed] if len(fixed) else None)
        c = art.posed_pivots(R, t, scale)[l]
        whole = self.scorer(t, art.subtree(l), d_fixed, c, scale)
        configs = self.coarse(R, l)
        if len(art.children[l]) == 1 and BEAM > 0:
            beam = QUICK_BEAM if quick else BEAM
            configs = configs + self.look_ahead(R, t, l, configs, d_fixed, c, beam, scale)
        n_grid = len(self.grid)
        scores = np.concatenate([whole.rotated(R, self.grid), whole.many(configs[n_grid:])])
        if quick:
            return configs[int(np.argmin(scores))], float(scores.min())
        best_R, best_s = R, float(scores[0])
        for i in np.argsort(scores)[:REFINED_HYPOTHESES]:
            for D, val in self.refined(configs[i], l, whole):
                if val < best_s:
                    best_R, best_s = rotate_subtree(configs[i], D, self.st_sets[l]), val
        return best_R, best_s

    def look_ahead(self, R: np.ndarray, t: np.ndarray, l: int, configs: list[np.ndarray], d_fixed: np.ndarray,
                   c: np.ndarray, beam: int, scale: float) -> list[np.ndarray]:
        """A straight limb cannot fit a bent one: the ``beam`` best coarse placements of part l
        alone (at least ``BEAM_SEPARATION_DEG`` apart), each with l's child in its best
        coarse configuration (list of (L, 3, 3))."""
        art, sc, smp = self.art, self.sc, self.samples
        n_grid = len(self.grid)
        alone = self.scorer(t, [l], d_fixed, c, scale)
        # every coarse configuration moves part l alone rigidly about its joint
        D_alone = np.concatenate([self.grid, np.reshape([Rc[l] @ R[l].T for Rc in configs[n_grid:]], (-1, 3, 3))])
        scores = alone.rotated(R, D_alone)
        separate = 1 + 2 * np.cos(np.radians(BEAM_SEPARATION_DEG))
        picked: list[int] = []
        for i in np.argsort(scores):
            if all(np.trace(configs[i][l] @ configs[j][l].T) < separate for j in picked):
                picked.append(int(i))
            if len(picked) >= beam:
                break
        k = art.children[l][0]
        looked = []
        for i in picked:
            Rb = configs[i]
            d_b = np.minimum(d_fixed, sc.fixed_distances(art.pose_parts(Rb, t, [l], smp.members, scale)[0]))
            child = self.scorer(t, art.subtree(k), d_b, art.posed_pivots(Rb, t, scale)[k], scale)
            ck = self.coarse(Rb, k)
            sk = np.concatenate([child.rotated(Rb, self.grid), child.many(ck[n_grid:])])
            looked.append(ck[int(np.argmin(sk))])
        return looked

    def refined(self, Rc: np.ndarray, l: int, whole: SubtreeScorer) -> list[tuple[np.ndarray, float]]:
        """[(D, score)] of configuration Rc with subtree(l) (``whole.parts``) rotated by D about
        l's joint: the best of the fine grid, then that refined by ICP about the joint (the
        subtree moving rigidly); the prior of l's relative rotation alone."""
        art, sc, s = self.art, self.sc, self.s
        c, aw, local, fw, d_fixed = whole.c, whole.aw, whole.local, whole.fw, whole.d_fixed
        W, NW = art.pose_parts(Rc, whole.t, whole.parts, self.samples.members, whole.scale)
        fs = sc.score_rotated(W, NW, aw, d_fixed, local, c, self.fine, fw) + self.prior.rotated(Rc, [l], self.fine)
        D1 = self.fine[int(np.argmin(fs))]
        Dicp = icp_about(rotate_about(W, D1, c), NW @ D1.T, c, sc, local, d_fixed, ICP_ITERATIONS,
                         s.parts.trim) @ D1
        v_icp = (sc.score(rotate_about(W, Dicp, c), NW @ Dicp.T, aw, d_fixed, local, fw)
                 + self.prior.total(rotate_subtree(Rc, Dicp, self.st_sets[l]), [l]))
        return [(D1, float(fs.min())), (Dicp, v_icp)]

    # ---- sweeps and the root --------------------------------------------------------------------

    def sweep_first(self, R: np.ndarray, t: np.ndarray, quick: bool, scale: float) -> np.ndarray:
        """The first sweep: every part after the root, parents first, each with its subtree, the
        parts placed before it held."""
        placed = [self.art.root]
        for l in self.art.order:
            if l == self.art.root:
                continue
            R, _ = self.search_part(R, t, l, placed, quick, scale)
            placed.append(l)
            self.n_evals += 1
        return R

    def sweep_refine(self, R: np.ndarray, t: np.ndarray, scale: float) -> np.ndarray:
        """A refining sweep: every part after the root with its subtree, the rest of the body held."""
        art = self.art
        for l in art.order:
            if l == art.root:
                continue
            st = self.st_sets[l]
            R, _ = self.search_part(R, t, l, [p for p in range(art.L) if p not in st], False, scale)
            self.n_evals += 1
        return R

    def refine_root(self, R: np.ndarray, t: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """The root part's own rotation (children keep their world rotations, their joints move
        with it), scored on the whole body, then the rigid placement of the whole posed body
        (:meth:`place_rigidly`). Returns (R, t)."""
        root = self.art.root
        for _ in range(ROOT_TURNS):
            cands = []
            for D in self.root_grid:
                Rn = R.copy()
                Rn[root] = D @ R[root]
                cands.append(Rn)
            R = cands[int(np.argmin([self.total_score(Rn, t, scale) for Rn in cands]))]
        return self.place_rigidly(R, t, scale)

    def place_rigidly(self, R: np.ndarray, t: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """Pattern search on the whole body's score over its rigid placement: steps of
        ``RIGID_STEPS`` along and about the axes (about the posed body's centroid), each kept
        while it lowers the score. Returns (R, t)."""
        art = self.art
        best = self.total_score(R, t, scale)
        for step_t, step_r in RIGID_STEPS:
            improved = True
            while improved:
                improved = False
                c = art.pose(R, t, scale)[0].mean(0)
                for k in range(6):
                    for sgn in (1.0, -1.0):
                        if k < 3:
                            Rn, tn = R, t + sgn * step_t * np.eye(3)[k]
                        else:
                            D = rotation_from_twist(sgn * np.radians(step_r) * np.eye(3)[k - 3])
                            Rn = np.einsum("ab,lbc->lac", D, R)
                            tn = D @ (art.pivot[art.root] + t - c) + c - art.pivot[art.root]
                        v = self.total_score(Rn, tn, scale)
                        if v < best - RIGID_MIN_GAIN:
                            best, R, t, improved = v, Rn, tn, True
        return R, t

    # ---- stages ---------------------------------------------------------------------------------

    def counted(self, fn: Callable, *args: Any) -> tuple[Any, int]:
        """(fn(*args), the part searches it ran), ``n_evals`` left as it was: the same in a forked
        worker and in this process, so that the caller adds the count either way (:meth:`stage`)."""
        n0 = self.n_evals
        out = fn(*args)
        k, self.n_evals = self.n_evals - n0, n0
        return out, k

    def stage(self, fn: Callable, items: list) -> list:
        """[fn(x) for x in items] in the workers (``parallel.workers``), their part searches counted."""
        out = []
        for res, k in fork_map(self.counted, [(fn, x) for x in items], self.s.parallel.workers):
            out.append(res)
            self.n_evals += k
        return out

    def quick(self, p: Placement) -> Placement:
        """A trunk placement after a quick first sweep (look-ahead beam 2, no refinement), scored
        on the whole body; it keeps the quick limbs for the full search when
        ``selection.root_before_full``."""
        Rq = self.sweep_first(p.R, p.t, True, TEMPLATE_SIZE)
        R = Rq if self.s.selection.root_before_full else p.R
        return Placement(self.total_score(Rq, p.t, TEMPLATE_SIZE), p.heading, R, p.t)

    def full(self, p: Placement) -> FullSearch:
        """The full search of a placement: the root re-placed with its limbs
        (``selection.root_before_full``), the full first sweep, then (``selection.sweeps`` - 1) x
        [body size with the pose held, root, refining sweep]."""
        sel = self.s.selection
        R, t, scale = p.R, p.t, TEMPLATE_SIZE
        if sel.root_before_full:
            R, t = self.refine_root(R, t, scale)
        R = self.sweep_first(R, t, False, scale)
        first = self.total_score(R, t, scale)
        scale_scores: dict = {}
        for _ in range(sel.sweeps - 1):
            if len(sel.scales) > 1:
                for k in sel.scales:
                    scale_scores[float(k)] = self.total_score(R, t, float(k))
                scale = min(scale_scores, key=scale_scores.get)
            R, t = self.refine_root(R, t, scale)
            R = self.sweep_refine(R, t, scale)
        return FullSearch(self.total_score(R, t, scale), first, R, t, scale, scale_scores, p.heading)

    def hypothesis(self, f: FullSearch) -> dict:
        """A full search as ``PoseSearchResult.alternative`` gives it."""
        return {"part_rotations": f.R, "translation": f.t, "scale": f.scale, "score": float(f.score),
                "heading_deg": heading_or_none(f.heading),
                "center": self.art.pose(f.R, f.t, f.scale)[0].mean(0)}

    def alternative(self, k: int) -> dict:
        """The k-th runner-up (0-based) of :meth:`run`: the other hypotheses searched in full,
        best first, then the remaining quick results in their order, each searched in full on
        first request."""
        while k >= len(self.alts) and self.pending:
            self.alts.append(self.hypothesis(self.full(self.pending.pop(0))))
        return self.alts[k]

    def run(self, start: tuple[np.ndarray, np.ndarray] | None = None) -> PoseSearchResult:
        """The search (module docstring): the trunk placements (or the given ``start``), every one
        quickly swept, the ``selection.full_searches`` best searched in full; the best wins, the
        rest wait for :meth:`alternative`."""
        art, sel = self.art, self.s.selection
        heads = self.trunk_placements(start)
        head_scores = [[heading_or_none(p.heading), float(p.score)] for p in heads]
        times = {"trunk": time.perf_counter() - self.t_start}
        results = self.stage(self.quick, heads)
        quick_scores = [float(p.score) for p in results]
        results.sort(key=lambda p: p.score)
        times["quick"] = time.perf_counter() - self.t_start - sum(times.values())
        full = self.stage(self.full, results[: sel.full_searches])
        full_scores = [[float(f.first), float(f.score)] for f in full]
        ranked = sorted(full, key=lambda f: f.score)
        win = ranked[0]
        self.pending = list(results[sel.full_searches:])
        self.alts = [self.hypothesis(f) for f in ranked[1:]]
        times["full"] = time.perf_counter() - self.t_start - sum(times.values())
        best_s = self.total_score(win.R, win.t, win.scale)
        X, _ = art.pose(win.R, win.t, win.scale)
        return PoseSearchResult(win.R, win.t, X, best_s, win.scale, {
            "method": "articulated", "trunk_scores": head_scores,
            "heading_deg": heading_or_none(win.heading), "start_yaws_deg": self.start_yaws_deg(), "quick_scores": quick_scores,
            "full_scores": full_scores, "trunk_rotations": [p.R[art.root].tolist() for p in heads],
            "part_searches": self.n_evals, "single_view": self.sc.single_view,
            "learned_prior": self.learned is not None, "scale": win.scale, "scale_scores": win.scale_scores,
            "stage_seconds": times, "seconds": time.perf_counter() - self.t_start},
            self.alternative, len(ranked) - 1 + len(self.pending))


def articulated_search(model: Any, points: np.ndarray, normals: np.ndarray,
                       pose_candidates_R: np.ndarray | None = None,
                       settings: PoseSearchSettings = PoseSearchSettings(),
                       start: tuple[np.ndarray, np.ndarray] | None = None,
                       pose_prior: Any = None, free_space: Any = None) -> PoseSearchResult:
    """Find the model's part rotations and placement for a scan without markers (module docstring).

    points, normals (p, 3): the scan (normals towards the sensor); pose_candidates_R (K, L, 3, 3):
    absolute part rotations of candidate poses (e.g. the training poses), whose relative joint
    rotations seed the per-part search; None: the grid alone. pose_prior: the model's learned
    :class:`~scape_core.model.pose_prior.PosePrior` (see ``scoring.learned_prior`` in the
    settings); start: a given trunk placement (R (L, 3, 3), t (3,)) instead of the heading search;
    free_space: the scan's :class:`~scape_core.completion.free_space.FreeSpaceMap` (a single view
    whose sensor position is known): every placement also pays for its area in the free space the
    scan saw (``scoring.free_space_weight``). The result's runners-up come from the
    :class:`PoseSearch` that found it (``alternative``)."""
    return PoseSearch(model, points, normals, pose_candidates_R, settings, pose_prior, free_space).run(start)
