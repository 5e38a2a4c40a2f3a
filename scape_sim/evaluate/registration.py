"""Evaluation of registration and Correlated Correspondence against ground truth (simulation only).

Frames: a scan made by ``scape scan`` (placement on) lives in the scanner frame; map the GT
vertices into it first with ``scape_sim.markers.apply_transform(V, scan.transform)``.

Dense GT correspondence for a template that is not the GT mesh: each template vertex is mapped
to its closest point on the GT surface in the template pose (face + barycentric coordinates) and
carried to every instance (same GT topology), giving where that template vertex *should* land.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from scape_core.geometry.proximity import closest_surface_points
from scape_core.geometry.mesh import vertex_normals


def dense_correspondence(template_V: np.ndarray, gt_template_V: np.ndarray, gt_F: np.ndarray):
    """(face (n,), bary (n, 3), dist (n,)): each template vertex's closest point on the GT template-pose mesh."""
    return closest_surface_points(gt_template_V, gt_F, template_V)


def carry(face: np.ndarray, bary: np.ndarray, gt_V: np.ndarray, gt_F: np.ndarray) -> np.ndarray:
    """(n, 3) GT positions of the template vertices on an instance with GT vertices gt_V."""
    return np.einsum("ka,kad->kd", bary, gt_V[gt_F[face]])


def template_face_parts(face: np.ndarray, gt_face_parts: np.ndarray, template_F: np.ndarray) -> np.ndarray:
    """(m,) GT part of each template face (evaluation only): each template vertex takes the part of
    the GT face its dense correspondence lands on (``face`` (n,)); a face takes the part two or
    three of its vertices share, else its first vertex's."""
    vp = np.asarray(gt_face_parts)[np.asarray(face)]
    fp = vp[np.asarray(template_F)]
    return np.where(fp[:, 1] == fp[:, 2], fp[:, 1], fp[:, 0])


def per_vertex_error(reg_V: np.ndarray, face, bary, gt_V, gt_F) -> np.ndarray:
    """(n,) correspondence error (m) of a registered mesh; for heat maps (render.error_colors)."""
    return np.linalg.norm(reg_V - carry(face, bary, gt_V, gt_F), axis=1)


def _stats(x: np.ndarray, prefix: str) -> dict:
    x = np.asarray(x, float)
    if len(x) == 0:
        return {f"{prefix}_mean_mm": float("nan")}
    return {f"{prefix}_mean_mm": float(x.mean() * 1e3), f"{prefix}_median_mm": float(np.median(x) * 1e3),
            f"{prefix}_p95_mm": float(np.percentile(x, 95) * 1e3)}


def evaluate_registration(reg_V: np.ndarray, reg_F: np.ndarray, face, bary, gt_V: np.ndarray, gt_F: np.ndarray,
                          scan_points: np.ndarray | None = None, scan_normals: np.ndarray | None = None,
                          face_parts: np.ndarray | None = None, part_names=None,
                          n_scan_samples: int = 20000, seed: int = 0) -> dict:
    """Metrics of one registered scan, ready for metrics.json.

    correspondence error (mean / median / p95, per GT part), fraction within 5 and 10 mm;
    mesh_to_gt: registered vertices to the GT instance surface; scan_to_mesh: scan points
    (a seeded subsample) to the registered surface (exact point-to-triangle); mesh_to_scan:
    |point-to-plane distance| of each registered vertex to its nearest scan point, over the
    vertices with a scan point within 1 cm (the others lie over holes; their share is reported).
    """
    target = carry(face, bary, gt_V, gt_F)
    err = np.linalg.norm(np.asarray(reg_V, float) - target, axis=1)
    out = {"n_vertices": int(len(reg_V)), **_stats(err, "corr"),
           "corr_within_5mm": float((err <= 0.005).mean()), "corr_within_10mm": float((err <= 0.010).mean())}
    if face_parts is not None:
        vp = np.asarray(face_parts)[face]
        names = part_names or [str(i) for i in range(int(vp.max()) + 1)]
        out["corr_mean_mm_per_part"] = {str(names[p]): float(err[vp == p].mean() * 1e3)
                                         for p in range(len(names)) if (vp == p).any()}
        out.update(part_placement_error(reg_V, target, vp, names))
    gt_mesh = trimesh.Trimesh(gt_V, gt_F, process=False)
    _, d_gt, _ = trimesh.proximity.closest_point(gt_mesh, reg_V)
    out.update(_stats(d_gt, "mesh_to_gt"))
    if scan_points is not None:
        P = np.asarray(scan_points, float)
        rng = np.random.default_rng(seed)
        sub = rng.choice(len(P), size=min(n_scan_samples, len(P)), replace=False)
        reg_mesh = trimesh.Trimesh(reg_V, reg_F, process=False)
        _, d_s, _ = trimesh.proximity.closest_point(reg_mesh, P[sub])
        out.update(_stats(d_s, "scan_to_mesh"))
        d, i = cKDTree(P).query(reg_V, workers=-1)
        Nq = scan_normals[i] if scan_normals is not None else vertex_normals(reg_V, reg_F)
        dn = np.abs(np.einsum("ij,ij->i", reg_V - P[i], Nq))
        near = d <= 0.01
        out.update(_stats(dn[near], "mesh_to_scan"))
        out["mesh_to_scan_supported_fraction"] = float(near.mean())
    return out


def part_placement_error(reg_V: np.ndarray, target: np.ndarray, vertex_parts: np.ndarray, part_names,
                         min_vertices: int = 10) -> dict:
    """How much of the correspondence error is whole GT parts placed rigidly wrong (diagnosis only).

    reg_V (n, 3) registered vertices, target (n, 3) where they should be (m), vertex_parts (n,)
    GT part per vertex. For each part with >= ``min_vertices`` vertices the rigid motion (Kabsch)
    of its registered vertices onto their targets is found; the component of its rotation vector
    along the part's long axis (first principal axis of the targets) is the part's *twist* error. Returns
    corr_mean_mm_part_rigid: the mean error once every part is moved by its rigid motion (what is
    left is non-rigid); corr_mean_mm_part_untwisted: once only the twist is undone (about the
    part's registered centroid); part_twist_deg: name -> |twist| in degrees."""
    from scipy.spatial.transform import Rotation

    from scape_core.geometry.rigid import similarity_transform

    X = np.asarray(reg_V, float)
    G = np.asarray(target, float)
    rigid, untw = X.copy(), X.copy()
    twist: dict[str, float] = {}
    for p in np.unique(vertex_parts):
        m = vertex_parts == p
        if m.sum() < min_vertices:
            continue
        _, R, t = similarity_transform(X[m], G[m], None, False)
        rigid[m] = X[m] @ R.T + t
        axis = np.linalg.svd(G[m] - G[m].mean(0), full_matrices=False)[2][0]
        ang = float(Rotation.from_matrix(R).as_rotvec() @ axis)
        Rt = Rotation.from_rotvec(ang * axis).as_matrix()
        c = X[m].mean(0)
        untw[m] = (X[m] - c) @ Rt.T + c
        twist[str(part_names[p])] = abs(float(np.degrees(ang)))
    return {"corr_mean_mm_part_rigid": float(np.linalg.norm(rigid - G, axis=1).mean() * 1e3),
            "corr_mean_mm_part_untwisted": float(np.linalg.norm(untw - G, axis=1).mean() * 1e3),
            "part_twist_deg": twist}


def evaluate_cc(cc_result, face, bary, gt_V, gt_F, template_V=None, outlier_mm: float = 30.0) -> dict:
    """CC marker accuracy: error of each accepted marker's scan position against where its
    template vertex truly lands. Median / p95 (mm) and the outlier rate (> outlier_mm)."""
    truth = carry(face[cc_result.node_vertices], bary[cc_result.node_vertices], gt_V, gt_F)
    e = np.linalg.norm(cc_result.labels_xyz - truth, axis=1)
    a = cc_result.accepted
    ea = e[a]
    return {"cc_nodes": int(len(e)), "cc_markers": int(a.sum()),
            "cc_median_mm": float(np.median(ea) * 1e3) if len(ea) else float("nan"),
            "cc_p95_mm": float(np.percentile(ea, 95) * 1e3) if len(ea) else float("nan"),
            "cc_outlier_rate": float((ea > outlier_mm / 1e3).mean()) if len(ea) else float("nan"),
            "cc_all_nodes_median_mm": float(np.median(e) * 1e3)}


def evaluate_template(template_V: np.ndarray, template_F: np.ndarray, gt_V: np.ndarray, gt_F: np.ndarray,
                      n_samples: int = 50000, seed: int = 0) -> dict:
    """Two-sided surface error of a template against the GT template-pose mesh (mm)."""
    gt_mesh = trimesh.Trimesh(gt_V, gt_F, process=False)
    t_mesh = trimesh.Trimesh(template_V, template_F, process=False)
    _, d1, _ = trimesh.proximity.closest_point(gt_mesh, template_V)
    pts, _ = trimesh.sample.sample_surface(gt_mesh, n_samples, seed=seed)
    _, d2, _ = trimesh.proximity.closest_point(t_mesh, pts)
    return {**_stats(d1, "template_to_gt"), **_stats(d2, "gt_to_template"),
            "template_vertices": int(len(template_V)), "template_faces": int(len(template_F))}
