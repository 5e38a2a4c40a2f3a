"""Registration of a scan end to end: hand markers -> Correlated Correspondence markers -> non-rigid registration -> refinement schedule.

One :class:`scape_core.registration.PreparedTemplate` per template, passed to every scan, keeps
the per-template work (surface index, geodesic rows, CC nodes, proxy) between scans.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any, Callable

import numpy as np

from scape_core.errors import InputError
from scape_core.registration.config import CCConfig, RegistrationConfig, RegistrationResult
from scape_core.registration.correspondence import CCResult, correlated_correspondence
from scape_core.io.adapters import point_arrays
from scape_core.parallel import one_blas_thread
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.nonrigid import ArapSolver, assess_fit, initial_shape, merged_markers, register
from scape_core.registration.prepared import PreparedTemplate, bind_markers, prepared_template
from scape_core.registration.proxy import TemplateProxy
from scape_core.registration.scan_input import PreparedScan, prepare_scan

log = logging.getLogger(__name__)

#: (m) the proxy passes fit the scan averaged on this grid (:meth:`PreparedScan.coarser`): the proxy's
#: vertices are centimetres apart, and its closest-point queries are the passes' largest cost
PROXY_SCAN_VOXEL = 0.006


@one_blas_thread
def register_scan(
    template_V: np.ndarray,
    template_F: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray | None,
    template_markers: dict[str, Any],
    scan_markers: dict[str, Any],
    use_cc: bool = True,
    config: RegistrationConfig = RegistrationConfig(),
    cc_config: CCConfig | None = None,
    template: PreparedTemplate | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[RegistrationResult, CCResult | None]:
    """Scenario stage "register one scan": hand markers -> Correlated Correspondence markers ->
    non-rigid registration (a first pass, on the template's proxy when the stiff passes use one
    (:func:`first_pass_on_proxy`), then :func:`refine`'s passes). Returns (RegistrationResult,
    CCResult or None).

    template_markers / scan_markers: name -> (3,) positions (scan names must be template names).
    ``config.passes.cc_weight`` scales the CC markers' confidences relative to the hand markers
    (weight 1). ``template``: a :class:`PreparedTemplate` of ``(template_V, template_F)`` to keep
    the per-template work for the next scan (else one is built for this call).
    ``progress``: optional ``progress(done, total, what)``, called with done = 0, 1, ..., total
    over the steps (Correlated Correspondence when ``use_cc``, the first pass, each pass of
    :func:`refine_schedule`), ``what`` naming the step then running ("done" at the end).
    """
    n_steps = int(use_cc) + 1 + len(refine_schedule(config))
    pt = prepared_template(template_V, template_F, template)
    # one prepared scan (averaged, outliers dropped, one search tree) for CC and every pass
    t0 = time.perf_counter()
    scan = prepare_scan(points, normals, config)
    t_prep = time.perf_counter() - t0
    hand = bind_markers(template_V, template_F, template_markers, scan_markers, template=pt)
    if len(hand) < 3:
        raise InputError(f"scan markers: {len(hand)} usable markers, need at least 3")
    cc = None
    if progress:
        progress(0, n_steps, "Correlated Correspondence" if use_cc else "first pass")
    if use_cc:
        cc = correlated_correspondence(template_V, template_F, scan, None, hand, cc_config or CCConfig(), template=pt)
        ccm = cc.markers
        ccm = MarkerPairs(ccm.faces, ccm.bary, ccm.targets, ccm.weights * config.passes.cc_weight, ccm.names)
        if progress:
            progress(1, n_steps, "first pass")
    proxy = proxy_for(pt, config)
    if proxy is not None:
        res = first_pass_on_proxy(pt, proxy, scan, hand, None if cc is None else ccm, config)
    else:
        res = register(template_V, template_F, scan, None, hand, config, coarse_markers=None if cc is None else ccm,
                       template=pt)
    first = n_steps - len(refine_schedule(config))       # the steps done once the first pass is
    if progress:
        progress(first, n_steps, pass_name(config, 0))
    res = refine(template_V, template_F, scan, None, hand, config, res, template_checked=True, template=pt,
                 progress=None if progress is None else
                 (lambda done, total, what: progress(first + done, first + total, what)),
                 first_on_proxy=proxy is not None)
    res = replace(res, times={**res.times, "scan_prep": res.times.get("scan_prep", 0.0) + t_prep})
    return res, cc


def first_pass_on_proxy(template: PreparedTemplate, proxy: TemplateProxy, scan: PreparedScan, hand: MarkerPairs,
                        coarse: MarkerPairs | None, config: RegistrationConfig) -> RegistrationResult:
    """The first pass of :func:`register_scan` when the stiff passes run on the template's proxy:
    its start (the markers' similarity and geodesic MLS deformation) is made on the full
    template, carried to the proxy, and the level schedule runs there, with the hand and coarse
    markers moved onto the proxy and the stiffness scaled by the proxy's share of the vertices
    (as the stiff passes on it are). The stiff passes then go on from this fit: their first step
    would carry a full-template fit to the proxy anyway, so a first pass on the full template
    would fit detail that is thrown away. Returns the result on the proxy (its vertices (c, 3),
    its levels carrying ``proxy_vertices``)."""
    X0, F = template.V, template.F
    markers, n_fine = merged_markers(hand, coarse)
    B = markers.matrix(F, len(X0)) if markers is not None and len(markers) else None
    X, _ = initial_shape(X0, F, markers, B, n_fine, None, config, template)
    ratio = proxy.n_vertices / len(X0)
    cfg = config.updated("levels", stiffness=tuple(w * ratio for w in config.levels.stiffness))
    res = register(proxy.V, proxy.F, scan.coarser(PROXY_SCAN_VOXEL), None, proxy.markers(hand, X0), cfg,
                   coarse_markers=proxy.markers(coarse, X0), initial_vertices=proxy.restrict(X), initial_is_fit=False,
                   template_checked=True)
    return replace(res, levels=tuple({**lv, "proxy_vertices": proxy.n_vertices} if "level" in lv else lv
                                     for lv in res.levels))


def refine_schedule(config: RegistrationConfig) -> list[RegistrationConfig]:
    """The configs of the passes that follow the first one in :func:`register_scan`:
    ``config.passes.stiff_passes`` stiff one-level passes, then ``passes.refine_passes`` whole
    schedules, each Anderson-accelerated at depth ``passes.refine_anderson``. (:func:`refine`
    runs all but the last ``passes.fine_stiff_passes`` of the stiff ones on the template's proxy
    when it uses one, their stiffness scaled by the proxy's vertex share.)"""
    ps = config.passes
    full = config.updated("levels", anderson=ps.refine_anderson)
    stiff = full.updated("levels", stiffness=(ps.stiff_stiffness,), marker_weight=(config.levels.marker_weight[0],),
                         max_distance=(ps.stiff_max_distance,), iterations=ps.stiff_iterations)
    return [stiff] * ps.stiff_passes + [full] * ps.refine_passes


def proxy_for(template: PreparedTemplate, config: RegistrationConfig) -> TemplateProxy | None:
    """The template's proxy for the stiff passes (:mod:`scape_core.registration.proxy`, kept on
    ``template``), or None: not asked for, no stiff passes, a template too small to gain from
    one, or decimation failed (then the passes run on the full template, with a warning)."""
    ps = config.passes
    if not ps.coarse_vertices or ps.stiff_passes <= ps.fine_stiff_passes or \
            template.n_vertices < 2 * ps.coarse_vertices:
        return None

    try:
        proxy = template.proxy(ps.coarse_vertices)
    except InputError as e:
        log.warning("registration: no proxy of the template (%s); the stiff passes run on the full template", e)
        return None
    return proxy


class ProxyPasses:
    """The stiff passes on the template's proxy: the hand markers moved onto it, its ARAP term
    (built once, rescaled per pass, when the rest shape is the template), the proxy's current fit
    ``X`` (c, 3) (first: the full fit restricted to it) and that fit's distortion, and the proxy's
    share of the template's vertices (``ratio``, which scales the passes' stiffness)."""

    def __init__(self, proxy: TemplateProxy, X0: np.ndarray, hand: MarkerPairs, start: np.ndarray,
                 config: RegistrationConfig, start_on_proxy: bool = False, start_distortion: float | None = None):
        self.proxy = proxy
        self.hand = proxy.markers(hand, X0)
        Bc = self.hand.matrix(proxy.F, proxy.n_vertices) if self.hand is not None and len(self.hand) else None
        self.arap = ArapSolver(np.asarray(proxy.V), np.asarray(proxy.F), Bc, config.arap.rotation_smoothing) \
            if config.arap.rest_shape == "template" else None
        self.X, self.distortion = (start, start_distortion) if start_on_proxy else (proxy.restrict(start), None)
        self.ratio = proxy.n_vertices / len(X0)

    def run(self, scan: PreparedScan, cfg: RegistrationConfig) -> RegistrationResult:
        """One stiff pass ``cfg`` on the proxy (its stiffness scaled by ``ratio``) from the proxy's
        fit, which it replaces; the result's levels carry ``proxy_vertices``."""
        proxy = self.proxy
        cfg_c = cfg.updated("levels", stiffness=(cfg.levels.stiffness[0] * self.ratio,))
        nxt = register(proxy.V, proxy.F, scan, None, self.hand, cfg_c, initial_vertices=self.X,
                       initial_distortion=self.distortion, template_checked=True, arap_template=self.arap)
        self.X, self.distortion = nxt.vertices, nxt.distortion
        return replace(nxt, levels=tuple({**lv, "proxy_vertices": proxy.n_vertices} for lv in nxt.levels
                                         if "level" in lv))

    def back(self, nxt: RegistrationResult, X0: np.ndarray, F: np.ndarray, scan: PreparedScan, hand: MarkerPairs,
             cfg: RegistrationConfig, t_proxy: float) -> RegistrationResult:
        """``nxt`` (the last proxy pass) with the proxy's fit prolonged to the full template
        ``(X0, F)`` and assessed as a fit of it (``cfg``); ``t_proxy`` (s) is added to its time."""
        t1 = time.perf_counter()
        X = self.proxy.prolong(self.X)
        fit = assess_fit(X, X0, F, scan, hand, cfg)
        ok = not fit["problems"]
        return replace(nxt, vertices=X, converged=ok, distortion=fit["distortion"],
                       stretched_area=fit["stretched_area"], residual_median=fit["residual_median"],
                       residual_p95=fit["residual_p95"], coverage=fit["coverage"], marker_rms=fit["marker_rms"],
                       message=("converged" if ok else "did not converge: " + "; ".join(fit["problems"]))
                       + " (prolonged from the template proxy)",
                       times={**nxt.times, "proxy": t_proxy + time.perf_counter() - t1})


@one_blas_thread
def refine(template_V: np.ndarray, template_F: np.ndarray, points: "np.ndarray | PreparedScan",
           normals: np.ndarray | None,
           hand: MarkerPairs, config: RegistrationConfig, first: RegistrationResult,
           template_checked: bool = False, template: PreparedTemplate | None = None,
           progress: Callable[[int, int, str], None] | None = None,
           first_on_proxy: bool = False) -> RegistrationResult:
    """Run :func:`refine_schedule`'s passes from the fit ``first`` with the hand markers ``hand``
    only (the CC markers are off: the fit now says more than they do). With the template as the
    ARAP rest shape each pass pulls out more of the slide the CC-driven start left, and each
    softens the prior afresh at the joints its start shows. The stiff passes but the last
    ``config.passes.fine_stiff_passes`` run on the template's proxy (``passes.coarse_vertices``):
    the fit is restricted to it, the passes move its limbs, and the proxy's fit is prolonged back
    to the full template, which the remaining passes refine. Returns the last pass's result with
    the iterations, times and levels of all of them (a proxy pass's levels carry
    ``proxy_vertices``). ``template_checked``: the caller has run :func:`check_template` on this
    template already; ``template``: a :class:`PreparedTemplate` of ``(template_V, template_F)``
    that keeps the proxy for the next scan (else one is built for this call). ``progress``:
    optional ``progress(done, total, what)`` after each pass (done = 1, ..., the number of passes;
    not called when there are none). ``first_on_proxy``: ``first`` is a fit of the proxy
    (:func:`first_pass_on_proxy`), which the proxy passes go on from (an :class:`InputError`
    when this config runs no pass on the proxy)."""
    res = first
    scan = points if isinstance(points, PreparedScan) else prepare_scan(points, normals, config)
    X0 = np.asarray(template_V, dtype=np.float64)
    F = np.asarray(template_F, dtype=np.int64)
    pt = prepared_template(X0, F, template)
    if not template_checked:
        pt.check()
    t0 = time.perf_counter()
    proxy = proxy_for(pt, config)
    t_proxy = time.perf_counter() - t0
    # every pass has the template (scaled) as its ARAP rest shape and the same clicks: build the
    # term once per mesh (cotangent weights, Laplacian, random walk) and rescale it per pass
    B = hand.matrix(F, len(X0)) if hand is not None and len(hand) else None
    arap = ArapSolver(X0, F, B, config.arap.rotation_smoothing) if config.arap.rest_shape == "template" else None
    n_proxy = config.passes.stiff_passes - config.passes.fine_stiff_passes if proxy is not None else 0
    if first_on_proxy and not n_proxy:
        raise InputError("refine: the first fit is on the template's proxy, but this config runs no pass on it "
                         "(passes.coarse_vertices, stiff_passes, fine_stiff_passes)")
    on_proxy = ProxyPasses(proxy, X0, hand, res.vertices, config, first_on_proxy, res.distortion) if n_proxy else None
    schedule = refine_schedule(config)
    for p, cfg in enumerate(schedule):
        if p < n_proxy:
            nxt = on_proxy.run(scan.coarser(PROXY_SCAN_VOXEL), cfg)
            if p == n_proxy - 1:
                nxt = on_proxy.back(nxt, X0, F, scan, hand, cfg, t_proxy)
        else:
            nxt = register(X0, F, scan, None, hand, cfg, initial_vertices=res.vertices,
                           initial_distortion=res.distortion, template_checked=True, arap_template=arap,
                           template=pt)
        times = {k: res.times.get(k, 0.0) + nxt.times.get(k, 0.0) for k in set(res.times) | set(nxt.times)}
        times[f"refine_pass_{p + 1}"] = nxt.times.get("total", 0.0)
        res = replace(nxt, iterations=res.iterations + nxt.iterations, times=times,
                      levels=tuple(lv for lv in res.levels if "level" in lv) + nxt.levels)
        if progress:
            progress(p + 1, len(schedule), pass_name(config, p + 1))
    return res


def pass_name(config: RegistrationConfig, p: int) -> str:
    """What :func:`refine` runs as its pass ``p`` (from 0): "stiff pass 1 of 3", "refine pass 2 of
    2"; "done" past the last."""
    ps = config.passes
    n = ps.stiff_passes + ps.refine_passes
    if p >= n:
        return "done"
    return f"stiff pass {p + 1} of {ps.stiff_passes}" if p < ps.stiff_passes else \
        f"refine pass {p - ps.stiff_passes + 1} of {ps.refine_passes}"


def register_one_scan(template_V: np.ndarray, template_F: np.ndarray, scan: Any, template_markers: dict[str, Any],
                      scan_markers: dict[str, Any], use_cc: bool = True,
                      config: RegistrationConfig = RegistrationConfig(),
                      template: PreparedTemplate | None = None,
                      progress: Callable[[int, int, str], None] | None = None) -> tuple[np.ndarray, dict]:
    """Scenario-runner stage: register one scan (a ``Scan``, a (points, normals) pair or points).
    ``template``: a :class:`PreparedTemplate` of ``(template_V, template_F)`` shared by the
    scans of one template (else one is built for this call); ``progress``: as for
    :func:`register_scan`.

    Returns (V (n, 3) in the template's topology, diagnostics dict for metrics.json; its
    ``converged`` says whether V may be used, its ``correlated_correspondence`` entry holds
    the CC summary)."""
    P, N = point_arrays(scan)
    res, cc = register_scan(template_V, template_F, P, N, template_markers, scan_markers, use_cc=use_cc,
                            config=config, template=template, progress=progress)
    diag = res.diagnostics
    if cc is not None:
        diag["correlated_correspondence"] = cc.diagnostics
    return res.vertices, diag
