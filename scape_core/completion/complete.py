"""SCAPE shape completion from markers and/or a partial scan (the seed's "Shape Completion").

Given sparse information about a person -- named markers Z (3D points on known template
vertices) and/or a scan (points with normals, possibly a single occluded view) -- find the full
mesh Y, its part rotations R and shape coefficients beta minimising

    E_H[Y] + w_Z sum_l ||y_l - z_l||^2 + w_C sum_c ||n_c . (y_c - p_c)||^2 + lambda ||beta||^2,

    E_H[Y] = sum_k sum_{j=2,3} ||R_l[k] S_k(beta) Q_k(R) v_hat_kj - (y_kj - y_k1)||^2,

(S_k(beta) = mu_k + sum_c beta_c U_ck, beta ~ N(0, I) in the model's units; lambda = the
``shape_prior`` in m^2) by alternating:

(a) **R given Y**: for each part the rotation that best maps the model's unrotated edges
    S_k Q_k v_hat_kj onto Y's edges (orthogonal Procrustes on edge vectors, the exact minimiser
    of E_H over R_l for fixed S and Q; Q is then re-predicted from the new twists);
(b) **Y and beta given R**: one *joint* linear least-squares solve. Edges are affine in beta,
    ``e(beta) = e_0 + sum_c beta_c e_c``, so ``Y(beta) = Y_0 + sum_c beta_c Y_c`` where
    ``Y_c = A^{-1}(G^T e_c)`` with the prefactored normal matrix A of the
    :class:`~scape_core.model.deformation.DeformationSolver` (d + 1 back-substitutions, three
    right-hand sides each); the remaining energy is a d x d dense quadratic in beta (Schur
    complement), solved exactly. No alternation between Y and beta is needed;
(c) **correspondences** (scans): every model vertex takes its closest scan point if it lies
    within ``max_distance`` (shrunk to ``outlier_factor`` x the median accepted distance each
    round, never below ``min_distance``) and the normals agree (cos > ``normal_cos``: by default
    0.7 for a single view, 0.3 for an all-around scan, :func:`normal_cos_for`); every
    scan point (subsampled) also pulls its closest model vertex (normal test likewise). The
    targets are point-to-plane: ``z = y - ((y - p) . n_p) n_p`` re-projected every inner
    iteration, so the solver's factorization (which depends only on which vertices are
    constrained and their weights) is built once per correspondence set and reused.
    Markers stay in the point set with their own weight.

Initialisation: with markers, a rigid Procrustes of the template's marker vertices onto Z, then
per part Procrustes where a part carries >= 3 well-spread markers (others inherit the parent's
rotation); with markers *and* a scan, the whole markers-only completion (stiff pose phase, then
pose + shape) runs before the scan rounds, so the correspondences start from the markers' pose.
Without markers (a single depth image usually has none): the hierarchical articulated
search of :mod:`scape_core.completion.pose_search` (up axis = world z, the scanner's convention; trunk
placement over headings and tilts, then every part about its joint, seeded by the model's stored
pose candidates, ``settings["pose_candidates"]``), and the alternation refines pose and shape from
there. A fit that leaves part of the scan unexplained (a limb placed where the scan has none), or
on an all-around scan puts part of the body where the scan has no data (``void_area``), is
repeated from other starts (the search's runner-up hypotheses, then the search run again from the
fit, in rounds while each explains the scan better), and the first that explains the scan without
such a tail replaces it (``retry_runners_up``, ``retry_search_from_fit``, ``retry_search_rounds``;
the independent tries run in batches on the CPUs, taken in order, with the result of trying them
in turn);
every self-initialised scan fit is then continued: Levenberg-Marquardt on the model's part
rotations, shape and translation at once (:mod:`scape_core.completion.gauss_newton`, ``gauss_newton_iterations``),
which takes home the limbs the alternation lets slide only a little per round, then
``refine_rounds`` (default 1) alternation rounds with a tighter convergence test. That whole
marker-free fit hangs on near-ties (a handful of changed normals can pick another basin), so a
single view runs it twice by default, with other subsamples, in parallel, and keeps the one
:func:`completion_objective` scores lowest (``restarts``); on a single view a part hop then turns
the part with the most vertices (the head) out of its basin, refits every turned candidate and
keeps the refit that the completion objective prefers, if it beats the fit (``hop_parts``). With the sensor's position given, a
single view's free space (:mod:`scape_core.completion.free_space`) is measured on the result: a body placed
where the camera saw empty space is warned of. Occluded limbs and bodies far from the template's
size can still go wrong (measured: docs/completion.md); a poor final fit says so (low confidence).

All lengths in metres. The caller's ``init`` (a :class:`CompletionState`) skips the
initialisation (animation: the previous frame); ``fixed_shape`` (d,) holds beta fixed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from functools import partial
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.fit import Refit, fit_once
from scape_core.completion.free_space import FreeSpaceMap
from scape_core.completion.heading_net import (
    estimate_heading,
    estimate_heading_views,
    heading_support,
    views_all_around,
)
from scape_core.completion.hops import hop_settings, part_hop
from scape_core.completion.objective import completion_objective, is_misfit, standing_warnings
from scape_core.completion.scan_terms import check_scan
from scape_core.completion.settings import (
    HEADING_SUPPORT_WARN,
    RESTART_SPREAD_WARN,
    CompletionSettings,
    hop_parts_for,
    restarts_for,
)
from scape_core.completion.state import Completion, CompletionState
from scape_core.errors import InputError
from scape_core.geometry.pointcloud import is_single_view
from scape_core.io.scan import Scan
from scape_core.parallel import fork_map

log = logging.getLogger(__name__)


def complete(
    model: Any,
    markers: Mapping[str, Any] | None = None,
    scan_points: np.ndarray | None = None,
    scan_normals: np.ndarray | None = None,
    *,
    marker_map: Mapping[str, int] | None = None,
    init: CompletionState | None = None,
    fixed_shape: np.ndarray | None = None,
    pose_candidates: np.ndarray | None = None,
    sensor_position: np.ndarray | None = None,
    views: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    settings: CompletionSettings = CompletionSettings(),
    progress: Callable[[int, int, str], None] | None = None,
) -> Completion:
    """Complete a full mesh from ``markers`` (name -> (3,) m) and/or a scan (``scan_points``
    (k, 3) m, ``scan_normals`` (k, 3) unit, pointing out of the body, towards the sensor).

    Without ``scan_normals`` they are estimated from the points and oriented outward
    (:func:`scape_core.geometry.normals.estimate_oriented_normals`); ``sensor_position`` (3,) m, where
    known (a depth image in camera coordinates: the origin), turns every normal, given or
    estimated, to face it. ``diagnostics["scan_normals"]`` says which.

    ``views``: where the scan's points came from, [(indices (k,) of the points one sensor saw,
    that sensor's position (3,) m)] (:meth:`Scan.head_views <scape_core.io.scan.Scan.head_views>`;
    taken from the scan when ``scan_points`` is a :class:`~scape_core.io.scan.Scan`). A marker-free
    scan whose views do not see the body from all round (front and back heads, two heads of
    four) then starts its search from the learned heading estimate of its views, as a single
    view does (:func:`~scape_core.completion.heading_net.estimate_heading_views`).

    ``model``: a ScapeModel (with or without a shape model: without one, or with
    ``fixed_shape``, the shape is not fitted). ``marker_map`` name -> template vertex id
    (default: the model's stored map). ``init``: start from this state (skips the
    initialisation). ``fixed_shape`` (d,): hold beta fixed (e.g. zeros = the mean shape; an
    animation's subject). Raises InputError on unknown marker names, NaNs, too few markers or a
    scan too small to use; weak data gives a completed mesh with ``low_confidence`` set and
    ``warnings`` saying why (see the module docstring for the method); the final result's
    warnings are logged once (not those of the retried or continued fits inside it).

    ``progress``: optional ``progress(done, total, what)``, called with done increasing from 0 to
    total over the fit's steps, ``what`` naming the step then running ("done" at the end): for one
    fit "initialisation", "fit", then on a scan fitted without markers the retries, the
    continuation's chunks and the part hop where they may run (a step the fit turns out not to
    need is passed over); for a marker-free scan fitted several times (``restarts``), the fits
    (they run at once in worker processes, so they count together when they have all finished),
    then the choice and its part hop.
    """
    source = None
    if scan_points is not None:
        source = "given" if scan_normals is not None else "estimated"
        if sensor_position is not None:
            source += ", facing the sensor"
    scan = check_scan(scan_points, scan_normals, sensor_position)   # estimated once, for every fit below
    free_space = None
    if scan is not None and sensor_position is not None and settings.free_space.enabled:

        if is_single_view(scan[1]):

            try:
                free_space = FreeSpaceMap(scan[0], np.asarray(sensor_position, np.float64))
            except ValueError as exc:
                raise InputError(f"sensor position {np.asarray(sensor_position).tolist()}: {exc}") from None
    if views is None and isinstance(scan_points, Scan):
        views = scan_points.head_views()
    heading = None
    s_init = settings.init
    if (scan is not None and init is None and not markers and s_init.heading_net != "off"
            and s_init.method in ("articulated", "learned")):
        # here, before any fork: torch's thread pool does not survive one
        heading = _heading_estimate(scan, sensor_position, views,
                                    None if s_init.heading_net == "auto" else s_init.heading_net)
    learned = None
    if scan is not None and init is None and not markers and s_init.method == "learned":
        learned = _marker_estimate(scan, sensor_position, views,
                                   None if s_init.marker_net == "auto" else s_init.marker_net)

    def fit(s: CompletionSettings, start: Any) -> Completion:
        if scan is not None and init is None and not markers and restarts_for(s, scan[1]) > 1:
            return _best_of_restarts(model, scan, marker_map, fixed_shape, pose_candidates, s, free_space,
                                     progress, heading, start)
        return fit_once(model, markers, *(scan if scan is not None else (None, None)), marker_map=marker_map,
                        init=init, fixed_shape=fixed_shape, pose_candidates=pose_candidates, settings=s,
                        free_space=free_space, heading=heading, learned_markers=start, progress=progress)

    if learned is None:
        result = fit(settings, None)
    else:
        result = _from_learned_start(fit, settings, learned)
    if source is not None:
        result.diagnostics["scan_normals"] = source
    result = _check_heading(model, result)
    for w_ in result.warnings:
        log.warning("completion: %s", w_)
    return result


def _heading_estimate(scan: tuple[np.ndarray, np.ndarray], sensor_position: np.ndarray | None,
                      views: Sequence[tuple[np.ndarray, np.ndarray]] | None, weights: str | None) -> Any:
    """The learned heading estimate a marker-free scan starts from, or None: a single view's from
    its sensor (``sensor_position``, else its one view's head, else its normals); a partial
    multi-view scan's (``views`` that do not see the body from all round,
    :func:`~scape_core.completion.heading_net.views_all_around`) fused from its views; an
    all-around scan (or one without views) takes none: its search tries every heading."""
    P, N = scan
    if is_single_view(N):
        return estimate_heading(P, N, _view_sensor(sensor_position, views), weights)
    if not views or views_all_around(P, [v[1] for v in views]):
        return None
    return estimate_heading_views(P, N, views, weights)


def _from_learned_start(fit: Callable[[CompletionSettings, Any], Completion], s: CompletionSettings,
                        learned: Any) -> Completion:
    """``init.method = "learned"``: the whole fit from the learned markers, without retries; when
    its result leaves the scan unexplained (:func:`~scape_core.completion.objective.is_misfit`),
    the whole fit again as ``articulated`` starts it (the search, its retries). ``fit(settings,
    learned)`` runs one whole fit. The result's ``diagnostics["learned_start"]`` says whether the
    learned start was kept, with its fit's seconds and scan distances."""
    t0 = time.perf_counter()
    first = fit(s.merged({"retry": {"runners_up": 0, "search_from_fit": False}}), learned)
    d = first.diagnostics
    record = {"markers": len(learned.names), "seconds": time.perf_counter() - t0,
              "scan_to_model_truncated_mm": d.get("scan_to_model_truncated_mm"),
              "scan_to_model_tail_ratio": d.get("scan_to_model_tail_ratio"), "kept": not is_misfit(d)}
    if record["kept"]:
        return replace(first, diagnostics={**d, "learned_start": record})
    searched = fit(s.merged({"init": {"method": "articulated"}}), None)
    diag = {**searched.diagnostics, "learned_start": record,
            "seconds": searched.diagnostics.get("seconds", 0.0) + record["seconds"]}
    return replace(searched, diagnostics=diag)


def _marker_estimate(scan: tuple[np.ndarray, np.ndarray], sensor_position: np.ndarray | None,
                     views: Sequence[tuple[np.ndarray, np.ndarray]] | None, weights: str | None) -> Any:
    """The learned marker estimate of a marker-free scan (``init.method = "learned"``): a single
    view's from its sensor; a multi-view scan's (the WBX heads) the median over its views
    (:func:`~scape_core.completion.marker_net.estimate_markers_views`); None for a multi-view
    scan without views (the fit then searches as ``articulated`` does)."""
    from scape_core.completion.marker_net import estimate_markers, estimate_markers_views

    P, N = scan
    if is_single_view(N):
        return estimate_markers(P, N, _view_sensor(sensor_position, views), weights)
    if not views:
        return None
    return estimate_markers_views(P, N, views, weights)


def _view_sensor(sensor_position: np.ndarray | None,
                 views: Sequence[tuple[np.ndarray, np.ndarray]] | None) -> np.ndarray | None:
    """A single view's sensor position: the given one, else its one view's head, else None."""
    if sensor_position is None and views is not None and len(views) == 1:
        return views[0][1]
    return sensor_position


def _check_heading(model: Any, result: Completion) -> Completion:
    """A marker-free single view started from the learned heading estimate: the final body's
    heading against the estimate (``diagnostics["heading_net_support"]``); a body facing where the
    estimate puts under ``HEADING_SUPPORT_WARN`` of its probability is warned of (low confidence)."""
    he = (result.diagnostics.get("init_info") or {}).get("heading_net")
    if he is None:
        return result
    rel, support = heading_support(he, result.part_rotations[model.root])
    diag = {**result.diagnostics, "heading_net_support": {"fitted_relative_deg": rel, "probability": support}}
    if support < HEADING_SUPPORT_WARN:
        diag["warnings"] = list(diag.get("warnings", [])) + [
            f"the completed body faces {rel:.0f} degrees from the sensor direction, where the learned heading "
            f"estimate puts {100 * support:.1f} % of its probability: it may be built turned round"]
        diag["low_confidence"] = True
    return replace(result, diagnostics=diag)


def _best_of_restarts(model: Any, scan: tuple[np.ndarray, np.ndarray], marker_map, fixed_shape, pose_candidates,
                      s: CompletionSettings, free_space: Any,
                      progress: Callable[[int, int, str], None] | None = None, heading: Any = None,
                      learned: Any = None) -> Completion:
    """``s.restarts.count`` marker-free fits of one scan with seeds s.seed, s.seed + 1, ...; the one with
    the lowest :func:`completion_objective` wins. The fits run in forked worker processes
    (``restart_workers``) where the platform forks, else one after the other; a fit that finishes
    first leaves its CPU to the others (``fork_map(share=True)``). The part hop
    (:func:`part_hop`) runs once, on the winner, its refits on the CPUs the fits used. The
    winner's diagnostics gain ``restarts`` (per fit: seed, objective, truncated scan -> mesh
    distance, low confidence, seconds, chosen, and its mean per-vertex distance to the chosen fit
    before the part hop) and ``seconds`` becomes the wall time of them all; a fit farther than
    ``RESTART_SPREAD_WARN`` from the chosen one flags the result (low confidence).
    ``progress(done, total, what)``: 0 of k + 1 while the k fits run, k once they are back, k + 1
    after the choice and its part hop."""
    t0 = time.perf_counter()
    seeds = [s.seed + k for k in range(restarts_for(s, scan[1]))]
    if progress:
        progress(0, len(seeds) + 1, f"{len(seeds)} whole fits (seeds {seeds[0]}-{seeds[-1]})")
    P, N = scan
    s_fit = s.merged({"hop": {"parts": 0}})                        # the hop comes after the choice

    def fit(seed: int) -> Completion:
        return fit_once(model, None, P, N, marker_map=marker_map, init=None, fixed_shape=fixed_shape,
                    pose_candidates=pose_candidates, settings=s_fit.merged({"seed": seed}), free_space=free_space,
                    heading=heading, learned_markers=learned)

    # share: a fit that finishes first leaves its CPU to the others (their retries, their searches)
    fits = fork_map(fit, [(k,) for k in seeds], s.restarts.workers, share=True)
    objs = [completion_objective(model, c, P, N, settings=s)["total"] for c in fits]
    k = int(np.argmin(objs))
    best = fits[k]
    diag = dict(best.diagnostics)
    log = best.log
    n_hop = hop_parts_for(s, N)
    if progress:
        progress(len(seeds), len(seeds) + 1, f"part hop of the best fit (seed {seeds[k]})" if n_hop > 0
                 else "choosing the best fit")
    if n_hop > 0 and s.continuation.gauss_newton_iterations > 0 and s.continuation.rounds > 0 and not diag.get("stopped_at_a_tail"):
        tree = cKDTree(P)
        s_hop = hop_settings(s, best)
        refit = Refit(model, None, P, N, marker_map, fixed_shape, pose_candidates, tree, free_space)
        hopped, hop = part_hop(best, model, P, N, n_hop, s, partial(refit, settings=s_hop))
        if hop["accepted"]:
            hd = hopped.diagnostics
            kept = standing_warnings(diag)
            diag.update({key: hd[key] for key in hd if key not in (
                "init", "init_info", "seconds_init", "retries", "retried_from", "rounds_continued", "extrapolations",
                "stopped_at_a_tail", "before_continuing", "scan_normals")})
            diag["warnings"] = list(hd["warnings"]) + kept
            diag["low_confidence"] = bool(hd["low_confidence"] or kept)
            n0 = len(best.log)
            log = best.log + tuple({**r, "iteration": r["iteration"] + n0, "stage": "part hop: " + r["stage"]}
                                   for r in hopped.log)
            diag["iterations"] = len(log)
            best = hopped
        diag["part_hop"] = hop
    Yk = np.asarray(fits[k].vertices, np.float64)
    diag["restarts"] = [{"seed": sd, "objective": o, "scan_to_model_truncated_mm": c.diagnostics["scan_to_model_truncated_mm"],
                         "low_confidence": c.low_confidence, "seconds": c.diagnostics["seconds"], "chosen": i == k,
                         "mean_distance_to_chosen_mm": float(np.linalg.norm(np.asarray(c.vertices) - Yk, axis=1).mean() * 1e3)}
                        for i, (sd, o, c) in enumerate(zip(seeds, objs, fits))]
    spread = max((r["mean_distance_to_chosen_mm"] for r in diag["restarts"]), default=0.0)
    if spread > RESTART_SPREAD_WARN * 1e3:
        diag["warnings"] = list(diag["warnings"]) + [
            f"the {len(seeds)} fits from other subsamples of the scan end up to {spread:.0f} mm apart (mean per "
            f"vertex): the scan does not pin the body down"]
        diag["low_confidence"] = True
    diag["seconds"] = time.perf_counter() - t0
    if progress:
        progress(len(seeds) + 1, len(seeds) + 1, "done")
    return replace(best, diagnostics=diag, log=log)
