"""Correlated Correspondence (Anguelov, Srinivasan, Pang, Koller, Thrun, Davis; NIPS 2004), small version.

From a few (4-10) hand-placed marker pairs, find ~150 correspondence markers between the
template and a scan by *joint* inference over the correspondences of many template points:

* nodes: ``sampling.n_nodes`` template vertices spread by farthest-point sampling (geodesic-ish spacing);
* labels: for each node, ``sampling.n_candidates`` scan points (from a voxel-downsampled copy of the scan),
  the best ones under the unary cost;
* unary cost: (a) geodesic signature - the template node's geodesic distances to the hand
  markers should equal the candidate's geodesic distances (on a k-NN graph of the scan) to the
  scan's hand markers (geodesics are nearly pose invariant; nearby markers count more);
  (b) local surface descriptor - FPFH (Rusu et al. 2009) of the node vs the candidate;
* pairwise cost, on a graph joining each node to its nearest template nodes: the scan geodesic
  distance between the two candidates should equal the template geodesic distance between the
  nodes (isometry), and the Euclidean distance likewise (local rigidity);
* inference: loopy min-sum belief propagation with damping; the MAP label per node is its
  marker, with a confidence from the node's normalised belief (the marker's weight). Markers
  whose neighbours disagree with them (median pairwise residual above
  ``inference.max_pair_residual`` sigmas) are dropped. A confidence threshold is available but off by default: on the
  benchmark the confident markers were the *worse* ones (the flat torso gives many equally
  good labels, so its correct markers are unconfident), while the residual test lowers the
  outlier rate (docs/registration.md).

The template side (nodes, their descriptors and geodesics) is the same for every scan of one
template: it is kept on the :class:`scape_core.registration.PreparedTemplate` passed in.

Shapes: template V (n, 3), F (m, 3); scan points (p, 3), normals (p, 3) or None; hand markers as
:class:`scape_core.registration.MarkerPairs`. Never imports scape_sim, never sees truth.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from scape_core.errors import InputError
from scape_core.geometry.pointcloud import (
    estimate_normals,
    fpfh,
    knn_graph,
    remove_outliers,
    voxel_downsample,
)
from scape_core.geometry.rigid import similarity_transform
from scape_core.registration.config import CCConfig
from scape_core.registration.geodesics import mls_rigid_deform
from scape_core.registration.markers import MarkerPairs
from scape_core.registration.prepared import PreparedTemplate, prepared_template
from scape_core.registration.scan_input import PreparedScan, validate_scan

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CCResult:
    """markers: the accepted correspondence markers (template vertex -> scan position);
    node_vertices (k,) all nodes; labels_xyz (k, 3) MAP scan point per node; confidence (k,);
    accepted (k,) bool; diagnostics dict (iterations, energies, times)."""

    markers: MarkerPairs
    node_vertices: np.ndarray
    labels_xyz: np.ndarray
    confidence: np.ndarray
    accepted: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    candidates_xyz: np.ndarray | None = None     # (k, C, 3) the labels each node could take
    unary_xyz: np.ndarray | None = None          # (k, 3) the best candidate by the unary alone


def _loopy_bp(U: np.ndarray, edges: np.ndarray, Pw: np.ndarray, iterations: int, damping: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Min-sum loopy BP. U (k, C) unary; edges (E, 2) undirected; Pw (E, C, C) pairwise cost
    P[e, label of edges[e,0], label of edges[e,1]]. Returns beliefs (k, C), MAP labels (k,), iterations."""
    k, C = U.shape
    src = np.r_[edges[:, 0], edges[:, 1]]
    dst = np.r_[edges[:, 1], edges[:, 0]]
    PP = np.concatenate([Pw, np.transpose(Pw, (0, 2, 1))])       # (2E, C_src, C_dst)
    E2 = len(src)
    rev = np.r_[np.arange(E2 // 2, E2), np.arange(E2 // 2)]
    M = np.zeros((E2, C))
    it = 0
    for it in range(1, iterations + 1):
        inc = np.zeros((k, C))
        np.add.at(inc, dst, M)
        h = U[src] + inc[src] - M[rev]                           # (2E, C) belief of src minus msg from dst
        Mn = (h[:, :, None] + PP).min(axis=1)                    # (2E, C_dst)
        Mn -= Mn.min(axis=1, keepdims=True)
        delta = float(np.abs(Mn - M).max())
        M = damping * M + (1 - damping) * Mn
        if delta < 1e-4:
            break
    inc = np.zeros((k, C))
    np.add.at(inc, dst, M)
    B = U + inc
    return B, B.argmin(axis=1), it


def _greedy_vertex_cover(edges: np.ndarray, k: int) -> np.ndarray:
    """(k,) bool: a vertex cover of the undirected graph ``edges`` (E, 2) on k nodes, greedy by
    uncovered degree (every edge gets at least one end in the cover)."""
    cover = np.zeros(k, bool)
    live = np.ones(len(edges), bool)
    while live.any():
        deg = np.bincount(edges[live].ravel(), minlength=k)
        v = int(np.argmax(deg))
        cover[v] = True
        live &= (edges[:, 0] != v) & (edges[:, 1] != v)
    return cover


@dataclass(frozen=True)
class _Geodesics:
    """The geodesic inputs of the costs: nodes (k,) template vertex ids and their FPFH (k, 33) or
    None; node -> hand marker g_t_hm (k, K) and node -> node g_t_nn (k, k) template geodesics (m,
    scaled onto the scan's); the scan's k-NN graph G (S, S) over the voxel copy and its geodesics
    to the hand markers g_s_hm (S, K); the calibration scale."""

    nodes: np.ndarray
    Dt: np.ndarray | None
    g_t_hm: np.ndarray
    g_t_nn: np.ndarray
    G: sp.csr_matrix
    g_s_hm: np.ndarray
    geo_scale: float


def _scan_copy(points, normals, hand_markers: MarkerPairs, cfg: CCConfig):
    """The scan validated, outliers dropped (``sampling.remove_outliers``), normals estimated when
    not given: P (p, 3), N (p, 3), a closest-point tree over P; and its voxel copy Q (S, 3),
    QN (S, 3) at ``sampling.voxel``. ``points`` a :class:`PreparedScan`: its points, normals
    and tree as they are (its outlier test has run)."""
    if hand_markers is None or len(hand_markers) < 3:
        raise InputError(f"correlated correspondence: needs at least 3 hand markers, got "
                         f"{0 if hand_markers is None else len(hand_markers)}")
    if isinstance(points, PreparedScan):
        Q, QN = voxel_downsample(points.points, points.normals, cfg.sampling.voxel)
        return points.points, points.normals, points.tree, Q, QN
    P, N = validate_scan(points, normals, where="scan")
    if cfg.sampling.remove_outliers:
        keep = remove_outliers(P)
        P = P[keep]
        N = N[keep] if N is not None else None
    if N is None:

        N = estimate_normals(P)
    Q, QN = voxel_downsample(P, N, cfg.sampling.voxel)
    # sliding-midpoint tree without compact nodes: builds ~2x faster, the same neighbours
    return P, N, cKDTree(P, balanced_tree=False, compact_nodes=False), Q, QN


def _template_geodesics(pt: PreparedTemplate, hand_markers: MarkerPairs, cfg: CCConfig):
    """Nodes, their FPFH, the hand markers' vertices hm_vert (K,) and the node geodesics to the
    markers (unreached: 10 m) and to the other nodes, from the prepared template."""
    s = cfg.sampling
    nodes, Dt = pt.cc_nodes(s.n_nodes, s.seed, cfg.unary.descriptor_radius if cfg.unary.descriptor_weight > 0 else None)
    GT_nodes = pt.geodesics(nodes)
    hm_vert = pt.F[hand_markers.faces, np.argmax(hand_markers.bary, axis=1)]
    g_t_hm = GT_nodes[:, hm_vert]                                # (k, K) node -> hand marker
    g_t_nn = GT_nodes[:, nodes]                                  # (k, k)
    g_t_hm = np.where(np.isfinite(g_t_hm), g_t_hm, 10.0)
    return nodes, Dt, hm_vert, g_t_hm, g_t_nn


def _scan_geodesics(pt: PreparedTemplate, Q: np.ndarray, hand_markers: MarkerPairs, hm_vert: np.ndarray,
                    cfg: CCConfig):
    """The scan's k-NN graph G over Q, its geodesics to the hand markers g_s_hm (S, K; unreached:
    10 m), and the scale that maps the template's marker-to-marker geodesics onto the scan's (the
    two discrete geodesics, mesh edge paths and k-NN paths, zigzag differently), in [0.7, 1.4]."""
    G = knn_graph(Q, cfg.sampling.knn, 3.0 * cfg.sampling.voxel)
    tq = cKDTree(Q)
    _, hm_scan = tq.query(hand_markers.targets, workers=-1)
    g_s_hm = dijkstra(G, directed=True, indices=hm_scan).T      # (S, K); G is symmetric
    g_s_hm = np.where(np.isfinite(g_s_hm), g_s_hm, 10.0)
    gt_mm = pt.geodesics(hm_vert)[:, hm_vert]
    gs_mm = g_s_hm[hm_scan]
    iu = np.triu_indices(len(hm_vert), 1)
    ok = np.isfinite(gt_mm[iu]) & (gs_mm[iu] < 9.0) & (gt_mm[iu] > 0.05)
    geo_scale = float(np.median(gs_mm[iu][ok] / gt_mm[iu][ok])) if ok.sum() >= 2 else 1.0
    geo_scale = float(np.clip(geo_scale, 0.7, 1.4))
    return G, g_s_hm, geo_scale


def _unary(geo: _Geodesics, Q: np.ndarray, QN: np.ndarray, hand_markers: MarkerPairs, pt: PreparedTemplate,
           prior_vertices: np.ndarray | None, cfg: CCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Candidates cand (k, C) scan ids per node and their unary costs U (k, C): the geodesic
    signature, the FPFH distance and (``unary.prior_weight`` > 0) the spatial prior, whose
    candidates are half near the predicted position."""
    u = cfg.unary
    g_t_hm, g_s_hm, nodes = geo.g_t_hm, geo.g_s_hm, geo.nodes
    k = len(nodes)
    wk = np.exp(-g_t_hm / u.signature_range) * hand_markers.weights[None, :]   # (k, K)
    wk = wk / wk.sum(1, keepdims=True)
    # cost[i, s] = sum_K a[i,K] (g_t_hm[i,K] - g_s_hm[s,K])^2 with a = wk / sigma[i,K]^2 (the
    # scale grows with the template geodesic), expanded into three matrix products
    a_ik = wk / (u.sigma_signature + cfg.pairwise.sigma_pair_rel * g_t_hm) ** 2
    Cs = ((a_ik * g_t_hm ** 2).sum(1)[:, None] - 2.0 * (a_ik * g_t_hm) @ g_s_hm.T + a_ik @ (g_s_hm ** 2).T)
    np.maximum(Cs, 0.0, out=Cs)                                  # rounding of the expansion
    if u.descriptor_weight > 0:
        Ds = fpfh(Q, QN, u.descriptor_radius)
        # L1 distance of the normalised FPFH histograms, in [0, 2]
        Cd = cdist(geo.Dt, Ds, "cityblock")
        Cs = Cs + u.descriptor_weight * Cd / max(float(np.median(Cd)), 1e-9)
    C = min(cfg.sampling.n_candidates, len(Q))
    if u.prior_weight > 0 and (prior_vertices is not None or len(hand_markers) >= 4):
        # spatial prior: where a geodesic moving-least-squares rigid deformation by the hand
        # markers puts each node (a weak unary term, and half of the candidates come from near it)

        if prior_vertices is not None:
            pred = np.asarray(prior_vertices, float)[nodes]
        else:
            V, F = pt.V, pt.F
            s_, _, _ = similarity_transform(hand_markers.positions(V, F), hand_markers.targets, hand_markers.weights)
            pred = mls_rigid_deform(V, F, hand_markers, scale=s_, h=0.05, template=pt)[nodes]
        dpred = np.linalg.norm(Q[None, :, :] - pred[:, None, :], axis=2)            # (k, S)
        Cs = Cs + u.prior_weight * (dpred / u.prior_sigma) ** 2
        Cn = C // 2
        near = np.argpartition(dpred, Cn - 1, axis=1)[:, :Cn]
        best = np.argsort(Cs, axis=1)[:, :C]
        cand = np.empty((k, C), np.int64)
        for i in range(k):
            merged = list(dict.fromkeys(list(near[i]) + list(best[i])))[:C]
            cand[i] = merged
    else:
        cand = np.argpartition(Cs, C - 1, axis=1)[:, :C]             # (k, C) scan indices
    return cand, np.take_along_axis(Cs, cand, axis=1)


#: sources per Dijkstra call in :func:`_candidate_geodesics`: its (sources, S) output stays small
#: enough to be reused from cache rather than written afresh for every source at once
DIJKSTRA_CHUNK = 128


def _candidate_geodesics(G: sp.csr_matrix, sources: np.ndarray, limit: float, rows: np.ndarray,
                         cols: np.ndarray) -> np.ndarray:
    """(E, C, C) scan geodesics (m; inf beyond ``limit``) from source ``sources[rows[e, i]]`` to
    scan point ``cols[e, j]``, over the symmetric graph G (S, S) (:func:`knn_graph`'s, so its
    shortest paths are run as directed ones: the same distances without a transposed copy).
    The sources run :data:`DIJKSTRA_CHUNK` at a time, each chunk's rows gathered at once."""
    E, C = rows.shape
    out = np.empty((E * C, C))
    r = rows.ravel()
    order = np.argsort(r, kind="stable")
    bounds = np.searchsorted(r[order], np.arange(0, len(sources) + DIJKSTRA_CHUNK, DIJKSTRA_CHUNK))
    e_of = np.repeat(np.arange(E), C)
    for c, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
        if lo == hi:
            continue
        s0 = c * DIJKSTRA_CHUNK
        D = dijkstra(G, directed=True, indices=sources[s0:s0 + DIJKSTRA_CHUNK], limit=limit)
        sel = order[lo:hi]
        out[sel] = D[(r[sel] - s0)[:, None], cols[e_of[sel]]]
    return out.reshape(E, C, C)


def _pairwise(geo: _Geodesics, V: np.ndarray, Q: np.ndarray, cand: np.ndarray, cfg: CCConfig
              ) -> tuple[np.ndarray, np.ndarray]:
    """The node graph e (E, 2) (each node to its ``sampling.neighbours`` geodesically nearest
    nodes) and the truncated pairwise costs Pw (E, C, C): scan geodesic and Euclidean distances
    between the two candidates against the template's, in sigmas squared."""
    g_t_nn, nodes = geo.g_t_nn, geo.nodes
    k, C = cand.shape
    order = np.argsort(g_t_nn, axis=1)[:, 1:cfg.sampling.neighbours + 1]
    e = np.sort(np.column_stack([np.repeat(np.arange(k), order.shape[1]), order.ravel()]), axis=1)
    e = np.unique(e, axis=0)
    # scan geodesics are needed from one end of each edge only: orient every edge out of a
    # (greedy) vertex cover of the node graph, so the Dijkstra runs from fewer candidates
    cover = _greedy_vertex_cover(e, k)
    flip = ~cover[e[:, 0]]
    e[flip] = e[flip][:, ::-1]
    uniq, inv = np.unique(cand[cover].ravel(), return_inverse=True)
    cand_u = np.zeros((k, C), np.int64)
    cand_u[cover] = inv.reshape(-1, C)
    ge = g_t_nn[e[:, 0], e[:, 1]]
    # search radius of the scan geodesics: enough for 95 % of the node pairs (the rest, long
    # pairs, saturate at the truncation and constrain nothing)
    dmax = float(np.percentile(ge[np.isfinite(ge)], 95)) * 1.5 + 0.03
    gt_ab = g_t_nn[e[:, 0], e[:, 1]]                              # (E,)
    et_ab = np.linalg.norm(V[nodes[e[:, 0]]] - V[nodes[e[:, 1]]], axis=1)
    ga = cand_u[e[:, 0]]                                          # (E, C) rows into the sources
    gb = cand[e[:, 1]]                                            # (E, C) columns (scan ids)
    gs_ab = _candidate_geodesics(geo.G, uniq, dmax, ga, gb)      # (E, C, C)
    gs_ab[~np.isfinite(gs_ab)] = 10.0                            # unreached pairs (only these are read)
    es_ab = np.linalg.norm(Q[cand[e[:, 0]]][:, :, None, :] - Q[cand[e[:, 1]]][:, None, :, :], axis=-1)
    pw = cfg.pairwise
    sig = pw.sigma_pair_rel * gt_ab + pw.sigma_pair_abs
    sig_e = pw.sigma_pair_rel * et_ab + pw.sigma_pair_abs
    Pw = ((gs_ab - gt_ab[:, None, None]) / sig[:, None, None]) ** 2 + \
        pw.euclid_weight * ((es_ab - et_ab[:, None, None]) / sig_e[:, None, None]) ** 2
    return e, np.minimum(Pw, 25.0)                                # truncated: robust to the odd bad pair


def _accept(B: np.ndarray, lab: np.ndarray, e: np.ndarray, Pw: np.ndarray, cfg: CCConfig
            ) -> tuple[np.ndarray, np.ndarray]:
    """Per node the confidence (k,) of its MAP label (its normalised belief) and whether its
    marker is accepted (k,) bool: confident enough and its neighbours agree (median pairwise
    residual in sigmas within ``inference.max_pair_residual``)."""
    k = len(lab)
    Bn = B - B.min(1, keepdims=True)
    prob = np.exp(-Bn)
    prob /= prob.sum(1, keepdims=True)
    conf = prob[np.arange(k), lab]
    # pairwise residual of the MAP labelling, per node (in sigmas)
    r = np.sqrt(Pw[np.arange(len(e)), lab[e[:, 0]], lab[e[:, 1]]])
    node_res = np.full(k, np.inf)
    for a in range(k):
        m = (e[:, 0] == a) | (e[:, 1] == a)
        if m.any():
            node_res[a] = float(np.median(r[m]))
    return conf, (conf >= cfg.inference.min_confidence) & (node_res <= cfg.inference.max_pair_residual)


def correlated_correspondence(
    template_V: np.ndarray,
    template_F: np.ndarray,
    points: "np.ndarray | PreparedScan",
    normals: np.ndarray | None,
    hand_markers: MarkerPairs,
    config: CCConfig = CCConfig(),
    prior_vertices: np.ndarray | None = None,
    template: PreparedTemplate | None = None,
) -> CCResult:
    """Correspondence markers between the template and a scan, by joint inference (see module doc).

    ``points`` (p, 3) with ``normals`` (p, 3) or None, or a :class:`PreparedScan` (then
    ``normals`` and ``sampling.remove_outliers`` are not used: the prepared scan's outlier test,
    normals and tree serve, as in :func:`~scape_core.registration.register_scan`).

    ``prior_vertices`` (n, 3): where each template vertex is expected on the scan (e.g. a first
    registration); with ``config.unary.prior_weight`` > 0 it adds a unary pull and candidates near
    it (without it the prior is the hand-marker MLS deformation).
    ``template``: a :class:`PreparedTemplate` of ``(template_V, template_F)`` that keeps the
    template side for the next scan (else one is built for this call).
    Needs >= 3 hand markers. Returns a :class:`CCResult`; ``result.markers`` go to
    :func:`scape_core.registration.register` together with the hand markers.
    """
    t0 = time.perf_counter()
    cfg = config
    V = np.asarray(template_V, float)
    F = np.asarray(template_F, np.int64)
    P, N, P_tree, Q, QN = _scan_copy(points, normals, hand_markers, cfg)
    pt = prepared_template(V, F, template)
    times = {"prep": time.perf_counter() - t0}

    # ---- template side: nodes, geodesics (the same for every scan of one template: kept on pt)
    t1 = time.perf_counter()
    nodes, Dt, hm_vert, g_t_hm, g_t_nn = _template_geodesics(pt, hand_markers, cfg)
    k = len(nodes)
    times["template_geodesics"] = time.perf_counter() - t1

    # ---- scan side: graph, geodesics to the hand markers, calibration
    t1 = time.perf_counter()
    G, g_s_hm, geo_scale = _scan_geodesics(pt, Q, hand_markers, hm_vert, cfg)
    geo = _Geodesics(nodes, Dt, g_t_hm * geo_scale, g_t_nn * geo_scale, G, g_s_hm, geo_scale)
    times["scan_geodesics"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    cand, U = _unary(geo, Q, QN, hand_markers, pt, prior_vertices, cfg)
    C = cand.shape[1]
    times["unary"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    e, Pw = _pairwise(geo, V, Q, cand, cfg)
    times["pairwise"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    B, lab, iters = _loopy_bp(U, e, Pw, cfg.inference.iterations, cfg.inference.damping)
    times["bp"] = time.perf_counter() - t1
    conf, accepted = _accept(B, lab, e, Pw, cfg)
    sel = cand[np.arange(k), lab]
    xyz = Q[sel]
    # snap to the nearest scan point (the voxel centroid can sit off the surface)
    _, ii = P_tree.query(xyz, workers=-1)
    xyz = P[ii]
    energy = float(U[np.arange(k), lab].sum() + Pw[np.arange(len(e)), lab[e[:, 0]], lab[e[:, 1]]].sum())
    markers = MarkerPairs.from_vertices(F, nodes[accepted], xyz[accepted], weights=conf[accepted],
                                        names=tuple(f"cc_{int(v)}" for v in nodes[accepted]))
    times["total"] = time.perf_counter() - t0
    diag = {"n_nodes": int(k), "n_candidates": int(C), "n_accepted": int(accepted.sum()),
            "n_pair_edges": int(len(e)), "scan_voxels": int(len(Q)), "bp_iterations": int(iters),
            "map_energy": energy, "geodesic_scale": geo_scale, "median_confidence": float(np.median(conf)), "times_s": times}
    log.info("correlated correspondence: %d/%d markers accepted in %.1f s", accepted.sum(), k, times["total"])
    return CCResult(markers, nodes, xyz, conf, accepted, diag, Q[cand], Q[cand[np.arange(k), U.argmin(1)]])
