"""Evaluation of SCAPE shape completion against ground truth and the baselines a user would pick.

Only the simulation knows the GT mesh of the person (same topology as the template, so the
completed mesh's per-vertex error is ``||y_i - v_i||``) and which GT surface the scan saw
(:class:`~scape_sim.scanner.truth.ScanTruth` ``gt_points``): a GT vertex is *seen* when a
noise-free scan sample lies within ``seen_radius`` of it. Baselines:

- ``poisson``: screened Poisson reconstruction of the scan (open3d, depth 9); it has no
  correspondence, so its errors are surface distances: GT vertices -> reconstruction
  (``err`` per GT vertex, split seen / unseen like the others) and reconstruction -> GT;
- ``nricp``: the template registered to the scan with ``trimesh.registration.nricp_amberg``
  (default steps; correspondence kept, per-vertex error), started as a user would start it:
  rigidly aligned on the same markers SCAPE gets (Procrustes), which it also gets as landmarks;
  without markers, aligned by the centroids and a trimmed rigid ICP (no model, no pose search);
- ``scape_mean_shape``: SCAPE completion with the shape fixed to the PCA mean;
- ``template_deform`` (markers only): the template deformed to the markers by the same edge
  solver with the template's own edges (no pose or shape model: what mesh-deformation tools do).

Every method also gets ``metrics["surface"]``: the distance of each GT vertex to its mesh's
*surface* (mean, p95, seen / unseen), the figure Poisson is measured by, so all methods compare
on one footing. For a mesh in correspondence it is at most the per-vertex error; the difference is
tangential: vertices that slid along the surface.

Ablation ``oracle_start`` (``run_case``): the SCAPE fit started from the truth -- the model fitted
to every 4th GT vertex as exact markers -- with the same inputs, finished the way a found fit
is: with the Gauss-Newton stage (``continuation.gauss_newton_iterations`` > 0) that stage and the
continuation's ``continuation.rounds`` alternation rounds (the alternation's rounds after it make a
fit worse, docs/completion.md), else as many rounds as the first fit and its continuation
together; its correspondences gated at ``min_distance`` from the first round (where a converged fit's gate ends; a 10 cm gate would first pull the vertices over the
scan's holes onto far points); method ``scape_from_truth``.
What it gives is the fit's own floor with a perfect initialisation: the error a perfect pose search
would leave. It reads the GT mesh, so it is an evaluation of the method, never a result of it.
Both fits also get ``"objective"`` (:func:`scape_core.completion.completion_objective`: the
completion objective with every scan point counted, truncated at 2 cm): where the fit from the
truth scores lower, the search missed a better optimum of the objective; where it does not, the
objective itself prefers the found fit.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from scape_sim.parts import vertex_parts

log = logging.getLogger(__name__)


def seen_mask(V_gt: np.ndarray, gt_points: np.ndarray, seen_radius: float = 0.015) -> np.ndarray:
    """(n,) bool: GT vertices within ``seen_radius`` m of a noise-free scan sample."""
    from scipy.spatial import cKDTree

    if len(gt_points) == 0:
        return np.zeros(len(V_gt), bool)
    d, _ = cKDTree(gt_points).query(V_gt, k=1, distance_upper_bound=seen_radius)
    return np.isfinite(d)


def error_metrics(err: np.ndarray, seen: np.ndarray | None = None, vparts: np.ndarray | None = None,
                  part_names: list[str] | None = None) -> dict:
    """Metrics (mm) of per-vertex errors ``err`` (n,) m: mean, p95, max; on seen / unseen vertices;
    per GT part (mean)."""
    e = np.asarray(err, float) * 1e3

    def st(x):
        return {"mean_mm": float(x.mean()) if len(x) else float("nan"),
                "p95_mm": float(np.percentile(x, 95)) if len(x) else float("nan")}

    out = {**st(e), "max_mm": float(e.max())}
    if seen is not None:
        out["seen"] = st(e[seen])
        out["unseen"] = st(e[~seen])
        out["seen_fraction"] = float(seen.mean())
    if vparts is not None:
        names = part_names or [str(i) for i in range(int(vparts.max()) + 1)]
        out["per_part_mean_mm"] = {names[l]: float(e[vparts == l].mean()) for l in range(len(names)) if (vparts == l).any()}
    return out


def surface_distances(V_from: np.ndarray, V_to: np.ndarray, F_to: np.ndarray) -> np.ndarray:
    """(k,) distances (m) from points V_from to the triangle surface (V_to, F_to) (open3d)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(V_to, np.float32)), o3d.core.Tensor(np.asarray(F_to, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(V_from, np.float32))).numpy().astype(np.float64)


def poisson_baseline(points: np.ndarray, normals: np.ndarray, depth: int = 9,
                     density_quantile: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson reconstruction (open3d) of an oriented point cloud; the lowest-density
    ``density_quantile`` of vertices is trimmed. Returns (V, F)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.normals = o3d.utility.Vector3dVector(normals)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth)
    dens = np.asarray(dens)
    if density_quantile > 0:
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def nricp_baseline(X: np.ndarray, F: np.ndarray, points: np.ndarray, init_vertices: np.ndarray | None = None,
                   steps: Any = None, landmark_ids: np.ndarray | None = None,
                   landmark_targets: np.ndarray | None = None) -> np.ndarray:
    """The template (or ``init_vertices``, a rigid alignment) registered non-rigidly to the scan
    points with trimesh's nricp_amberg, with the markers as landmarks when given (vertex ids (k,)
    and their targets (k, 3) m). Returns (n, 3) vertices in correspondence."""
    import trimesh

    src = trimesh.Trimesh(init_vertices if init_vertices is not None else X, F, process=False)
    kw = {}
    if landmark_ids is not None and len(landmark_ids):
        kw = {"source_landmarks": np.asarray(landmark_ids), "target_positions": np.asarray(landmark_targets)}
    out = trimesh.registration.nricp_amberg(src, np.asarray(points), steps=steps, use_faces=False,
                                            use_vertex_normals=True, **kw)
    return np.asarray(out, np.float64)


def rigid_template(model: Any, points: np.ndarray, marker_ids: np.ndarray | None = None,
                   marker_targets: np.ndarray | None = None) -> np.ndarray:
    """The template rigidly aligned to a scan as a user of a registration tool would align it:
    Procrustes on the markers when there are at least three, else the centroids matched and a
    trimmed rigid ICP (rotation about the vertical only). (n, 3) m."""
    from scipy.spatial import cKDTree

    from scape_core.geometry.rigid import procrustes, rigid_icp

    X = model.template_vertices
    if marker_ids is not None and len(marker_ids) >= 3:
        R, t = procrustes(X[marker_ids], marker_targets)
        return X @ R.T + t
    X0 = X - X.mean(axis=0) + np.asarray(points).mean(axis=0)
    R, t, _ = rigid_icp(X0[:: max(1, len(X0) // 2000)], cKDTree(points), np.asarray(points), iters=20)
    return X0 @ R.T + t


def template_deform_markers(model: Any, ids: np.ndarray, Z: np.ndarray, weight: float = 3.0) -> np.ndarray:
    """Baseline for markers: template rigidly aligned (Procrustes on the markers), then deformed to
    them with the template's own edges (ARAP-free edge solve; no pose or shape model)."""
    from scape_core.geometry.rigid import procrustes

    X = model.template_vertices
    R, t = procrustes(X[ids], Z)
    solver = model.solver.with_points(ids, weight)
    return solver.solve(np.einsum("ab,kjb->kja", R, solver.edges_hat), points=Z)


def render_error_png(V: np.ndarray, F: np.ndarray | None, err: np.ndarray, path, vmax: float = 0.03,
                     view: str = "front") -> None:
    """Error heat map (per-vertex err m, clipped at vmax) rendered to PNG (mesh or point cloud)."""
    from scape_sim.render import error_colors, render_mesh

    render_mesh(V, F, error_colors(err, vmax), path, view=view, size=(240, 360), spp=8)


def evaluate_completion(V_gt: np.ndarray, F: np.ndarray, gt_face_parts: np.ndarray, vertices: np.ndarray,
                        seen: np.ndarray | None = None, part_names: list[str] | None = None) -> tuple[dict, np.ndarray]:
    """Metrics dict and per-vertex errors (n,) m of a completed mesh in the GT topology."""
    err = np.linalg.norm(np.asarray(vertices) - V_gt, axis=1)
    vp = vertex_parts(F, gt_face_parts, len(V_gt))
    return error_metrics(err, seen, vp, part_names), err


def evaluate_surface(V_gt: np.ndarray, F: np.ndarray, gt_face_parts: np.ndarray, rV: np.ndarray, rF: np.ndarray,
                     seen: np.ndarray | None = None, part_names: list[str] | None = None) -> tuple[dict, np.ndarray]:
    """Metrics of a reconstruction without correspondence: GT vertices -> surface (per GT vertex,
    the main figures) plus reconstruction -> GT (``to_gt``)."""
    err = surface_distances(V_gt, rV, rF)
    back = surface_distances(rV, V_gt, F)
    vp = vertex_parts(F, gt_face_parts, len(V_gt))
    met = error_metrics(err, seen, vp, part_names)
    met["reconstruction_to_gt"] = {"mean_mm": float(back.mean() * 1e3), "p95_mm": float(np.percentile(back, 95) * 1e3)}
    return met, err


def surface_metrics(V_gt: np.ndarray, F: np.ndarray, vertices: np.ndarray, seen: np.ndarray | None = None) -> dict:
    """Distances (mm) of the GT vertices (n, 3) m to the surface of ``vertices`` (n, 3) m with the
    GT faces ``F``: mean, p95 (and on seen / unseen GT vertices)."""
    d = surface_distances(V_gt, vertices, F)
    met = error_metrics(d, seen)
    return {k: met[k] for k in ("mean_mm", "p95_mm", "seen", "unseen") if k in met}


def oracle_state(model: Any, V_gt: np.ndarray, every: int = 4) -> Any:
    """The model fitted to the GT mesh (n, 3) m in the model's topology: a markers-only completion
    from every ``every``-th GT vertex as an exact marker. Its ``state`` (pose, shape) is the
    ablation's perfect start (reads truth: evaluation only)."""
    from scape_core.completion.complete import complete

    V_gt = np.asarray(V_gt, np.float64)
    if V_gt.shape != (model.n_vertices, 3):
        raise ValueError(f"GT mesh has {V_gt.shape[0]} vertices, the model {model.n_vertices}: not its topology")
    idx = np.arange(0, len(V_gt), every)
    fit = complete(model, {f"v{i}": V_gt[i] for i in idx}, marker_map={f"v{i}": int(i) for i in idx})
    return fit.state


def run_case(model: Any, V_gt: np.ndarray, F: np.ndarray, gt_face_parts: np.ndarray, *,
             markers: dict | None = None, marker_map: dict | None = None, scan: Any = None, truth: Any = None,
             part_names: list[str] | None = None, baselines: bool = True, settings: Any = None,
             render_dir=None, tag: str = "case", oracle_start: bool = False, scan_normals: bool = True,
             nricp: Any = None) -> dict:
    """SCAPE completion and the baselines on one case, side by side. Returns
    ``{method: {"metrics": ..., "seconds": ..., "errors": (n,) m}}`` plus ``"_completion"``;
    every method's metrics carry ``"surface"`` (GT vertices -> its surface); ``oracle_start`` adds
    the ablation ``scape_from_truth`` (module docstring). ``scan_normals=False`` drops the scanner's
    normals, as in a bare point cloud: SCAPE estimates its own; the ablation and the baselines share
    one estimate by the same function. ``nricp``: the nricp baseline already started
    (:func:`nricp_beside`, for these markers and scan), else it runs here."""
    from pathlib import Path

    from scape_core.completion.settings import CompletionSettings
    from scape_core.completion.complete import complete
    from scape_core.completion.objective import completion_objective

    settings = settings or CompletionSettings()
    P = N = None
    seen = None
    if scan is not None:
        P, N = scan.points, scan.normals
        if not scan_normals:
            N = None
        seen = seen_mask(V_gt, truth.gt_points[truth.face_id >= 0]) if truth is not None else None
    out: dict[str, Any] = {}
    t = time.perf_counter()
    sensor = scan.camera_position() if scan is not None else None
    views = scan.head_views() if scan is not None else None
    comp = complete(model, markers, P, N, marker_map=marker_map, settings=settings, sensor_position=sensor,
                    views=views)
    dt = time.perf_counter() - t
    met, err = evaluate_completion(V_gt, F, gt_face_parts, comp.vertices, seen, part_names)
    out["scape"] = {"metrics": met, "seconds": dt, "errors": err, "vertices": comp.vertices}
    out["_completion"] = comp
    if P is not None and N is None and (oracle_start or baselines):
        from scape_core.geometry.normals import estimate_oriented_normals

        N = estimate_oriented_normals(P)   # SCAPE estimated its own above; the rest share one estimate
    if oracle_start:
        t = time.perf_counter()
        state = oracle_state(model, V_gt)
        if P is not None and settings.continuation.gauss_newton_iterations > 0:
            rounds = max(settings.continuation.rounds, 1)     # a given start runs the Gauss-Newton stage first
        else:
            rounds = settings.alternation.correspondence_rounds + (settings.continuation.rounds if P is not None else 0)
        c1 = complete(model, markers, P, N, marker_map=marker_map, init=state, sensor_position=sensor,   # gated as a converged fit
                      settings=settings.merged({"alternation": {"correspondence_rounds": rounds}, "correspondences": {"max_distance": settings.correspondences.min_distance}}))
        met, err = evaluate_completion(V_gt, F, gt_face_parts, c1.vertices, seen, part_names)
        out["scape_from_truth"] = {"metrics": met, "seconds": time.perf_counter() - t, "errors": err,
                                   "vertices": c1.vertices}
        # both fits on one footing (every scan point counts): does the objective prefer the truth's?
        for key, c in (("scape", comp), ("scape_from_truth", c1)):
            out[key]["objective"] = completion_objective(model, c, P, N, markers, marker_map, settings)
    if baselines:
        if model.has_shape_model:
            t = time.perf_counter()
            c0 = complete(model, markers, P, N, marker_map=marker_map, settings=settings,
                          fixed_shape=np.zeros(len(model.shape_basis)), sensor_position=sensor, views=views)
            met, err = evaluate_completion(V_gt, F, gt_face_parts, c0.vertices, seen, part_names)
            out["scape_mean_shape"] = {"metrics": met, "seconds": time.perf_counter() - t, "errors": err,
                                       "vertices": c0.vertices}
        if scan is None and markers:
            names = list(markers)
            ids = np.array([marker_map[k] for k in names])
            Z = np.array([markers[k] for k in names])
            t = time.perf_counter()
            Vb = template_deform_markers(model, ids, Z)
            met, err = evaluate_completion(V_gt, F, gt_face_parts, Vb, seen, part_names)
            out["template_deform"] = {"metrics": met, "seconds": time.perf_counter() - t, "errors": err, "vertices": Vb}
        if scan is not None:
            t = time.perf_counter()
            rV, rF = poisson_baseline(P, N)
            met, err = evaluate_surface(V_gt, F, gt_face_parts, rV, rF, seen, part_names)
            out["poisson"] = {"metrics": met, "seconds": time.perf_counter() - t, "errors": err,
                              "mesh": (rV, rF)}
            try:
                Vn, secs = nricp.result() if nricp is not None else _nricp_vertices(model, P, markers, marker_map)
                met, err = evaluate_completion(V_gt, F, gt_face_parts, Vn, seen, part_names)
                out["nricp"] = {"metrics": met, "seconds": secs, "errors": err, "vertices": Vn}
            except Exception as exc:  # pragma: no cover - a baseline failing is a result, not a crash
                log.warning("nricp baseline failed: %s", exc)
                out["nricp"] = {"metrics": {"mean_mm": float("nan"), "error": str(exc)}, "seconds": float("nan")}
    for k, v in out.items():
        if k.startswith("_") or "errors" not in v:
            continue
        if "vertices" in v:
            v["metrics"]["surface"] = surface_metrics(V_gt, F, v["vertices"], seen)
        else:   # a reconstruction without correspondence: its main figures are surface distances already
            v["metrics"]["surface"] = {key: v["metrics"][key] for key in ("mean_mm", "p95_mm", "seen", "unseen")
                                       if key in v["metrics"]}
    if render_dir is not None:
        rd = Path(render_dir)
        for k, v in out.items():
            if k.startswith("_") or "errors" not in v:
                continue
            try:
                if "vertices" in v:
                    render_error_png(v["vertices"], F, v["errors"], rd / f"{tag}_{k}.png")
                else:
                    render_error_png(V_gt, F, v["errors"], rd / f"{tag}_{k}.png")
            except Exception as exc:  # pragma: no cover
                log.warning("render of %s failed: %s", k, exc)
        if scan is not None:
            try:
                render_error_png(P, None, np.zeros(len(P)), rd / f"{tag}_scan.png")
            except Exception as exc:  # pragma: no cover
                log.warning("render of the scan failed: %s", exc)
    return out


def _nricp_vertices(model: Any, P: np.ndarray, markers: dict | None, marker_map: dict | None) -> tuple[np.ndarray, float]:
    """The nricp_amberg baseline of :func:`run_case`: the template rigidly placed on the scan
    points P (p, 3) m, the markers as landmarks, then nricp -> (vertices (n, 3) m, seconds)."""
    t = time.perf_counter()
    ids = Zm = None
    if markers and marker_map:
        names = [k for k in markers if k in marker_map and np.isfinite(markers[k]).all()]
        ids = np.array([marker_map[k] for k in names], dtype=np.int64)
        Zm = np.array([markers[k] for k in names], dtype=np.float64)
    Vn = nricp_baseline(model.template_vertices, model.faces, P, rigid_template(model, P, ids, Zm),
                        landmark_ids=ids, landmark_targets=Zm)
    return Vn, time.perf_counter() - t


def nricp_beside(model: Any, scan: Any, markers: dict | None, marker_map: dict | None) -> Any:
    """The nricp baseline of one case started in a forked process beside the caller (where a
    second CPU is free; :class:`scape_core.parallel.Beside`), to pass to :func:`run_case` as its
    ``nricp``; it runs on a shared machine then, and its seconds say so."""
    from scape_core.parallel import Beside

    return Beside(_nricp_vertices, model, scan.points, markers, marker_map)


def heldout_draws(n: int, seed: int = 1234) -> tuple[list, list]:
    """The held-out draws: ``n`` phenotypes (an independent seed, never in the body data set)
    and ``n`` (name, pose) random poses (``seed + 1``, never in the pose data set)."""
    from scape_sim import poses as Pz
    from scape_sim.subjects import body_model, sample_body_phenotypes

    phs = sample_body_phenotypes(n, np.random.default_rng(seed), body_model().local_change_labels)
    ps = Pz.sample_poses(n + 1, np.random.default_rng(seed + 1), library=False)[1:]
    return phs, ps


def make_heldout_cases(n: int, seed: int = 1234, tissue: float = 1.0) -> list[dict]:
    """``n`` people never in the body data set in random poses never in the pose data set
    (:func:`heldout_draws`). Each case: name, pose_name, vertices (n, 3) m."""
    from scape_sim.subjects import body_model

    bm = body_model()
    phs, ps = heldout_draws(n, seed)
    cases = []
    for i, (ph, (pn, pose)) in enumerate(zip(phs, ps)):
        inst = bm.pose(bm.rest_shape(ph), pose, tissue)
        cases.append({"name": f"heldout_{i:02d}", "pose_name": pn, "vertices": inst.vertices})
    return cases


def noisy_markers(V: np.ndarray, names, vertex_ids, sigma: float, rng: np.random.Generator) -> dict:
    """name -> (3,) marker positions: the GT vertices plus Gaussian noise ``sigma`` m per axis."""
    Z = V[np.asarray(vertex_ids)] + rng.normal(scale=sigma, size=(len(vertex_ids), 3))
    return {n: Z[i] for i, n in enumerate(names)}


_MODEL_CACHE: dict[str, Any] = {}
_MODEL_CACHE_SIZE = 2


def complete_and_evaluate(model: Any, scan: Any, truth: Any, V_gt: np.ndarray, F: np.ndarray,
                          marker_sigma: float = 0.01, seed: int = 0, markers: bool = True) -> dict:
    """Sweep case helper: complete one scan (plus noisy markers from the model's marker map)
    with a SCAPE model and return flat error figures (mm, seconds).

    model: a :class:`ScapeModel`, a model file's content (bytes, as a sweep sends it to dask
    workers) or a model file's path. The markers are what a person or a mocap system gives: the
    GT marker vertices plus ``marker_sigma`` m Gaussian noise. ``markers=False``: no markers at
    all, the scan alone (``complete`` without markers: its automatic initialisation finds the
    pose; the model needs no marker map; ``marker_sigma`` and ``seed`` are unused). A model given
    as bytes or a path is loaded once per process (bytes are known by their SHA-256)."""
    import hashlib

    from scape_core.completion.marker_map import marker_map_from_model
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.subjects import PARTS, body_model

    if not isinstance(model, ScapeModel):
        is_bytes = isinstance(model, (bytes, bytearray, memoryview))
        key = "sha256:" + hashlib.sha256(model).hexdigest() if is_bytes else "path:" + str(model)
        if key not in _MODEL_CACHE:
            _MODEL_CACHE[key] = (ScapeModel.load(model, name="the sweep's model (bytes)") if is_bytes
                                 else ScapeModel.load(model))
            while len(_MODEL_CACHE) > _MODEL_CACHE_SIZE:  # a long-lived worker runs many sweeps
                _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
        model = _MODEL_CACHE[key]
    if markers:
        mm = marker_map_from_model(model)
        names = list(mm)
        ids = np.array([mm[n] for n in names])
        Z = noisy_markers(V_gt, names, ids, marker_sigma, np.random.default_rng(seed))
    else:
        mm = Z = None
    res = run_case(model, V_gt, F, body_model().face_parts, markers=Z, marker_map=mm, scan=scan, truth=truth,
                   part_names=list(PARTS), baselines=False)
    comp = res.pop("_completion")
    met = res["scape"]["metrics"]
    return {"mean_error_mm": met["mean_mm"], "p95_error_mm": met["p95_mm"],
            "seen_mean_mm": met.get("seen", {}).get("mean_mm", float("nan")),
            "unseen_mean_mm": met.get("unseen", {}).get("mean_mm", float("nan")),
            "completion_seconds": res["scape"]["seconds"], "low_confidence": bool(comp.low_confidence)}
