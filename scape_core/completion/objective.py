"""The completion objective that compares fits of the same scan (restarts, hops, retries), and the fit-quality tests that flag a poor fit."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from scipy.spatial import cKDTree

from scape_core.completion.alternation import CompletionModel
from scape_core.completion.marker_map import (
    marker_arrays,
    marker_map_from_model,
)
from scape_core.completion.scan_terms import check_scan
from scape_core.completion.settings import CompletionSettings, normal_cos_for
from scape_core.completion.state import Completion
from scape_core.errors import InputError
from scape_core.geometry.mesh import vertex_areas, vertex_normals
from scape_core.geometry.pointcloud import is_single_view
from scape_core.model.pose_prior import PosePrior


def completion_objective(model: Any, completion: Completion, scan_points: Any = None, scan_normals: Any = None,
                         markers: Mapping[str, Any] | None = None, marker_map: Mapping[str, int] | None = None,
                         settings: CompletionSettings | None = None, gate: float = 0.02) -> dict[str, float]:
    """The completion objective of one result on a fixed footing, to compare completions of the
    same data (e.g. fits from different starts).

    The energy a fit logs (``diagnostics["energy"]``) counts only the correspondences that fit
    accepted, so a fit that leaves more of the scan unmatched can log less. Here every scan point
    counts: its point-to-plane distance to the nearest vertex (that vertex's normal; a point whose
    normal disagrees, cos <= :func:`normal_cos_for`, counts as ``gate``), truncated at ``gate`` (m), squared,
    times ``scan_weight`` and ``scan_subsample`` / (number of points) (so its scale matches the
    fit's own data term). With the deformation E_H of the mesh given its part rotations and shape,
    the shape prior lambda ||beta||^2, the pose prior as the rotation step weighs it (``pose_prior``
    x ``marker_weight``) and the markers' ``marker_weight`` ||y_l - z_l||^2. Returns the terms
    (m^2) and their ``total``; lower is better. scan_points / scan_normals (p, 3) m."""
    s = settings or CompletionSettings()
    if not (isinstance(gate, (int, float)) and np.isfinite(gate) and gate > 0):
        raise InputError(f"completion objective: gate must be a positive number of metres, got {gate!r}")
    mdl = CompletionModel(model, None)
    R = np.asarray(completion.part_rotations, np.float64)
    Y = np.asarray(completion.vertices, np.float64)
    beta = None if completion.shape is None or mdl.mu is None else np.asarray(completion.shape, np.float64)
    e = mdl.edges_fixed(R, mdl.unrotated(R), beta)
    prior = model.pose_prior if s.weights.pose_prior > 0 else None
    ids, Z = np.zeros(0, np.int64), np.zeros((0, 3))
    if markers:
        mm = dict(marker_map) if marker_map is not None else marker_map_from_model(model)
        ids, Z, _ = marker_arrays(markers, mm, model.n_vertices)
    return objective_terms(model, R, Y, beta, e, check_scan(scan_points, scan_normals), ids, Z, prior, s, gate)


def objective_terms(model: Any, R: np.ndarray, Y: np.ndarray, beta: np.ndarray | None, e: np.ndarray,
                     scan: tuple[np.ndarray, np.ndarray] | None, ids: np.ndarray, Z: np.ndarray,
                     prior: PosePrior | None, s: CompletionSettings, gate: float) -> dict[str, float]:
    """The terms of :func:`completion_objective` for mesh Y (n, 3) at part rotations R, shape beta,
    the model's edges at them e (m, 2, 3) (R S(beta) Q(R) v_hat), a checked scan (P, N) or None,
    markers Z (k, 3) on vertices ids, the pose prior (or None)."""
    r = model.solver.edges_of(Y) - e
    out = {"deformation": float((r * r).sum()),
           "shape_prior": 0.0 if beta is None else float(s.weights.shape_prior * beta @ beta),
           "pose_prior": 0.0, "scan": 0.0, "markers": 0.0}
    if prior is not None:
        out["pose_prior"] = float(s.weights.pose_prior * s.weights.marker * prior.squared_distances(R, model.part_parent).sum())
    if scan is not None:
        P, N = scan
        NY = vertex_normals(Y, model.faces)
        _, i = cKDTree(Y).query(P, k=1)
        d = np.abs(np.einsum("ij,ij->i", P - Y[i], NY[i]))
        d = np.where(np.einsum("ij,ij->i", NY[i], N) > normal_cos_for(s, N), np.minimum(d, gate), gate)
        out["scan"] = float(s.weights.scan * (d @ d) * min(1.0, s.correspondences.scan_subsample / len(P)))
    if len(ids):
        out["markers"] = float(s.weights.marker * ((Y[ids] - Z) ** 2).sum())
    out["total"] = float(sum(out.values()))
    return out


def standing_warnings(d: dict) -> list[str]:
    """The warnings of a fit's initialisation and retry (no start explained the scan, the search
    found no good pose): they still stand after the fit is refined from its state."""
    return [w for w in d["warnings"] if w.startswith(("no other start", "the automatic initialisation"))]


#: cap (m) of the scan -> mesh distance averaged to compare fits of one scan from different starts
TRUNCATE_M = 0.08


def model_void(Y: np.ndarray, F: np.ndarray, P: np.ndarray, N: np.ndarray, tree: cKDTree,
                void_distance: float = 0.10, margin: float = 0.02) -> dict | None:
    """How much of a completed mesh lies where an *all-around* scan has no data; None for a
    single view (its far side is unseen by design).

    Y (n, 3) m, F (m, 3) the completed mesh; P, N (p, 3) the scan and its normals; tree: a k-d
    tree of P. Only vertices inside the scan's bounding box shrunk by ``margin`` m count (a
    raised hand above the scanner's range is missing, not misplaced). Returns area_fraction:
    the share of the mesh's area at those vertices farther than ``void_distance`` m from every
    scan point, and truncated_mm: their mean distance truncated at TRUNCATE_M (mm), over all
    vertices (outside the box: 0). On 24 held-out WBX GT meshes at most 0.34 % of the area lies
    over 8 cm and none over 12 cm; a forearm and hand built the wrong way round put 1.3 % over
    12 cm."""

    if is_single_view(N):
        return None
    d, _ = tree.query(Y, k=1)
    lo, hi = P.min(0) + margin, P.max(0) - margin
    d = np.where(np.all((Y > lo) & (Y < hi), axis=1), d, 0.0)
    a = vertex_areas(Y, F)
    return {"area_fraction": float(a[d > void_distance].sum() / max(a.sum(), 1e-30)),
            "truncated_mm": float(np.minimum(d, TRUNCATE_M).mean() * 1e3)}


def is_misfit(d: dict) -> bool:
    """A fit's diagnostics say a limb is likely misplaced: part of the scan is unexplained, or
    part of the body lies where an all-around scan has no data. (A body in a single view's free
    space is warned of, not retried: as a retry test it turned down runner-ups that fixed the
    fit, and cut continuations short.)"""
    return bool(d["scan_unexplained"] or d.get("model_in_void"))
