"""One completion fit (:class:`CompletionFit`: the initialisation, the markers-only phase, the
correspondence rounds, the Gauss-Newton stage, the result and its diagnostics) and
:func:`fit_once`, which runs one and then, where its result asks for them, the retries from other
starts (:mod:`scape_core.completion.retries`) and the continuation
(:mod:`scape_core.completion.continuation`); both refit the scan through :class:`Refit`, that is
through :func:`fit_once` again."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Mapping

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import (
    AlternationProblem,
    CompletionModel,
    part_rotations_from_edges,
    part_tree_order,
    vertex_part_labels,
)
from scape_core.completion.continuation import Continuation, continuation_steps
from scape_core.completion.gauss_newton import gauss_newton_fit
from scape_core.completion.init import (
    init_from_markers,
    init_from_scan,
    pose_candidates_from_model,
)
from scape_core.completion.marker_map import (
    marker_arrays,
    marker_map_from_model,
    validate_marker_map,
)
from scape_core.completion.objective import (
    TRUNCATE_M,
    is_misfit,
    model_void,
)
from scape_core.completion.retries import Retries
from scape_core.completion.scan_terms import (
    check_scan,
    plane_targets,
    scan_correspondences,
)
from scape_core.completion.settings import (
    CompletionSettings,
    INIT_POINTS,
    INIT_SCORE_WARN,
    INIT_SHAPE_FROM_SIZE,
    MIN_COVERAGE,
    OUTLIER_FACTOR,
    PLANE_BLEND,
    POSE_MARKER_WEIGHT,
    normal_cos_for,
)
from scape_core.completion.state import Completion, CompletionState
from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_areas, vertex_normals
from scape_core.model.deformation import edges_from_transforms

log = logging.getLogger(__name__)


def fit_once(model: Any, markers: Mapping[str, Any] | None, scan_points: np.ndarray | None,
         scan_normals: np.ndarray | None, *, marker_map: Mapping[str, int] | None, init: CompletionState | None,
         fixed_shape: np.ndarray | None, pose_candidates: np.ndarray | None, settings: CompletionSettings,
         scan_tree: cKDTree | None = None, free_space: Any = None, heading: Any = None,
         learned_markers: Any = None, progress: Callable[[int, int, str], None] | None = None) -> Completion:
    """:func:`complete` without logging its warnings (the retry and the continuation call it);
    ``free_space``: the scan's :class:`~scape_core.completion.free_space.FreeSpaceMap` (a single view with a
    known sensor position), or None. ``heading``: the scan's learned
    :class:`~scape_core.completion.heading_net.HeadingEstimate` (``complete`` makes it once, before
    any worker process forks: torch's thread pool does not survive a fork), or None.
    ``learned_markers``: the scan's :class:`~scape_core.completion.marker_net.MarkerEstimate` (made
    by ``complete`` likewise), the start of ``init.method = "learned"``, or None.
    ``scan_tree``: a k-d tree of ``scan_points`` already built (the retry and the continuation
    refit the same scan many times; an all-around scan's tree takes about 0.15 s to build).

    One :class:`CompletionFit`; a marker-free self-initialised fit that leaves the scan
    unexplained is then retried from other starts (:func:`retry_from_other_starts`), and a
    self-initialised scan fit is continued (:func:`continue_fit`, see :meth:`CompletionFit.continues`).
    ``progress``: optional ``progress(done, total, what)`` over :meth:`CompletionFit.planned_steps`
    (done = 0 at the start, total at the end; a step the fit turns out not to need is passed over)."""
    fit = CompletionFit(model, markers, scan_points, scan_normals, marker_map=marker_map, init=init,
                        fixed_shape=fixed_shape, pose_candidates=pose_candidates, settings=settings,
                        scan_tree=scan_tree, free_space=free_space, heading=heading,
                        learned_markers=learned_markers)
    steps = fit.planned_steps()

    def step(name: str) -> None:
        if progress:
            progress(steps.index(name) if name in steps else len(steps), len(steps), name)

    step(steps[0])
    result = fit.run(started=lambda: step(steps[1]))
    starts, search_again = fit.retry_starts(result)
    if starts or search_again is not None:
        step(RETRY_STEP)
        result = retry_from_other_starts(result, starts, model, fit.scan, marker_map, fixed_shape, pose_candidates,
                                         fit.settings, fit.t_start, search_from=search_again, scan_tree=fit.tree,
                                         free_space=free_space)
    if fit.continues(result):
        result = continue_fit(result, model, markers, fit.scan, marker_map, fixed_shape, pose_candidates,
                              fit.settings, fit.t_start, scan_tree=fit.tree, free_space=free_space,
                              on_step=step if progress else None)
    step("done")
    return result


#: (a)+(b) steps of the pose phase on the learned markers (shape held), and its stopping tolerance
LEARNED_POSE_STEPS = 6
LEARNED_TOLERANCE = 1e-3


#: the name of the retries' step (:meth:`CompletionFit.planned_steps`)
RETRY_STEP = "retries from other starts"


@dataclass(frozen=True, eq=False)
class Refit:
    """:func:`fit_once` of one scan again, from a given state with given settings: the inputs
    those fits share. ``refit(state, settings) -> Completion``; points (k, 3) m, normals (k, 3)
    unit; ``scan_tree`` a k-d tree of the points (or None: each fit builds its own)."""

    model: Any
    markers: Mapping[str, Any] | None
    points: np.ndarray
    normals: np.ndarray
    marker_map: Mapping[str, int] | None
    fixed_shape: np.ndarray | None
    pose_candidates: np.ndarray | None
    scan_tree: cKDTree | None = None
    free_space: Any = None

    def __call__(self, state: CompletionState, settings: CompletionSettings) -> Completion:
        return fit_once(self.model, self.markers, self.points, self.normals, marker_map=self.marker_map,
                        init=state, fixed_shape=self.fixed_shape, pose_candidates=self.pose_candidates,
                        settings=settings, scan_tree=self.scan_tree, free_space=self.free_space)


def continue_fit(first: Completion, model: Any, markers, scan, marker_map, fixed_shape, pose_candidates,
                 s: CompletionSettings, t_start: float, scan_tree: cKDTree | None = None,
                 free_space: Any = None, on_step: Callable[[str], None] | None = None) -> Completion:
    """The :class:`~scape_core.completion.continuation.Continuation` of the scan fit ``first``
    (``scan``: (points (k, 3) m, unit normals (k, 3))), its chunks and part hop refitted by
    :func:`fit_once`; ``t_start``: the :func:`time.perf_counter` its ``seconds`` count from;
    ``on_step``: told each step's name as it begins."""
    P, N = scan
    refit = Refit(model, markers, P, N, marker_map, fixed_shape, pose_candidates, scan_tree, free_space)
    return Continuation(refit, model, bool(markers), P, N, s, t_start, on_step=on_step).run(first)


def retry_from_other_starts(first: Completion, starts: list, model: Any, scan, marker_map,
                            fixed_shape, pose_candidates, s: CompletionSettings, t_start: float,
                            search_from=None, scan_tree: cKDTree | None = None,
                            free_space: Any = None) -> Completion:
    """The :class:`~scape_core.completion.retries.Retries` of the marker-free scan fit ``first``
    from ``starts`` ((label, () -> CompletionState)) and, given ``search_from``, the search from
    the fit; each try a :func:`fit_once` of ``scan`` (points (k, 3) m, unit normals (k, 3))."""
    P, N = scan
    refit = Refit(model, None, P, N, marker_map, fixed_shape, pose_candidates, scan_tree, free_space)
    return Retries(first, refit, s, t_start, search_from).run(starts)


class CompletionFit:
    """One fit of ``model`` to markers and/or a scan (the arguments of :func:`fit_once`).

    The constructor checks the inputs and builds what the fit's steps share: the model's arrays
    (:class:`CompletionModel`), the alternation problems with the shape free and held, the marker
    ids (l,) and positions (l, 3) m, the checked scan (points (k, 3) m, unit normals (k, 3)), its
    k-d tree and the subsample of scan points that pull model vertices. :meth:`run` initialises,
    fits (markers alone, then the scan's correspondence rounds) and returns the
    :class:`Completion`; the retries and the continuation are :func:`fit_once`'s."""

    def __init__(self, model: Any, markers: Mapping[str, Any] | None, scan_points: np.ndarray | None,
                 scan_normals: np.ndarray | None, *, marker_map: Mapping[str, int] | None,
                 init: CompletionState | None, fixed_shape: np.ndarray | None, pose_candidates: np.ndarray | None,
                 settings: CompletionSettings, scan_tree: cKDTree | None = None, free_space: Any = None,
                 heading: Any = None, learned_markers: Any = None):
        self.t_start = time.perf_counter()
        s = settings
        n = model.n_vertices
        self.model, self.init, self.pose_candidates, self.free_space = model, init, pose_candidates, free_space
        self.heading = heading
        self.learned_markers = learned_markers
        self.warnings: list[str] = []
        mm = dict(marker_map) if marker_map is not None else marker_map_from_model(model)
        if marker_map is not None:
            mm = validate_marker_map(mm, n)
        self.marker_map = mm
        self.m_ids, self.Zm, _ = marker_arrays(markers, mm, n)
        self.scan = scan = check_scan(scan_points, scan_normals)
        if scan is not None and len(self.m_ids) and s.weights.scan_marker is not None:
            s = s.merged({"weights": {"marker": s.weights.scan_marker}})      # markers beside a scan weigh less
        self.settings = s
        if scan is None and len(self.m_ids) == 0:
            raise InputError("nothing to complete from: give markers and/or a scan")
        if scan is None and len(self.m_ids) < s.checks.min_markers:
            raise InputError(f"{len(self.m_ids)} marker(s): markers-only completion needs at least {s.checks.min_markers}")
        if scan is not None and len(scan[0]) < 100:
            raise InputError(f"the scan has {len(scan[0])} points: too few to complete a body from (at least 100)")
        if fixed_shape is not None:
            fixed_shape = np.asarray(fixed_shape, np.float64).reshape(-1)
            if not model.has_shape_model:
                raise InputError("fixed_shape given but the model has no shape model")
            if len(fixed_shape) != len(model.shape_basis) or not np.isfinite(fixed_shape).all():
                raise InputError(f"fixed_shape must be {len(model.shape_basis)} finite coefficients")
        self.fixed_shape = fixed_shape
        if not model.has_shape_model:
            self.warnings.append("the model has no shape space (learned from one person): the template's body "
                                 "shape is used")
        self.mdl = mdl = CompletionModel(model, fixed_shape)
        self.prob = AlternationProblem(mdl, s.weights.shape_prior, model.has_shape_model and fixed_shape is None)
        self.prob_fixed = AlternationProblem(mdl, s.weights.shape_prior, False)
        self.beta = None if not model.has_shape_model else (fixed_shape.copy() if fixed_shape is not None
                                                            else np.zeros(mdl.d))
        self.diag: dict[str, Any] = {"n_markers": int(len(self.m_ids)),
                                     "n_scan_points": 0 if scan is None else int(len(scan[0])),
                                     "shape_fitted": bool(self.prob.free)}
        self.it_log: list[dict] = []
        self.pose_prior = model.pose_prior if s.weights.pose_prior > 0 else None
        self.diag["pose_prior"] = self.pose_prior is not None
        self.t_init = time.perf_counter()        # the initialisation's time includes the scan's tree
        self.tree = self.sub = self.cos_min = self.rng = None
        self.runner_up = self.search_from = None
        self.gate: float | None = None              # the Gauss-Newton stage's distance gate (m)
        if scan is not None:
            P, N = scan
            self.tree = scan_tree if scan_tree is not None else cKDTree(P)
            self.cos_min = normal_cos_for(s, N)
            self.diag["normal_cos"] = self.cos_min
            self.rng = np.random.default_rng(s.seed)
            self.sub = np.arange(len(P)) if len(P) <= s.correspondences.scan_subsample else \
                np.sort(self.rng.choice(len(P), s.correspondences.scan_subsample, replace=False))
        self.tree_order = part_tree_order(model)

    # ---- the fit -------------------------------------------------------------------------
    def run(self, started: Callable[[], None] | None = None) -> Completion:
        """Initialise, fit (markers alone; with a scan, first the markers alone where they made
        the start, then the scan's rounds) and return the completion with its diagnostics;
        ``started`` (optional) is called once the initialisation is done."""
        R, Y, beta = self.initialise()
        if started:
            started()
        if self.scan is None:
            Y, R, beta, converged = self.fit_markers(R, beta)
        else:
            if Y is None:  # markers + scan: first fit the markers alone (the pose above all)
                Y, R, beta, _ = self.fit_markers(R, beta)
            Y, R, beta, converged = self.fit_scan(Y, R, beta)
        return self.result(Y, R, beta, converged)

    def initialise(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The start: part rotations R (L, 3, 3), the mesh Y (n, 3) m (None where the
        markers-only phase makes it) and the shape beta (d,) or None; from the given ``init``,
        else the markers, else the scan (:meth:`initialise_from_scan`)."""
        model, init, beta = self.model, self.init, self.beta
        if init is not None:
            R = np.asarray(init.part_rotations, np.float64)
            if R.shape != (model.n_parts, 3, 3):
                raise InputError(f"init part rotations must be ({model.n_parts}, 3, 3), got {R.shape}")
            if init.shape is not None and beta is not None and self.fixed_shape is None:
                beta = np.asarray(init.shape, np.float64).copy()
            Y = model.synthesize(R, beta if model.has_shape_model else None,
                                 translation=np.asarray(init.translation, np.float64))
            self.diag["init"] = "given"
        elif len(self.m_ids):
            R = init_from_markers(model, self.m_ids, self.Zm, prior=self.pose_prior)
            Y = None
            self.diag["init"] = "markers"
        else:
            R, Y, beta = self.initialise_from_scan(beta)
        self.diag["seconds_init"] = time.perf_counter() - self.t_init
        return R, Y, beta

    def initialise_from_scan(self, beta: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The marker-free start (:func:`init_from_scan`, on ``init_points`` of the scan's points
        at most): (R (L, 3, 3), Y (n, 3) m, beta). Keeps the search's runner-up and
        search-from-a-fit functions for the retries; records ``diagnostics["init_info"]``."""
        s, model, (P, N) = self.settings, self.model, self.scan
        if s.init.method == "learned" and self.learned_markers is not None:
            return self.initialise_from_learned_markers(beta)
        pc = self.pose_candidates if self.pose_candidates is not None else pose_candidates_from_model(model)
        if len(P) > INIT_POINTS:                 # the coarse search needs far fewer points than the fit
            keep = np.sort(self.rng.choice(len(P), INIT_POINTS, replace=False))
            Pi, Ni, tree_i = P[keep], N[keep], cKDTree(P[keep])
        else:
            Pi, Ni, tree_i = P, N, self.tree
        R, Y, info = init_from_scan(model, Pi, Ni, tree_i, s.init.headings, s.seed, pc, beta, False, s.init.method,
                                    size_shape=INIT_SHAPE_FROM_SIZE and self.prob.free,
                                    learned_prior=self.pose_prior is not None,
                                    fallback_above_mm=s.init.fallback_above * 1e3,
                                    free_space=self.free_space, free_space_weight=s.free_space.weight,
                                    heading_estimate=self.heading)
        self.runner_up = info.pop("_runner_up", None)
        self.search_from = info.pop("_search_from", None)
        if info.get("init_shape") is not None:
            beta = np.asarray(info["init_shape"], np.float64)
        if info["rigid_score_mm"] > INIT_SCORE_WARN * 1e3:
            self.warnings.append(f"the automatic initialisation found no pose that explains the scan well (score "
                                 f"{info['rigid_score_mm']:.0f} mm): the pose is likely wrong; give a few markers")
        self.diag["init"] = "scan"
        self.diag["init_info"] = info
        return R, Y, beta

    def initialise_from_learned_markers(self, beta: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The learned start (``init.method = "learned"``): the estimated markers of the model's
        marker map (:mod:`scape_core.completion.marker_net`) place the model as markers do
        (:func:`init_from_markers`, then at most ``LEARNED_POSE_STEPS`` steps of the markers-only
        pose phase, the shape held, each marker weighted by its held-out reliability,
        :meth:`~scape_core.completion.marker_net.MarkerEstimate.weights`), and are dropped for the
        scan fit. No search runs, so there are no runners-up to retry from (``complete`` fits
        again with the search when the whole fit leaves the scan unexplained). Returns (R (L, 3,
        3), Y (n, 3) m, beta)."""
        est, mm = self.learned_markers, self.marker_map
        names = [k for k in est.names if k in mm]
        if len(names) < self.settings.checks.min_markers:
            raise InputError(f"init.method 'learned': the model's marker map has {len(names)} of the "
                             f"{len(est.names)} learned markers (at least {self.settings.checks.min_markers} needed)")
        pos = dict(zip(est.names, est.positions))
        rel = dict(zip(est.names, est.weights()))
        ids = np.array([mm[k] for k in names], np.int64)
        Z = np.array([pos[k] for k in names], np.float64)
        saved, (self.m_ids, self.Zm) = (self.m_ids, self.Zm), (ids, Z)
        try:
            R = init_from_markers(self.model, ids, Z, prior=self.pose_prior)
            w = POSE_MARKER_WEIGHT * np.array([rel[k] for k in names])
            solver = self.model.solver.with_points(ids, w)
            E_prev = np.inf
            for _ in range(LEARNED_POSE_STEPS):
                Y, _, R, E = self.step(solver, ids, w, Z, R, beta, "learned markers: pose", free=False,
                                       marker_w=POSE_MARKER_WEIGHT)
                if abs(E_prev - E) <= LEARNED_TOLERANCE * max(abs(E), 1e-30):
                    break
                E_prev = E
        finally:
            self.m_ids, self.Zm = saved
        self.diag["init"] = "learned markers"
        self.diag["init_info"] = {"method": "learned markers", "markers": int(len(ids)), **est.to_dict(),
                                  "runners_up": 0, "heading_net": None}
        return R, Y, beta

    def step(self, solver, ids: np.ndarray, w: np.ndarray, Z: np.ndarray, R: np.ndarray,
             beta_prev: np.ndarray | None, stage: str, free: bool = True, marker_w: float | None = None):
        """One alternation step: (b) Y and beta given R (beta held unless ``free``), then (a) R
        given Y; vertices ``ids`` pulled to Z (len(ids), 3) m with weights w by the prefactored
        ``solver``; ``marker_w`` (default the marker weight) scales the pose prior. Logs the
        step; returns (Y (n, 3) m, beta, R (L, 3, 3), energy)."""
        s, mdl = self.settings, self.mdl
        marker_w = s.weights.marker if marker_w is None else marker_w
        u = mdl.unrotated(R)
        if free:
            Y, b, E = self.prob.solve_b(solver, R, ids, w, Z, u, beta_prev)
        else:
            Y, _, E = self.prob_fixed.solve_b(solver, R, ids, w, Z, u, beta_prev)
            b = beta_prev
        S = mdl.S(b)
        a = u if S is None else edges_from_transforms(S, u)
        R = part_rotations_from_edges(Y, a, mdl.F, mdl.parts, mdl.L, self.tree_order, self.model.part_parent,
                                      self.pose_prior, s.weights.pose_prior * marker_w, s.weights.template_pose_prior)
        res = np.linalg.norm(Y[ids] - Z, axis=1) if len(ids) else np.zeros(0)
        self.it_log.append({"iteration": len(self.it_log), "stage": stage, "energy": E,
                            "constraint_rms_mm": float(np.sqrt((res ** 2).mean()) * 1e3) if len(res) else 0.0,
                            "seconds": time.perf_counter() - self.t_start})
        return Y, b, R, E

    def fit_markers(self, R: np.ndarray, beta: np.ndarray | None):
        """Markers alone: a pose phase (shape held, stiff markers, one solve per step), then the
        joint pose + shape phase with the marker weight w_Z; one factorization per phase.
        Returns (Y (n, 3) m, R, beta, whether the second phase converged)."""
        s, m_ids, Zm = self.settings, self.m_ids, self.Zm
        base_solver = self.model.solver
        E_prev = np.inf
        w = np.full(len(m_ids), POSE_MARKER_WEIGHT)
        solver = base_solver.with_points(m_ids, w)
        for _ in range(s.alternation.pose_iterations):
            Y, _, R, E = self.step(solver, m_ids, w, Zm, R, beta, "markers: pose", free=False,
                                   marker_w=POSE_MARKER_WEIGHT)
            if abs(E_prev - E) <= s.alternation.tolerance * max(abs(E), 1e-30):
                break
            E_prev = E
        w = np.full(len(m_ids), s.weights.marker)
        solver = base_solver.with_points(m_ids, w) if s.weights.marker != POSE_MARKER_WEIGHT else solver
        E_prev = np.inf
        converged = False
        for _ in range(s.alternation.max_iterations):
            Y, b, R, E = self.step(solver, m_ids, w, Zm, R, beta, "markers: pose + shape")
            if b is not None:
                beta = b
            if abs(E_prev - E) <= s.alternation.tolerance * max(abs(E), 1e-30):
                converged = True
                break
            E_prev = E
        return Y, R, beta, converged

    def shrunk_gate(self, gate: float, info: dict) -> float:
        """The correspondence distance gate (m) after a set with ``info``: ``outlier_factor`` x its
        median distance where it has one, never above ``gate`` nor below ``min_distance``."""
        s = self.settings
        if np.isfinite(info["median_mm"]):
            return max(s.correspondences.min_distance, min(gate, OUTLIER_FACTOR * info["median_mm"] * 1e-3))
        return gate

    def fit_scan(self, Y: np.ndarray, R: np.ndarray, beta: np.ndarray | None):
        """The scan's part of the fit from mesh Y (n, 3) m, R (L, 3, 3) and beta: the Gauss-Newton
        stage (a given start only), then the correspondence rounds, each re-finding the
        correspondences and running ``inner_iterations`` steps on one factorization, until
        ``converged_rounds`` rounds in a row meet the tolerance; then :meth:`scan_diagnostics`.
        Returns (Y, R, beta, converged)."""
        s, m_ids, Zm, (P, N) = self.settings, self.m_ids, self.Zm, self.scan
        max_d = s.correspondences.max_distance
        if s.continuation.gauss_newton_iterations > 0 and self.init is not None:
            Y, R, beta, max_d = self.gauss_newton_stage(R, beta, Y, max_d)
        E_prev = np.inf
        converged = False
        calm = 0                    # rounds in a row that met the convergence test
        rounds = s.alternation.correspondence_rounds
        if len(m_ids) and self.init is None and s.alternation.marker_scan_rounds is not None and s.continuation.gauss_newton_iterations > 0 \
                and s.continuation.rounds > 0:
            rounds = s.alternation.marker_scan_rounds   # the markers set the pose; the continuation's Gauss-Newton does the rest
        for rnd in range(rounds):
            NY = vertex_normals(Y, self.mdl.F)
            c_ids, cP, cN, info = scan_correspondences(Y, NY, P, N, self.tree, self.sub, max_d, self.cos_min)
            if len(c_ids) < 30:
                raise InputError(f"the scan matches only {len(c_ids)} model vertices: it covers almost nothing "
                                 "of the body (or is far from where the model can reach)")
            ids = np.concatenate([c_ids, m_ids])
            w = np.concatenate([np.full(len(c_ids), s.weights.scan), np.full(len(m_ids), s.weights.marker)])
            solver = self.model.solver.with_points(ids, w)
            for inner in range(s.alternation.inner_iterations):
                Z = np.concatenate([plane_targets(Y, c_ids, cP, cN, PLANE_BLEND), Zm]) if len(m_ids) \
                    else plane_targets(Y, c_ids, cP, cN, PLANE_BLEND)
                Y, b, R, E = self.step(solver, ids, w, Z, R, beta, f"scan round {rnd}",
                                       free=inner == 0 or not s.alternation.shape_first_step_only)
                beta = b if b is not None else beta
            self.it_log[-1]["correspondences"] = info
            calm = calm + 1 if rnd and abs(E_prev - E) <= s.alternation.tolerance * max(abs(E), 1e-30) * 10 else 0
            if calm >= s.alternation.converged_rounds:
                converged = True
                break
            E_prev = E
            max_d = self.shrunk_gate(max_d, info)
        self.scan_diagnostics(Y, max_d)
        return Y, R, beta, converged

    def gauss_newton_stage(self, R: np.ndarray, beta: np.ndarray | None, Y: np.ndarray, max_d: float):
        """Levenberg-Marquardt on the model's part rotations, shape and translation together
        (:mod:`scape_core.completion.gauss_newton`) before the alternation's rounds, with the
        rounds' correspondences and distance gate (shrunk as the rounds shrink it, each
        iteration: :meth:`gated_pairs`). Returns the model mesh (n, 3) m, R, beta and the gate
        (m); records ``diagnostics["gauss_newton"]``."""
        s = self.settings
        t0 = time.perf_counter()
        self.gate = max_d
        res = gauss_newton_fit(self.mdl, R, beta, Y.mean(axis=0), self.gated_pairs, scan_weight=s.weights.scan,
                               shape_prior=s.weights.shape_prior, free_shape=self.prob.free, marker_ids=self.m_ids,
                               markers=self.Zm, marker_weight=s.weights.marker, prior=self.pose_prior,
                               prior_weight=s.weights.pose_prior * s.weights.marker, iterations=s.continuation.gauss_newton_iterations)
        self.diag["gauss_newton"] = {"iterations": len(res.log), "seconds": time.perf_counter() - t0,
                                     "energy": [r["energy"] for r in res.log],
                                     "accepted": sum(r["accepted"] for r in res.log)}
        if not any(r["accepted"] for r in res.log):
            return Y, R, beta, max_d
        return res.Y, res.R, (res.beta if res.beta is not None else beta), self.gate

    def gated_pairs(self, Yx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The Gauss-Newton stage's correspondences of mesh Yx (n, 3) m: (vertex ids (k,), scan
        points (k, 3) m, unit normals (k, 3)) within the current gate, which then shrinks."""
        P, N = self.scan
        ids, cP, cN, info = scan_correspondences(Yx, vertex_normals(Yx, self.mdl.F), P, N, self.tree, self.sub,
                                                 self.gate, self.cos_min)
        self.gate = self.shrunk_gate(self.gate, info)
        return ids, cP, cN

    # ---- the result ----------------------------------------------------------------------
    def scan_diagnostics(self, Y: np.ndarray, max_d: float) -> None:
        """How the fitted mesh Y (n, 3) m explains the scan (coverage, scan -> mesh distances and
        their tail, the body in the scan's void or a single view's free space), into the
        diagnostics and, where poor, the warnings; ``max_d`` the last distance gate (m)."""
        s, (P, N), F = self.settings, self.scan, self.mdl.F
        NY = vertex_normals(Y, F)
        c_ids, _, _, info = scan_correspondences(Y, NY, P, N, self.tree, self.sub, max_d, self.cos_min)
        cov = len(c_ids) / self.model.n_vertices
        dist, _ = cKDTree(Y).query(P, k=1, workers=-1 if len(P) > 50000 else 1)   # exact either way
        med, p95 = float(np.median(dist)), float(np.percentile(dist, 95))
        tail = p95 / max(med, 1e-12)
        unexplained = med > 0.02 or (tail > s.checks.unexplained_ratio and p95 > s.checks.unexplained_distance)
        void = model_void(Y, F, P, N, self.tree, s.checks.void_distance)
        in_void = bool(s.checks.void_area > 0 and void is not None and void["area_fraction"] > s.checks.void_area)
        fs_area = None
        if self.free_space is not None:
            fs_area = self.free_space.area_fraction(Y, vertex_areas(Y, F), above=0.01, normals=NY)
        in_free = bool(s.checks.free_space_area > 0 and fs_area is not None and fs_area > s.checks.free_space_area)
        self.diag.update({"coverage": cov, "scan_to_model_median_mm": med * 1e3, "scan_to_model_p95_mm": p95 * 1e3,
                          "scan_to_model_tail_ratio": tail, "scan_unexplained": bool(unexplained),
                          "scan_to_model_truncated_mm": float(np.minimum(dist, TRUNCATE_M).mean() * 1e3),
                          "model_in_void": bool(in_void), "model_in_free_space": in_free,
                          "model_free_space_area_fraction": fs_area,
                          "model_void_area_fraction": None if void is None else void["area_fraction"],
                          "model_to_scan_truncated_mm": None if void is None else void["truncated_mm"],
                          "final_max_distance_m": max_d, "correspondences": info})
        warnings = self.warnings
        if cov < MIN_COVERAGE:
            warnings.append(f"the scan constrains only {100 * cov:.1f} % of the model's vertices: most of the body "
                            "is the model's guess")
        if med > 0.02:
            warnings.append(f"the scan is poorly explained (median distance {med * 1e3:.0f} mm): "
                            "pose or alignment may be wrong")
        elif tail > s.checks.unexplained_ratio and p95 > s.checks.unexplained_distance:
            # a correct fit leaves a unimodal distance distribution (noise and vertex spacing);
            # a limb placed where the scan has none leaves that part of the scan far away
            warnings.append(f"part of the scan is far from the completed body (95th percentile distance "
                            f"{p95 * 1e3:.0f} mm, {tail:.1f} x the median): a limb is likely misplaced, "
                            "or the scan holds points that are not the body")
        if in_free:
            warnings.append(f"part of the completed body lies where the depth camera saw empty space "
                            f"({100 * fs_area:.2f} % of its area over 1 cm in front of the measured surface or "
                            "outside the silhouette): a limb is likely misplaced")
        if in_void:
            warnings.append(f"part of the completed body lies where the all-around scan has no data "
                            f"({100 * void['area_fraction']:.1f} % of its area over {s.checks.void_distance * 1e3:.0f} mm "
                            "from the scan inside the scanned volume): a limb is likely misplaced")

    def result(self, Y: np.ndarray, R: np.ndarray, beta: np.ndarray | None, converged: bool) -> Completion:
        """The completion of mesh Y (n, 3) m, R (L, 3, 3), beta: the marker residuals, the
        markers' and the shape's warnings, and the totals, into the diagnostics."""
        m_ids, diag, warnings = self.m_ids, self.diag, self.warnings
        model = self.model
        if len(m_ids):
            r = np.linalg.norm(Y[m_ids] - self.Zm, axis=1)
            diag["marker_residual_mm"] = {"mean": float(r.mean() * 1e3), "max": float(r.max() * 1e3)}
            if r.mean() > 0.03:
                warnings.append(f"markers are poorly explained (mean residual {r.mean() * 1e3:.0f} mm)")
            vp = vertex_part_labels(model)
            seen = np.bincount(vp[m_ids], minlength=model.n_parts)
            if self.scan is None and (seen == 0).any():
                diag["parts_without_markers"] = [int(x) for x in np.flatnonzero(seen == 0)]
        if self.scan is None and len(m_ids) < 10:
            warnings.append(f"only {len(m_ids)} markers: the pose and shape are weakly determined")
        if beta is not None and self.prob.free and np.abs(beta).max() > 4.0:
            warnings.append(f"shape coefficients up to {np.abs(beta).max():.1f} standard deviations: unusual body "
                            "or bad data")
        diag.update({"iterations": len(self.it_log), "converged": converged,
                     "energy": float(self.it_log[-1]["energy"]),
                     "seconds": time.perf_counter() - self.t_start, "warnings": warnings,
                     "low_confidence": bool(warnings and any(not w_.startswith("the model has no shape")
                                                             for w_ in warnings))})
        return Completion(Y, R, model.skeleton.joint_twists(R), None if beta is None else np.asarray(beta),
                          Y.mean(axis=0), diag, tuple(self.it_log))

    # ---- what follows the fit ------------------------------------------------------------
    def retry_starts(self, result: Completion) -> tuple[list, Any]:
        """The retries this fit's ``result`` calls for: (starts, the search from a fit or None);
        ([], None) for none. Only a marker-free self-initialised scan fit that the misfit tests
        flag is retried (``retry_runners_up`` runners-up, ``retry_search_from_fit``)."""
        s, d = self.settings, result.diagnostics
        if self.scan is None or len(self.m_ids) or self.init is not None or self.runner_up is None \
                or not is_misfit(d) or not (s.retry.runners_up > 0 or s.retry.search_from_fit):
            return [], None
        starts = [(f"runner-up {k}", partial(self.runner_up, k))
                  for k in range(min(s.retry.runners_up, d["init_info"]["runners_up"]))]
        return starts, (self.search_from if s.retry.search_from_fit else None)

    def planned_steps(self) -> list[str]:
        """The steps :func:`fit_once` may take for this fit, in order: "initialisation", "fit",
        the retries (:data:`RETRY_STEP`) where :meth:`retry_starts` may ask for them, and the
        continuation's (:func:`continuation_steps`) where :meth:`continues` may say so. Whether a
        retry or the continuation runs is known only from the fit; a step not run is passed over."""
        s = self.settings
        steps = ["initialisation", "fit"]
        if self.scan is not None and not len(self.m_ids) and self.init is None \
                and (s.retry.runners_up > 0 or s.retry.search_from_fit):
            steps.append(RETRY_STEP)
        if self.scan is not None and self.init is None and s.continuation.rounds > 0:
            steps += continuation_steps(s, bool(len(self.m_ids)), self.scan[1])
        return steps

    def continues(self, result: Completion) -> bool:
        """Whether ``result`` (this fit's, perhaps retried) is continued (:func:`continue_fit`).

        A marker-free fit is continued even when it met the convergence test: point-to-plane
        correspondences let limbs slide home only a little per round, so the energy flattens long
        before the pose stops moving; with the Gauss-Newton stage every self-initialised scan fit
        is continued (it begins the continuation), without it a fit with markers only if it hit
        the cap."""
        s = self.settings
        return self.scan is not None and self.init is None and s.continuation.rounds > 0 \
            and (not result.diagnostics["converged"] or not len(self.m_ids) or s.continuation.gauss_newton_iterations > 0)
