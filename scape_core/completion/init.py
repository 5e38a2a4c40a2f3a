"""Starts for the completion fit: part rotations from markers, and the marker-free initialisation from a scan (articulated search, whole-body pose candidates, per-limb swaps)."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import part_tree_order, vertex_part_labels
from scape_core.completion.articulated import ArticulatedTemplate
from scape_core.completion.heading_net import start_yaws
from scape_core.completion.pose_search import articulated_search
from scape_core.completion.search_settings import PoseSearchSettings, TrunkSettings
from scape_core.completion.state import CompletionState
from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_normals
from scape_core.geometry.pointcloud import is_single_view
from scape_core.geometry.rigid import procrustes, rigid_icp
from scape_core.geometry.rotations import rotation_from_twist
from scape_core.model.pose_prior import PosePrior


def init_from_markers(model: Any, ids: np.ndarray, Z: np.ndarray, min_spread: float = 0.03,
                      prior: PosePrior | None = None) -> np.ndarray:
    """Part rotations (L, 3, 3) from markers (template vertex ``ids`` (k,), positions Z (k, 3) m).

    The root: Procrustes on its own markers if it has >= 3 spread over > ``min_spread`` m, else
    on all markers; every other part with such markers gets its own Procrustes. The rest take
    their parent's rotation, times the learned mean relative rotation when a pose ``prior`` is
    given."""
    X = model.template_vertices[ids]
    Rg, _ = procrustes(X, Z)
    L = model.n_parts
    R = np.tile(Rg, (L, 1, 1))
    vp = vertex_part_labels(model)[ids]

    def spread(sel):
        if sel.sum() < 3:
            return False
        Xl = X[sel] - X[sel].mean(0)
        return np.linalg.svd(Xl, compute_uv=False)[1] / np.sqrt(sel.sum()) > min_spread / 3

    own = np.array([spread(vp == l) for l in range(L)])
    for l in np.flatnonzero(own):
        R[l], _ = procrustes(X[vp == l], Z[vp == l])
    for l in part_tree_order(model):
        p = int(model.part_parent[l])
        if not own[l] and p >= 0 and p != l:
            R[l] = R[p] if prior is None else R[p] @ prior.mean[l]
    return R


def two_sided_score(Y: np.ndarray, NY: np.ndarray, view: np.ndarray, tree: cKDTree, pts_sub: np.ndarray,
                     rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Rigidly ICP a posed model Y (n, 3) onto the scan; return (aligned Y, score m): the mean
    distance (truncated at 0.15 m) model (sensor-facing vertices) -> scan plus scan (subsample) ->
    model. Truncation rather than trimming, so that a misplaced limb still costs."""
    facing = np.flatnonzero(NY @ view > 0.2)
    if len(facing) > 3000:
        facing = rng.choice(facing, 3000, replace=False)
    P = Y[facing]
    t0 = pts_sub.mean(0) - P.mean(0)
    R1, t1, _ = rigid_icp(P + t0, tree, tree.data, iters=8)
    Ya = (Y + t0) @ R1.T + t1
    d1, _ = tree.query(Ya[facing], k=1)
    d2, _ = cKDTree(Ya).query(pts_sub, k=1)
    tm = lambda d: float(np.minimum(d, 0.15).mean())  # noqa: E731  truncated, not trimmed: keep limb evidence
    return Ya, tm(d1) + tm(d2)


def init_from_scan(model: Any, points: np.ndarray, normals: np.ndarray, tree: cKDTree, headings: int = 8,
                   seed: int = 0, pose_candidates: np.ndarray | None = None,
                   beta: np.ndarray | None = None, limb_search: bool = False,
                   method: str = "articulated", size_shape: bool = False,
                   learned_prior: bool = True,
                   fallback_above_mm: float = 100.0, free_space: Any = None,
                   free_space_weight: float = 0.0,
                   heading_estimate: Any = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Global alignment and coarse pose of the model for a scan without markers.

    ``method="articulated"`` (default): the hierarchical articulated search of
    :mod:`scape_core.completion.pose_search` (trunk placement, then every part about its joint, seeded by
    the pose candidates); the model is synthesized in the pose found and placed on the searched
    articulated template. When that hypothesis's two-sided truncated distance (model facing
    vertices -> scan + scan -> model, 0.15 m cap) exceeds ``fallback_above_mm`` (0: always), the
    whole-body candidate search below runs too and the lower distance wins (it rarely wins and
    costs about 12 s, so by default it runs only when the articulated search failed badly).
    ``method="candidates"``: whole-body hypotheses only, as follows. The up axis is the world z (the scanner convention); the heading is searched over
    ``headings`` angles about it with the template pose, then every pose of ``pose_candidates``
    (K, J, 3) joint twists (rad; e.g. the pose data set's, stored in the model) is tried at the
    best two headings. Each hypothesis is rigidly ICP-aligned (sensor-facing vertices, the sensor
    direction being the mean scan normal) and scored by the two-sided trimmed distance; the best
    wins. ``size_shape`` (articulated search, model with a shape space): the body size the search
    found becomes the starting shape (:func:`shape_for_size`), in ``info["init_shape"]``.
    ``learned_prior``: give the search the model's learned pose prior (both kinds of scan;
    :meth:`PoseSearchSettings.for_view <scape_core.completion.search_settings.PoseSearchSettings.for_view>` sets
    the rest per view); ``complete`` passes ``CompletionSettings.pose_prior > 0``.
    Returns (part rotations (L, 3, 3), vertices (n, 3) of the aligned hypothesis, info);
    for the articulated search, ``info["_runner_up"](k)`` gives the k-th runner-up hypothesis as a
    :class:`CompletionState` (``info["runners_up"]`` of them; searched in full on request) and
    ``info["_search_from"](state)`` the search run again from a state's trunk placement;
    ``complete`` pops both before it stores ``info``. ``free_space`` / ``free_space_weight``: the
    scan's :class:`~scape_core.completion.free_space.FreeSpaceMap` for the articulated search (its
    ``free_space_weight``); None: none. ``heading_estimate``: a single view's learned
    :class:`~scape_core.completion.heading_net.HeadingEstimate` (or a partial multi-view scan's); the articulated search then starts
    its trunk from the estimate's likely headings (:func:`~scape_core.completion.heading_net.start_yaws`)
    instead of ``headings`` evenly spaced ones, each also tilted by the all-around scan's tilts,
    and takes no trunk twins (``info["heading_net"]`` records the estimate)."""
    rng = np.random.default_rng(seed)
    view = normals.mean(0)
    view = view / max(np.linalg.norm(view), 1e-12)
    sub = rng.choice(len(points), min(3000, len(points)), replace=False)
    pts_sub = points[sub]
    if method == "candidates":
        return _candidates_start(model, view, tree, pts_sub, rng, headings, pose_candidates, beta, limb_search)
    if method != "articulated":
        raise InputError(f"completion settings: init.method must be 'articulated' or 'candidates', got {method!r}")
    start = ArticulatedStart(model, points, normals, tree, view, pts_sub, headings=headings, seed=seed,
                             pose_candidates=pose_candidates, beta=beta, size_shape=size_shape,
                             learned_prior=learned_prior, free_space=free_space,
                             free_space_weight=free_space_weight, heading_estimate=heading_estimate)
    r, Y, score = start.result, start.Y, start.score
    info = {**r.info, "rigid_score_mm": score * 1e3, "hypotheses": r.info["part_searches"],
            "init_shape": None if start.b_size is None else start.b_size.tolist(),
            "runners_up": r.n_alternatives, "_runner_up": start.runner_up, "_search_from": start.search_from,
            "heading_net": start.heading_info}
    info["candidates_score_mm"] = None
    if score * 1e3 <= fallback_above_mm:
        return r.part_rotations, Y, info
    # the whole-body candidate search as a fallback: keep whichever explains the scan better
    Rc_, Yc_, ic_ = init_from_scan(model, points, normals, tree, headings, seed, pose_candidates, beta,
                                   limb_search, "candidates")
    sc_c = start.two_sided(Yc_)
    info["candidates_score_mm"] = sc_c * 1e3
    if sc_c < score:
        info.update({"method": "candidates (beat the articulated search)", "rigid_score_mm": sc_c * 1e3,
                     "init_shape": None, "runners_up": 0, "_runner_up": None, "_search_from": None})
        return Rc_, Yc_, info
    return r.part_rotations, Y, info


class ArticulatedStart:
    """The articulated search's start for a scan (:func:`init_from_scan`): the model synthesized in
    the pose found, placed on the searched articulated template, its two-sided distance to the
    scan, and, on request, the runner-up hypotheses and the search run again from a fitted state.

    points, normals (p, 3) the scan; tree its k-d tree; view (3,) the unit mean scan normal;
    pts_sub (q, 3) the scan subsample the scan -> model distance uses."""

    def __init__(self, model: Any, points: np.ndarray, normals: np.ndarray, tree: cKDTree, view: np.ndarray,
                 pts_sub: np.ndarray, *, headings: int, seed: int, pose_candidates: np.ndarray | None,
                 beta: np.ndarray | None, size_shape: bool, learned_prior: bool, free_space: Any,
                 free_space_weight: float, heading_estimate: Any = None):
        self.model, self.points, self.normals = model, points, normals
        self.tree, self.view, self.pts_sub = tree, view, pts_sub
        self.beta, self.size_shape, self.free_space = beta, size_shape, free_space
        self.Rc = None if pose_candidates is None or not len(pose_candidates) else \
            np.stack([model.part_rotations(np.asarray(tw, np.float64)) for tw in pose_candidates])
        self.single = is_single_view(normals)
        knobs: dict = {}
        self.heading_info = None
        if heading_estimate is not None:
            yaws = start_yaws(heading_estimate)
            knobs["start_yaws_deg"] = tuple(float(np.degrees(a)) % 360.0 for a in yaws)
            # one or two headings instead of eight leave room for the all-around scan's tilts (deep bends)
            knobs["tilt_deg"] = TrunkSettings().tilt_deg
            knobs["flip_twins"] = 0         # the estimate tells front from back (a partial multi-view scan)
            self.heading_info = {**heading_estimate.to_dict(), "start_yaws_deg": list(knobs["start_yaws_deg"])}
        self.settings = PoseSearchSettings.for_view(
            self.single, headings=max(1, headings), seed=seed,
            free_space_weight=free_space_weight if free_space is not None else 0.0, **knobs)
        self.prior = model.pose_prior if learned_prior else None
        r = articulated_search(model, points, normals, self.Rc, self.settings, pose_prior=self.prior,
                               free_space=free_space)
        self.result = r
        self.b_size = shape_for_size(model, r.scale) if size_shape and model.has_shape_model else None
        Y = model.synthesize(r.part_rotations, beta if self.b_size is None else self.b_size)
        self.Y = Y + (r.vertices.mean(0) - Y.mean(0))
        self.score = self.two_sided(self.Y)

    def two_sided(self, Y: np.ndarray) -> float:
        """Truncated (0.15 m) mean distance model (sensor-facing vertices) -> scan plus scan
        subsample -> model (m)."""
        NY = vertex_normals(Y, self.model.faces)
        facing = NY @ self.view > 0.2 if self.single else np.ones(len(Y), bool)
        d1, _ = self.tree.query(Y[facing], k=1)
        d2, _ = cKDTree(Y).query(self.pts_sub, k=1)
        return float(np.minimum(d1, 0.15).mean() + np.minimum(d2, 0.15).mean())

    def runner_up(self, k: int) -> CompletionState:
        """The search's k-th runner-up hypothesis as a start (searched in full on request)."""
        a = self.result.alternative(k)
        b = shape_for_size(self.model, a["scale"]) if self.size_shape and self.model.has_shape_model else self.beta
        return CompletionState(a["part_rotations"], b, a["center"])

    def search_from(self, state: CompletionState) -> CompletionState:
        """The articulated search again, started from a fitted state's trunk placement (every
        part re-searched about its joint from there), keeping the state's shape."""
        R0 = np.asarray(state.part_rotations, np.float64)
        t0 = np.asarray(state.translation, np.float64) - ArticulatedTemplate(self.model).pose(R0, np.zeros(3))[0].mean(0)
        r2 = articulated_search(self.model, self.points, self.normals, self.Rc, self.settings, start=(R0, t0),
                                pose_prior=self.prior, free_space=self.free_space)
        return CompletionState(r2.part_rotations, state.shape, r2.vertices.mean(0))


def _candidates_start(model: Any, view: np.ndarray, tree: cKDTree, pts_sub: np.ndarray, rng: np.random.Generator,
                      headings: int, pose_candidates: np.ndarray | None, beta: np.ndarray | None,
                      limb_search: bool) -> tuple[np.ndarray, np.ndarray, dict]:
    """The whole-body candidate search of :func:`init_from_scan` (``method="candidates"``)."""
    F, L = model.faces, model.n_parts

    def hypothesis(twists: np.ndarray | None, a: float):
        Rz = rotation_from_twist(np.array([0.0, 0.0, a]))
        R = np.tile(Rz, (L, 1, 1)) if twists is None else model.part_rotations(twists, Rz)
        Y = model.synthesize(R, beta)
        Ya, score = two_sided_score(Y, vertex_normals(Y, F), view, tree, pts_sub, rng)
        # the rigid ICP rotation: recover it from the aligned vs unaligned vertices
        Rg, _ = procrustes(Y, Ya)
        return score, np.einsum("ab,lbc->lac", Rg, R), Ya

    n_h = max(1, headings)
    angles = [2 * np.pi * h / n_h for h in range(n_h)]
    hs = [hypothesis(None, a) for a in angles]
    scores = [h[0] for h in hs]
    best = min(hs, key=lambda h: h[0])
    tried = 1
    if pose_candidates is not None and len(pose_candidates):
        top = np.argsort(scores)[: min(2, n_h)]
        for a in (angles[i] for i in top):
            for tw in pose_candidates:
                h = hypothesis(np.asarray(tw, np.float64), a)
                tried += 1
                if h[0] < best[0]:
                    best = h
    if pose_candidates is not None and len(pose_candidates) and limb_search:
        best, n_more = _limb_search(model, best, pose_candidates, beta, view, tree, pts_sub, rng)
        tried += n_more
    score, R, Ya = best
    return R, Ya, {"heading_scores_mm": [x * 1e3 for x in scores], "heading_deg": float(np.degrees(angles[int(np.argmin(scores))])),
                   "rigid_score_mm": score * 1e3, "hypotheses": tried}


def shape_for_size(model: Any, scale: float, max_sd: float = 3.0) -> np.ndarray:
    """(d,) shape coefficients whose deformations best make the mean body ``scale`` times its
    size: least squares ``min_b ||mu + B b - scale mu||^2`` over every triangle's 9 entries (a
    uniform scale is not exactly in the PCA space; its projection also carries the proportions
    that come with size in the training people), clipped to +-max_sd standard deviations."""
    Bf = np.asarray(model.shape_basis, np.float64).reshape(len(model.shape_basis), -1)
    mu = np.asarray(model.shape_mean, np.float64).ravel()
    b = np.linalg.lstsq(Bf.T, (float(scale) - 1.0) * mu, rcond=None)[0]
    return np.clip(b, -max_sd, max_sd)


def _joint_groups(model: Any) -> list[np.ndarray]:
    """Joint index groups for the coarse pose search: the joints of the subtree below every part
    that hangs off the root or off a branching part (trunk-and-legs, each leg, each arm, head),
    larger groups first."""
    L = model.n_parts
    parent = np.asarray(model.part_parent)
    children = {l: [c for c in range(L) if parent[c] == l and c != l] for l in range(L)}

    def subtree(l):
        out, stack = [], [l]
        while stack:
            x = stack.pop()
            out.append(x)
            stack.extend(children[x])
        return out

    heads = [c for l in range(L) for c in children[l] if l == model.root or len(children[l]) >= 2]
    jc = np.asarray(model.joint_child)
    groups = [np.flatnonzero(np.isin(jc, subtree(h))) for h in heads]
    groups = [g for g in groups if len(g)]
    groups.sort(key=len, reverse=True)
    return groups


def _limb_search(model, best, pose_candidates, beta, view, tree, pts_sub, rng):
    """Coordinate descent over limb groups (:func:`_joint_groups`): each group's joint twists
    are taken from every candidate pose in turn, kept when the two-sided score improves."""
    F = model.faces
    best_tw = model.skeleton.joint_twists(best[1])
    tried = 0
    for g in _joint_groups(model):
        for tw in pose_candidates:
            trial = best_tw.copy()
            trial[g] = np.asarray(tw, np.float64)[g]
            R = model.part_rotations(trial, best[1][model.root])
            Y = model.synthesize(R, beta)
            Ya, score = two_sided_score(Y, vertex_normals(Y, F), view, tree, pts_sub, rng)
            tried += 1
            if score < best[0]:
                Rg, _ = procrustes(Y, Ya)
                best = (score, np.einsum("ab,lbc->lac", Rg, R), Ya)
                best_tw = trial
    return best, tried


def pose_candidates_from_model(model: Any) -> np.ndarray | None:
    """(K, J, 3) joint twists stored in the model (its ``pose_candidates``), or None."""
    pc = model.pose_candidates
    if pc is None or not len(pc):
        return None
    arr = np.asarray(pc, np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (model.n_joints, 3):
        return None
    return arr


def select_pose_candidates(model: Any, twists: np.ndarray, k: int = 24) -> np.ndarray:
    """Up to ``k`` diverse poses (farthest-point sampling in joint-twist space) of twists (N, J, 3)."""
    T = np.asarray(twists, np.float64).reshape(len(twists), -1)
    chosen = [0]
    d = np.linalg.norm(T - T[0], axis=1)
    while len(chosen) < min(k, len(T)):
        i = int(np.argmax(d))
        if d[i] <= 1e-9:
            break
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(T - T[i], axis=1))
    return np.asarray(twists)[chosen]
