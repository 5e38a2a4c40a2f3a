"""Registration of a scan end to end: hand markers -> Correlated Correspondence markers -> non-rigid registration -> refinement schedule."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any

import numpy as np

from scape_core.errors import InputError
from scape_core.geometry.mesh import check_template
from scape_core.geometry.pointcloud import remove_outliers
from scape_core.registration.config import RegistrationConfig, RegistrationResult
from scape_core.registration.correspondence import CCConfig, correlated_correspondence
from scape_core.registration.markers import MarkerPairs, bind_markers
from scape_core.registration.nonrigid import ArapSolver, assess_fit, register
from scape_core.registration.proxy import template_proxy
from scape_core.registration.scan_input import (
    PreparedScan,
    prepare_scan,
    scan_arrays,
    validate_scan,
)

log = logging.getLogger(__name__)


def register_scan(
    template_V: np.ndarray,
    template_F: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray | None,
    template_markers: dict[str, Any],
    scan_markers: dict[str, Any],
    use_cc: bool = True,
    config: RegistrationConfig = RegistrationConfig(),
    cc_config=None,
) -> tuple[RegistrationResult, Any]:
    """Scenario stage "register one scan": hand markers -> Correlated Correspondence markers ->
    non-rigid registration. Returns (RegistrationResult, CCResult or None).

    template_markers / scan_markers: name -> (3,) positions (scan names must be template names).
    ``config.cc_weight`` scales the CC markers' confidences relative to the hand markers (weight 1).
    """
    points, normals = validate_scan(points, normals)
    n_raw = len(points)
    if config.remove_outliers:                  # once, for CC and registration
        keep = remove_outliers(points)
        points = points[keep]
        normals = normals[keep] if normals is not None else None
    n_removed = n_raw - len(points)
    hand = bind_markers(template_V, template_F, template_markers, scan_markers)
    if len(hand) < 3:
        raise InputError(f"scan markers: {len(hand)} usable markers, need at least 3")
    cc = None
    if use_cc:

        cc = correlated_correspondence(template_V, template_F, points, normals, hand,
                                       replace(cc_config or CCConfig(), remove_outliers=False))
        ccm = cc.markers
        ccm = MarkerPairs(ccm.faces, ccm.bary, ccm.targets, ccm.weights * config.cc_weight, ccm.names)
    # every pass fits the same voxel-averaged scan with one search tree (CC above used the raw points)
    t0 = time.perf_counter()
    scan = replace(prepare_scan(points, normals, replace(config, remove_outliers=False)), n_removed=n_removed)
    t_prep = time.perf_counter() - t0
    res = register(template_V, template_F, scan, None, hand, config, coarse_markers=None if cc is None else ccm)
    res = refine(template_V, template_F, scan, None, hand, config, res, template_checked=True)
    res = replace(res, times={**res.times, "scan_prep": res.times.get("scan_prep", 0.0) + t_prep})
    return res, cc


def refine_schedule(config: RegistrationConfig) -> list[RegistrationConfig]:
    """The configs of the passes that follow the first one in :func:`register_scan`:
    ``config.stiff_passes`` stiff one-level passes, then ``config.refine_passes`` whole
    schedules, each Anderson-accelerated at depth ``config.refine_anderson``. (:func:`refine`
    runs all but the last ``fine_stiff_passes`` of the stiff ones on the template's proxy when it
    uses one, their stiffness scaled by the proxy's vertex share.)"""
    full = replace(config, anderson=config.refine_anderson)
    stiff = replace(full, stiffness=(config.stiff_stiffness,), marker_weight=(config.marker_weight[0],),
                    max_distance=(config.stiff_max_distance,), iterations=config.stiff_iterations)
    return [stiff] * config.stiff_passes + [full] * config.refine_passes


def _proxy_for(X0: np.ndarray, F: np.ndarray, config: RegistrationConfig):
    """The template's proxy for the stiff passes (:mod:`scape_core.proxy`), or None: not asked
    for, no stiff passes, a template too small to gain from one, or decimation failed (then the
    passes run on the full template, with a warning)."""
    if not config.coarse_vertices or config.stiff_passes <= config.fine_stiff_passes or \
            len(X0) < 2 * config.coarse_vertices:
        return None

    try:
        proxy = template_proxy(X0, F, config.coarse_vertices)
    except InputError as e:
        log.warning("registration: no proxy of the template (%s); the stiff passes run on the full template", e)
        return None
    return proxy


def refine(template_V: np.ndarray, template_F: np.ndarray, points: "np.ndarray | PreparedScan",
           normals: np.ndarray | None,
           hand: MarkerPairs, config: RegistrationConfig, first: RegistrationResult,
           template_checked: bool = False) -> RegistrationResult:
    """Run :func:`refine_schedule`'s passes from the fit ``first`` with the hand markers ``hand``
    only (the CC markers are off: the fit now says more than they do). With the template as the
    ARAP rest shape each pass pulls out more of the slide the CC-driven start left, and each
    softens the prior afresh at the joints its start shows. The stiff passes but the last
    ``config.fine_stiff_passes`` run on the template's proxy (``config.coarse_vertices``): the
    fit is restricted to it, the passes move its limbs, and the proxy's fit is prolonged back to
    the full template, which the remaining passes refine. Returns the last pass's result with the iterations, times and
    levels of all of them (a proxy pass's levels carry ``proxy_vertices``). ``template_checked``:
    the caller has run :func:`check_template` on this template already."""
    res = first
    scan = points if isinstance(points, PreparedScan) else prepare_scan(points, normals, config)
    X0 = np.asarray(template_V, dtype=np.float64)
    F = np.asarray(template_F, dtype=np.int64)
    if not template_checked:
        check_template(X0, F)
    t0 = time.perf_counter()
    proxy = _proxy_for(X0, F, config)
    t_proxy = time.perf_counter() - t0
    # every pass has the template (scaled) as its ARAP rest shape and the same clicks: build the
    # term once per mesh (cotangent weights, Laplacian, random walk) and rescale it per pass
    B = hand.matrix(F, len(X0)) if hand is not None and len(hand) else None
    arap = ArapSolver(X0, F, B, config.rotation_smoothing) if config.rest_shape == "template" else None
    n_proxy = config.stiff_passes - config.fine_stiff_passes if proxy is not None else 0
    if n_proxy:
        hand_c = proxy.markers(hand, X0)
        Bc = hand_c.matrix(proxy.F, proxy.n_vertices) if hand_c is not None and len(hand_c) else None
        arap_c = ArapSolver(np.asarray(proxy.V), np.asarray(proxy.F), Bc, config.rotation_smoothing) \
            if config.rest_shape == "template" else None
        Xc, dist_c = proxy.restrict(res.vertices), None
        ratio = proxy.n_vertices / len(X0)
    for p, cfg in enumerate(refine_schedule(config)):
        if p < n_proxy:
            cfg_c = replace(cfg, stiffness=(cfg.stiffness[0] * ratio,))
            nxt = register(proxy.V, proxy.F, scan, None, hand_c, cfg_c, initial_vertices=Xc,
                           initial_distortion=dist_c, template_checked=True, arap_template=arap_c)
            Xc, dist_c = nxt.vertices, nxt.distortion
            nxt = replace(nxt, levels=tuple({**lv, "proxy_vertices": proxy.n_vertices} for lv in nxt.levels
                                            if "level" in lv))
            if p == n_proxy - 1:
                # back to the full template: the proxy's fit prolonged, assessed as a fit of it
                t1 = time.perf_counter()
                X = proxy.prolong(Xc)
                fit = assess_fit(X, X0, F, scan, hand, cfg)
                ok = not fit["problems"]
                nxt = replace(nxt, vertices=X, converged=ok, distortion=fit["distortion"],
                              stretched_area=fit["stretched_area"], residual_median=fit["residual_median"],
                              residual_p95=fit["residual_p95"], coverage=fit["coverage"],
                              marker_rms=fit["marker_rms"],
                              message=("converged" if ok else "did not converge: " + "; ".join(fit["problems"]))
                              + " (prolonged from the template proxy)",
                              times={**nxt.times, "proxy": t_proxy + time.perf_counter() - t1})
        else:
            nxt = register(X0, F, scan, None, hand, cfg, initial_vertices=res.vertices,
                           initial_distortion=res.distortion, template_checked=True, arap_template=arap)
        times = {k: res.times.get(k, 0.0) + nxt.times.get(k, 0.0) for k in set(res.times) | set(nxt.times)}
        times[f"refine_pass_{p + 1}"] = nxt.times.get("total", 0.0)
        res = replace(nxt, iterations=res.iterations + nxt.iterations, times=times,
                      levels=tuple(lv for lv in res.levels if "level" in lv) + nxt.levels)
    return res


def register_one_scan(template_V: np.ndarray, template_F: np.ndarray, scan: Any, template_markers: dict[str, Any],
                      scan_markers: dict[str, Any], use_cc: bool = True,
                      config: RegistrationConfig = RegistrationConfig()) -> tuple[np.ndarray, dict]:
    """Scenario-runner stage: register one scan (a ``Scan``, a (points, normals) pair or points).

    Returns (V (n, 3) in the template's topology, diagnostics dict for metrics.json; its
    ``converged`` says whether V may be used, its ``correlated_correspondence`` entry holds
    the CC summary)."""
    P, N = scan_arrays(scan)
    res, cc = register_scan(template_V, template_F, P, N, template_markers, scan_markers, use_cc=use_cc,
                            config=config)
    diag = res.diagnostics()
    if cc is not None:
        diag["correlated_correspondence"] = cc.diagnostics
    return res.vertices, diag
