"""One completion fit: initialisation, the alternation with correspondence rounds, the Gauss-Newton stage, the continuation and the retries from other starts."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any, Mapping

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import (
    AlternationProblem,
    CompletionModel,
    part_rotations_from_edges,
    part_tree_order,
    vertex_part_labels,
)
from scape_core.completion.gauss_newton import gauss_newton_fit
from scape_core.completion.hops import part_hop
from scape_core.completion.init import (
    init_from_markers,
    init_from_scan,
    pose_candidates_from_model,
)
from scape_core.completion.marker_map import (
    marker_arrays,
    marker_map_from_model,
    pose_prior_from_model,
    validate_marker_map,
)
from scape_core.completion.objective import (
    TRUNCATE_M,
    is_misfit,
    model_void,
    standing_warnings,
)
from scape_core.completion.scan_terms import (
    check_scan,
    plane_targets,
    scan_correspondences,
)
from scape_core.completion.settings import (
    CompletionSettings,
    hop_parts_for,
    normal_cos_for,
)
from scape_core.completion.state import Completion, CompletionState
from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_areas, vertex_normals
from scape_core.geometry.rotations import rotation_from_twist, twist
from scape_core.model.deformation import edges_from_transforms
from scape_core.parallel import fork_map, fork_slots

log = logging.getLogger(__name__)


def fit_once(model: Any, markers: Mapping[str, Any] | None, scan_points: np.ndarray | None,
         scan_normals: np.ndarray | None, *, marker_map: Mapping[str, int] | None, init: CompletionState | None,
         fixed_shape: np.ndarray | None, pose_candidates: np.ndarray | None, settings: CompletionSettings,
         scan_tree: cKDTree | None = None, free_space: Any = None) -> Completion:
    """:func:`complete` without logging its warnings (the retry and the continuation call it);
    ``free_space``: the scan's :class:`~scape_core.free_space.FreeSpaceMap` (a single view with a
    known sensor position), or None.
    ``scan_tree``: a k-d tree of ``scan_points`` already built (the retry and the continuation
    refit the same scan many times; an all-around scan's tree takes about 0.15 s to build)."""
    t_start = time.perf_counter()
    s = settings
    n = model.n_vertices
    warnings: list[str] = []
    mm = dict(marker_map) if marker_map is not None else marker_map_from_model(model)
    if marker_map is not None:
        mm = validate_marker_map(mm, n)
    m_ids, Zm, m_names = marker_arrays(markers, mm, n)
    scan = check_scan(scan_points, scan_normals)
    if scan is not None and len(m_ids) and s.scan_marker_weight is not None:
        s = replace(s, marker_weight=s.scan_marker_weight)      # markers beside a scan weigh less
    if scan is None and len(m_ids) == 0:
        raise InputError("nothing to complete from: give markers and/or a scan")
    if scan is None and len(m_ids) < s.min_markers:
        raise InputError(f"{len(m_ids)} marker(s): markers-only completion needs at least {s.min_markers}")
    if scan is not None and len(scan[0]) < 100:
        raise InputError(f"the scan has {len(scan[0])} points: too few to complete a body from (at least 100)")
    if fixed_shape is not None:
        fixed_shape = np.asarray(fixed_shape, np.float64).reshape(-1)
        if not model.has_shape_model:
            raise InputError("fixed_shape given but the model has no shape model")
        if len(fixed_shape) != len(model.shape_basis) or not np.isfinite(fixed_shape).all():
            raise InputError(f"fixed_shape must be {len(model.shape_basis)} finite coefficients")
    if not model.has_shape_model:
        warnings.append("the model has no shape space (learned from one person): the template's body shape is used")
    mdl = CompletionModel(model, fixed_shape)
    free_shape = model.has_shape_model and fixed_shape is None
    prob = AlternationProblem(mdl, s.shape_prior, free_shape)
    prob_fixed = AlternationProblem(mdl, s.shape_prior, False)
    beta = None if not model.has_shape_model else (fixed_shape.copy() if fixed_shape is not None
                                                   else np.zeros(mdl.d))
    diag: dict[str, Any] = {"n_markers": int(len(m_ids)), "n_scan_points": 0 if scan is None else int(len(scan[0])),
                            "shape_fitted": bool(prob.free)}
    it_log: list[dict] = []
    base_solver = model.solver

    pose_prior = pose_prior_from_model(model) if s.pose_prior > 0 else None
    diag["pose_prior"] = pose_prior is not None

    # ---- initialisation --------------------------------------------------------------
    t0 = time.perf_counter()
    tree = None
    runner_up = search_from = None
    if scan is not None:
        P, N = scan
        tree = scan_tree if scan_tree is not None else cKDTree(P)
        cos_min = normal_cos_for(s, N)
        diag["normal_cos"] = cos_min
        rng = np.random.default_rng(s.seed)
        sub = np.arange(len(P)) if len(P) <= s.scan_subsample else np.sort(rng.choice(len(P), s.scan_subsample, replace=False))
    if init is not None:
        R = np.asarray(init.part_rotations, np.float64)
        if R.shape != (model.n_parts, 3, 3):
            raise InputError(f"init part rotations must be ({model.n_parts}, 3, 3), got {R.shape}")
        if init.shape is not None and beta is not None and fixed_shape is None:
            beta = np.asarray(init.shape, np.float64).copy()
        Y = model.synthesize(R, beta if model.has_shape_model else None,
                             translation=np.asarray(init.translation, np.float64))
        diag["init"] = "given"
    elif len(m_ids):
        R = init_from_markers(model, m_ids, Zm, prior=pose_prior)
        Y = None
        diag["init"] = "markers"
    else:
        pc = pose_candidates if pose_candidates is not None else pose_candidates_from_model(model)
        if len(P) > s.init_points:                 # the coarse search needs far fewer points than the fit
            keep = np.sort(rng.choice(len(P), s.init_points, replace=False))
            Pi, Ni, tree_i = P[keep], N[keep], cKDTree(P[keep])
        else:
            Pi, Ni, tree_i = P, N, tree
        R, Y, info = init_from_scan(model, Pi, Ni, tree_i, s.headings, s.seed, pc, beta, s.limb_search, s.init_method,
                                    size_shape=s.init_shape_from_size and prob.free,
                                    learned_prior=pose_prior is not None,
                                    fallback_above_mm=s.init_fallback_above * 1e3,
                                    free_space=free_space, free_space_weight=s.free_space_weight)
        runner_up = info.pop("_runner_up", None)
        search_from = info.pop("_search_from", None)
        if info.get("init_shape") is not None:
            beta = np.asarray(info["init_shape"], np.float64)
        if info["rigid_score_mm"] > s.init_score_warn * 1e3:
            warnings.append(f"the automatic initialisation found no pose that explains the scan well (score "
                            f"{info['rigid_score_mm']:.0f} mm): the pose is likely wrong; give a few markers")
        diag["init"] = "scan"
        diag["init_info"] = info
    diag["seconds_init"] = time.perf_counter() - t0

    tree_order = part_tree_order(model)

    def step(solver, ids, w, Z, R, beta_prev, it, stage, free=True, marker_w=s.marker_weight):
        u = mdl.unrotated(R)
        if free:
            Y, b, E = prob.solve_b(solver, R, ids, w, Z, u, beta_prev)
        else:
            Y, _, E = prob_fixed.solve_b(solver, R, ids, w, Z, u, beta_prev)
            b = beta_prev
        S = mdl.S(b)
        a = u if S is None else edges_from_transforms(S, u)
        R = part_rotations_from_edges(Y, a, mdl.F, mdl.parts, mdl.L, tree_order, model.part_parent,
                                       pose_prior, s.pose_prior * marker_w, s.template_pose_prior)
        res = np.linalg.norm(Y[ids] - Z, axis=1) if len(ids) else np.zeros(0)
        it_log.append({"iteration": it, "stage": stage, "energy": E,
                       "constraint_rms_mm": float(np.sqrt((res ** 2).mean()) * 1e3) if len(res) else 0.0,
                       "seconds": time.perf_counter() - t_start})
        return Y, b, R, E

    def fit_markers(R, beta, it):
        """Markers alone: a pose phase (shape held, stiff markers, one solve per step), then the
        joint pose + shape phase with the marker weight w_Z; one factorization per phase."""
        E_prev = np.inf
        w = np.full(len(m_ids), s.pose_marker_weight)
        solver = base_solver.with_points(m_ids, w)
        for _ in range(s.pose_iterations):
            Y, _, R, E = step(solver, m_ids, w, Zm, R, beta, it, "markers: pose", free=False,
                              marker_w=s.pose_marker_weight)
            it += 1
            if abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30):
                break
            E_prev = E
        w = np.full(len(m_ids), s.marker_weight)
        solver = base_solver.with_points(m_ids, w) if s.marker_weight != s.pose_marker_weight else solver
        E_prev = np.inf
        converged = False
        for _ in range(s.max_iterations):
            Y, b, R, E = step(solver, m_ids, w, Zm, R, beta, it, "markers: pose + shape")
            it += 1
            if b is not None:
                beta = b
            if abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30):
                converged = True
                break
            E_prev = E
        return Y, R, beta, it, converged

    it = 0
    E_prev = np.inf
    converged = False
    if scan is None:
        Y, R, beta, it, converged = fit_markers(R, beta, it)
    else:
        if Y is None:  # markers + scan: first fit the markers alone (the pose above all)
            Y, R, beta, it, _ = fit_markers(R, beta, it)
        max_d = s.max_distance
        info = {}
        if s.gauss_newton_iterations > 0 and init is not None:
            Y, R, beta, max_d = _gauss_newton_stage(mdl, prob, R, beta, Y, P, N, tree, sub, max_d, cos_min,
                                                    m_ids, Zm, pose_prior, s, diag)
        calm = 0                    # rounds in a row that met the convergence test
        rounds = s.correspondence_rounds
        if len(m_ids) and init is None and s.marker_scan_rounds is not None and s.gauss_newton_iterations > 0 \
                and s.refine_rounds > 0:
            rounds = s.marker_scan_rounds   # the markers set the pose; the continuation's Gauss-Newton does the rest
        for rnd in range(rounds):
            NY = vertex_normals(Y, mdl.F)
            c_ids, cP, cN, info = scan_correspondences(Y, NY, P, N, tree, sub, max_d, cos_min)
            if len(c_ids) < 30:
                raise InputError(f"the scan matches only {len(c_ids)} model vertices: it covers almost nothing "
                                 "of the body (or is far from where the model can reach)")
            ids = np.concatenate([c_ids, m_ids])
            w = np.concatenate([np.full(len(c_ids), s.scan_weight), np.full(len(m_ids), s.marker_weight)])
            solver = base_solver.with_points(ids, w)
            for inner in range(s.inner_iterations):
                Z = np.concatenate([plane_targets(Y, c_ids, cP, cN, s.plane_blend), Zm]) if len(m_ids) \
                    else plane_targets(Y, c_ids, cP, cN, s.plane_blend)
                Y, b, R, E = step(solver, ids, w, Z, R, beta, it, f"scan round {rnd}",
                                  free=inner == 0 or not s.shape_first_step_only)
                beta = b if b is not None else beta
                it += 1
            it_log[-1]["correspondences"] = info
            calm = calm + 1 if rnd and abs(E_prev - E) <= s.tolerance * max(abs(E), 1e-30) * 10 else 0
            if calm >= s.converged_rounds:
                converged = True
                break
            E_prev = E
            if np.isfinite(info["median_mm"]):
                max_d = max(s.min_distance, min(max_d, s.outlier_factor * info["median_mm"] * 1e-3))
        # final coverage and residual
        NY = vertex_normals(Y, mdl.F)
        c_ids, _, _, info = scan_correspondences(Y, NY, P, N, tree, sub, max_d, cos_min)
        cov = len(c_ids) / n
        dist, _ = cKDTree(Y).query(P, k=1, workers=-1 if len(P) > 50000 else 1)   # exact either way
        med, p95 = float(np.median(dist)), float(np.percentile(dist, 95))
        tail = p95 / max(med, 1e-12)
        unexplained = med > 0.02 or (tail > s.unexplained_ratio and p95 > s.unexplained_distance)
        void = model_void(Y, mdl.F, P, N, tree, s.void_distance)
        in_void = bool(s.void_area > 0 and void is not None and void["area_fraction"] > s.void_area)
        fs_area = None
        if free_space is not None:

            fs_area = free_space.area_fraction(Y, vertex_areas(Y, mdl.F), above=0.01, normals=NY)
        in_free = bool(s.free_space_area > 0 and fs_area is not None and fs_area > s.free_space_area)
        diag.update({"coverage": cov, "scan_to_model_median_mm": med * 1e3, "scan_to_model_p95_mm": p95 * 1e3,
                     "scan_to_model_tail_ratio": tail, "scan_unexplained": bool(unexplained),
                     "scan_to_model_truncated_mm": float(np.minimum(dist, TRUNCATE_M).mean() * 1e3),
                     "model_in_void": bool(in_void), "model_in_free_space": in_free,
                     "model_free_space_area_fraction": fs_area,
                     "model_void_area_fraction": None if void is None else void["area_fraction"],
                     "model_to_scan_truncated_mm": None if void is None else void["truncated_mm"],
                     "final_max_distance_m": max_d, "correspondences": info})
        if cov < s.min_coverage:
            warnings.append(f"the scan constrains only {100 * cov:.1f} % of the model's vertices: most of the body "
                            "is the model's guess")
        if med > 0.02:
            warnings.append(f"the scan is poorly explained (median distance {med * 1e3:.0f} mm): "
                            "pose or alignment may be wrong")
        elif tail > s.unexplained_ratio and p95 > s.unexplained_distance:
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
                            f"({100 * void['area_fraction']:.1f} % of its area over {s.void_distance * 1e3:.0f} mm "
                            "from the scan inside the scanned volume): a limb is likely misplaced")
    # final synthesis is Y itself; residuals
    if len(m_ids):
        r = np.linalg.norm(Y[m_ids] - Zm, axis=1)
        diag["marker_residual_mm"] = {"mean": float(r.mean() * 1e3), "max": float(r.max() * 1e3)}
        if r.mean() > 0.03:
            warnings.append(f"markers are poorly explained (mean residual {r.mean() * 1e3:.0f} mm)")
        vp = vertex_part_labels(model)
        seen = np.bincount(vp[m_ids], minlength=model.n_parts)
        if scan is None and (seen == 0).any():
            diag["parts_without_markers"] = [int(x) for x in np.flatnonzero(seen == 0)]
    if scan is None and len(m_ids) < 10:
        warnings.append(f"only {len(m_ids)} markers: the pose and shape are weakly determined")
    if beta is not None and prob.free and np.abs(beta).max() > 4.0:
        warnings.append(f"shape coefficients up to {np.abs(beta).max():.1f} standard deviations: unusual body or bad data")
    diag.update({"iterations": len(it_log), "converged": converged, "energy": float(it_log[-1]["energy"]),
                 "seconds": time.perf_counter() - t_start, "warnings": warnings,
                 "low_confidence": bool(warnings and any(not w_.startswith("the model has no shape") for w_ in warnings))})
    result = Completion(Y, R, model.skeleton.joint_twists(R), None if beta is None else np.asarray(beta),
                        Y.mean(axis=0), diag, tuple(it_log))
    if scan is not None and not len(m_ids) and init is None and runner_up is not None \
            and is_misfit(diag) and (s.retry_runners_up > 0 or s.retry_search_from_fit):
        starts = [(f"runner-up {k}", (lambda k=k: runner_up(k)))
                  for k in range(min(s.retry_runners_up, diag["init_info"]["runners_up"]))]
        search_again = search_from if s.retry_search_from_fit else None
        if starts or search_again is not None:
            result = _retry_from_other_starts(result, starts, model, scan, marker_map, fixed_shape,
                                              pose_candidates, s, t_start, search_from=search_again,
                                              scan_tree=tree, free_space=free_space)
    # a marker-free fit is continued even when it met the convergence test: point-to-plane
    # correspondences let limbs slide home only a little per round, so the energy flattens long
    # before the pose stops moving; with the Gauss-Newton stage every self-initialised scan fit is
    # continued (it begins the continuation), without it a fit with markers only if it hit the cap
    if scan is not None and init is None and s.refine_rounds > 0 \
            and (not result.diagnostics["converged"] or not len(m_ids) or s.gauss_newton_iterations > 0):
        result = _continue_fit(result, model, markers, scan, marker_map, fixed_shape, pose_candidates, s, t_start,
                               scan_tree=tree, free_space=free_space)
    return result


def _gauss_newton_stage(mdl, prob, R, beta, Y, P, N, tree, sub, max_d, cos_min, m_ids, Zm, pose_prior,
                        s: "CompletionSettings", diag: dict):
    """Levenberg-Marquardt on the model's part rotations, shape and translation together
    (:mod:`scape_core.pose_gn`) before the alternation's rounds, with the rounds' correspondences
    and distance gate (shrunk to ``outlier_factor`` x the median each iteration). Returns the model
    mesh, R, beta and the gate; records ``diagnostics["gauss_newton"]``."""

    t0 = time.perf_counter()
    gate = [max_d]

    def pairs(Yx):
        ids, cP, cN, info = scan_correspondences(Yx, vertex_normals(Yx, mdl.F), P, N, tree, sub, gate[0], cos_min)
        if np.isfinite(info["median_mm"]):
            gate[0] = max(s.min_distance, min(gate[0], s.outlier_factor * info["median_mm"] * 1e-3))
        return ids, cP, cN

    res = gauss_newton_fit(mdl, R, beta, Y.mean(axis=0), pairs, scan_weight=s.scan_weight,
                           shape_prior=s.shape_prior, free_shape=prob.free, marker_ids=m_ids, markers=Zm,
                           marker_weight=s.marker_weight, prior=pose_prior,
                           prior_weight=s.pose_prior * s.marker_weight, iterations=s.gauss_newton_iterations)
    diag["gauss_newton"] = {"iterations": len(res.log), "seconds": time.perf_counter() - t0,
                            "energy": [r["energy"] for r in res.log],
                            "accepted": sum(r["accepted"] for r in res.log)}
    if not any(r["accepted"] for r in res.log):
        return Y, R, beta, max_d
    return res.Y, res.R, (res.beta if res.beta is not None else beta), gate[0]


def _continue_fit(first: Completion, model: Any, markers, scan, marker_map, fixed_shape, pose_candidates,
                  s: CompletionSettings, t_start: float, scan_tree: cKDTree | None = None,
                  free_space: Any = None) -> Completion:
    """A scan fit continued from its pose, shape and last distance gate for up to
    ``s.refine_rounds`` more rounds (limbs slide home only part of the way per round), with the
    tighter ``refine_tolerance`` held for 3 rounds in a row and the shape refitted once per round.

    The rounds go in chunks of ``s.refine_chunk``; the pose drifts the same way chunk after chunk,
    so every second chunk starts from the state extrapolated from the two before (each part
    rotation, the shape and the translation moved ``s.refine_extrapolation`` times the last chunk's
    change further); a chunk that ends explaining the scan worse (truncated scan -> mesh distance)
    than the fit it jumped from is run again from that fit. A chunk that leaves part of the scan
    unexplained (the tail test) after a fit that did not ends the continuation, and is not taken
    (``diagnostics["stopped_at_a_tail"]``). Diagnostics and warnings are the last chunk's, with the
    first fit's initialisation and retry records; the log holds every fit."""
    P, N = scan
    fd = first.diagnostics
    chunk = s.refine_chunk if s.refine_chunk > 0 else s.refine_rounds
    logs: list[dict] = []
    c, prev = first, None
    done = extrapolated = rejected = 0
    stopped = False
    gn_record = None

    def run(state: CompletionState, settings: CompletionSettings) -> Completion:
        return fit_once(model, markers, P, N, marker_map=marker_map, init=state, fixed_shape=fixed_shape,
                    pose_candidates=pose_candidates, settings=settings, scan_tree=scan_tree, free_space=free_space)

    while done < s.refine_rounds:
        s_more = replace(s, correspondence_rounds=min(chunk, s.refine_rounds - done), refine_rounds=0,
                         retry_runners_up=0, retry_search_from_fit=False,
                         gauss_newton_iterations=s.gauss_newton_iterations if done == 0 else 0,
                         max_distance=max(c.diagnostics["final_max_distance_m"], s.min_distance),
                         tolerance=min(s.tolerance, s.refine_tolerance), shape_first_step_only=True,
                         converged_rounds=max(s.converged_rounds, 3))
        jump = None
        if prev is not None and s.refine_extrapolation > 0:
            jump = extrapolate_state(prev.state, c.state, s.refine_extrapolation)
        nxt = run(jump if jump is not None else c.state, s_more)
        if jump is not None:
            if nxt.diagnostics["scan_to_model_truncated_mm"] > c.diagnostics["scan_to_model_truncated_mm"]:
                nxt = run(c.state, s_more)  # the jump made the fit worse: this chunk again from where it was
                rejected += 1
            else:
                extrapolated += 1
            prev = None
        else:
            # a chunk that began with the Gauss-Newton stage moved far in one go: no drift to extrapolate
            prev = None if s_more.gauss_newton_iterations else c
        if is_misfit(nxt.diagnostics) and not is_misfit(c.diagnostics):
            stopped = True              # refining must not misplace a limb (the scan or body tests): keep c
            break
        if "gauss_newton" in nxt.diagnostics:
            gn_record = nxt.diagnostics["gauss_newton"]
        n0 = len(first.log) + len(logs)
        logs.extend({**r, "iteration": r["iteration"] + n0, "stage": "continued: " + r["stage"]} for r in nxt.log)
        done += s_more.correspondence_rounds
        c = nxt
        if c.diagnostics["converged"]:
            break
    hop = None
    n_hop = hop_parts_for(s, N)
    if n_hop > 0 and s.gauss_newton_iterations > 0 and not markers and not stopped:
        s_hop = hop_settings(s, c)
        c, hop = part_hop(c, model, P, N, n_hop, s, lambda st: run(st, s_hop))
        if hop["accepted"]:
            n0 = len(first.log) + len(logs)
            logs.extend({**r, "iteration": r["iteration"] + n0, "stage": "part hop: " + r["stage"]} for r in c.log)
            gn_record = c.diagnostics.get("gauss_newton", gn_record)
    diag = dict(c.diagnostics)
    for k in ("init", "init_info", "seconds_init", "retries", "retried_from"):
        if k in fd:
            diag[k] = fd[k]
    diag.update({"iterations": len(first.log) + len(logs), "rounds_continued": len(logs), "part_hop": hop,
                 "extrapolations": {"kept": extrapolated, "undone": rejected}, "stopped_at_a_tail": stopped,
                 "gauss_newton": gn_record,
                 "seconds": time.perf_counter() - t_start,
                 "before_continuing": {k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                                          "scan_to_model_p95_mm", "energy")}})
    # the initialisation's and the retry's verdicts still stand
    kept = standing_warnings(fd)
    diag["warnings"] = list(c.diagnostics["warnings"]) + kept
    diag["low_confidence"] = bool(c.diagnostics["low_confidence"] or kept)
    return replace(c, diagnostics=diag, log=first.log + tuple(logs))


def hop_settings(s: CompletionSettings, c: Completion) -> CompletionSettings:
    """The part hop's refit: ``hop_gauss_newton_iterations`` Gauss-Newton iterations and one
    round from the candidate, gated as the converged fit ``c`` was."""
    return replace(s, correspondence_rounds=1, refine_rounds=0, retry_runners_up=0, retry_search_from_fit=False,
                   max_distance=max(c.diagnostics["final_max_distance_m"], s.min_distance),
                   tolerance=min(s.tolerance, s.refine_tolerance), shape_first_step_only=True,
                   converged_rounds=max(s.converged_rounds, 3), gauss_newton_iterations=s.hop_gauss_newton_iterations)


def extrapolate_state(a: CompletionState, b: CompletionState, factor: float) -> CompletionState:
    """State b moved ``factor`` times its change from a further: each part rotation R_b becomes
    exp(factor log(R_b R_a^T)) R_b; the shape and the translation move linearly."""
    D = np.einsum("lab,lcb->lac", b.part_rotations, a.part_rotations)            # R_b R_a^T
    R = rotation_from_twist(factor * twist(D)) @ b.part_rotations
    shape = None if b.shape is None else b.shape + factor * (b.shape - a.shape)
    return CompletionState(R, shape, b.translation + factor * (b.translation - a.translation))


def _retry_from_other_starts(first: Completion, starts: list, model: Any, scan, marker_map,
                             fixed_shape, pose_candidates, s: CompletionSettings, t_start: float,
                             search_from=None, scan_tree: cKDTree | None = None,
                             free_space: Any = None) -> Completion:
    """A marker-free completion that left part of the scan unexplained, fitted again from other
    starts in turn: ``starts`` ((label, () -> CompletionState), the search's runners-up), then,
    given ``search_from`` (CompletionState -> CompletionState: the articulated search started
    from a fit's trunk placement and shape), the search from the first fit, repeated from each
    round's own fit (up to ``s.retry_search_rounds`` rounds) while the round explains the scan
    better than the fit it started from. The first fit that leaves no unexplained tail and has a
    lower truncated scan -> mesh distance than the first completion replaces it. Every try is
    recorded in ``diagnostics["retries"]``; without a better one the first completion stands."""
    P, N = scan
    s_retry = replace(s, retry_runners_up=0, retry_search_from_fit=False, gauss_newton_iterations=0)
    tries = []
    best = first
    two_sided = not first.diagnostics["scan_unexplained"]     # retried for the body test alone

    def distance(d: dict) -> float:
        """What a retry must lower: the truncated scan -> mesh distance (mm), plus the mesh ->
        scan one when the first fit explained the scan and only its body lay in a void."""
        return d["scan_to_model_truncated_mm"] + ((d.get("model_to_scan_truncated_mm") or 0.0) if two_sided else 0.0)

    first_d = distance(first.diagnostics)

    def attempt(label: str, make_state) -> tuple[Completion, bool, dict]:
        t0 = time.perf_counter()
        c = fit_once(model, None, P, N, marker_map=marker_map, init=make_state(), fixed_shape=fixed_shape,
                 pose_candidates=pose_candidates, settings=s_retry, scan_tree=scan_tree, free_space=free_space)
        d = c.diagnostics
        ok = not is_misfit(d) and distance(d) < first_d
        return c, ok, {"start": label, "scan_to_model_truncated_mm": d["scan_to_model_truncated_mm"],
                       "model_void_area_fraction": d.get("model_void_area_fraction"),
                       "model_free_space_area_fraction": d.get("model_free_space_area_fraction"),
                       "scan_to_model_tail_ratio": d["scan_to_model_tail_ratio"],
                       "scan_to_model_p95_mm": d["scan_to_model_p95_mm"], "accepted": bool(ok),
                       "seconds": time.perf_counter() - t0}

    # the independent tries (the runners-up, then the first search from the fit) run in batches
    # on the free CPUs (forked; in a restart's worker once its siblings have finished, else in
    # turn); they are taken in order, so the outcome and the record are those of trying them one
    # after the other, and a batch's tries after the first accepted one are dropped unrecorded
    search_rounds = s.retry_search_rounds if search_from is not None else 0
    jobs = list(starts) + ([("search from the fit", lambda: search_from(first.state))] if search_rounds else [])
    searched = None                             # the first search from the fit, when it was tried
    i = 0
    while i < len(jobs):
        # as many as there are CPUs free now (a restart's sibling may have finished meanwhile)
        batch = jobs[i:i + fork_slots(s.restart_workers, len(jobs) - i)]
        outs = fork_map(attempt, batch, s.restart_workers)       # a batch of one runs here
        for k, (c, ok, record) in enumerate(outs):
            tries.append(record)
            if ok:
                best = c
                break
            if i + k == len(starts):
                searched = c
        if best is not first:
            break
        i += len(batch)
    if best is first and searched is not None:
        base, c = first, searched
        for rnd in range(1, search_rounds + 1):
            if distance(c.diagnostics) >= distance(base.diagnostics):
                break                           # the round did not move the fit closer: stop
            base = c
            if rnd == search_rounds:
                break
            c, ok, record = attempt(f"search from the fit, round {rnd + 1}", lambda b=base: search_from(b.state))
            tries.append(record)
            if ok:
                best = c
                break
    diag = dict(best.diagnostics)
    fd = first.diagnostics
    diag.update({"init": fd["init"], "init_info": fd["init_info"], "seconds_init": fd["seconds_init"],
                 "retries": tries, "retried_from": None if best is first else {
                     k: fd[k] for k in ("scan_to_model_truncated_mm", "scan_to_model_tail_ratio",
                                        "scan_to_model_p95_mm", "energy")},
                 "seconds": time.perf_counter() - t_start})
    if best is first:
        diag["warnings"] = list(fd["warnings"]) + [
            f"no other start explained the scan better ({len(tries)} tried: {', '.join(t['start'] for t in tries)})"]
        diag["low_confidence"] = True
    return replace(best, diagnostics=diag)
