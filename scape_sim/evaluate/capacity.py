"""The model's own error floor against ground truth: how well can a SCAPE model represent a person?

Completion (markers, scans) can only pin what its data sees: a scan fixes the surface along its
normals, markers fix a few points, and everything else -- where each vertex sits *along* the
surface, and the unseen parts -- comes from the model. So the error a completion reaches is
bounded below by how well the model's pose and shape spaces represent the person at all. Only a
simulation can measure that bound, because it needs the GT mesh in the template's topology:

- **oracle fit**: the model completed from every second GT vertex as a noise-free marker (dense
  known correspondence, stiff markers), then *synthesized* from the part rotations and shape
  coefficients found (``ScapeModel.synthesize``: no data left in the mesh). Its per-vertex error
  is what the model's pose deformations and shape space cannot represent;
- **per-part rigid residual**: the same error after each part of the synthesis is rigidly
  aligned to the GT part (Procrustes): what is left is the parts' own shape; the rest is parts
  misplaced (edge errors accumulating along the kinematic chains: limb lengths, proportions);
- **perfect-scan fit**: the completion from the oracle state against a perfect all-around
  "scan" (every GT vertex with its GT normal, no noise, no occlusion, no correspondence given):
  the error the scan term reaches when the data is as good as it gets. It is below the oracle
  synthesis (the scan fixes the surface) but not zero: along the surface the vertices follow the
  model.

Case kinds separate the factors: the pose subject in held-out poses (pose model only), held-out
people in the template stance (shape space only), held-out people in held-out poses (both: what
completion faces). Lengths in metres, figures in mm.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scape_sim.parts import vertex_parts

CASE_KINDS = ("pose", "shape", "both")


def make_capacity_cases(n: int, seed: int = 1234, tissue: float = 1.0) -> list[dict]:
    """``3 n`` cases (kind, index, vertices (n_v, 3) m): for each of ``n`` held-out people
    (:func:`~scape_sim.evaluate.completion.heldout_draws`: the completion benchmark's phenotypes
    and poses for the same seed) the pose subject in that held-out pose (``pose``), the person
    in the template stance (``shape``) and the person in the pose (``both``: the completion
    benchmark's case)."""
    from scape_sim import poses as Pz
    from scape_sim.evaluate.completion import heldout_draws
    from scape_sim.subjects import POSE_SUBJECT, Phenotype, body_model

    if n < 1:
        raise ValueError(f"number of capacity cases must be >= 1, got {n}")
    bm = body_model()
    phs, ps = heldout_draws(n, seed)
    stance = Pz.named_pose("scan_stance")
    subject = bm.rest_shape(Phenotype(**POSE_SUBJECT))
    cases = []
    for i, (ph, (pname, pose)) in enumerate(zip(phs, ps)):
        rest = bm.rest_shape(ph)
        cases.append({"kind": "pose", "index": i, "pose_name": pname, "vertices": bm.pose(subject, pose, tissue).vertices})
        cases.append({"kind": "shape", "index": i, "pose_name": "scan_stance", "vertices": bm.pose(rest, stance, tissue).vertices})
        cases.append({"kind": "both", "index": i, "pose_name": pname, "vertices": bm.pose(rest, pose, tissue).vertices})
    return cases


def oracle_fit(model: Any, V_gt: np.ndarray, every: int = 2, marker_weight: float = 30.0) -> Any:
    """The model's pose and shape for the GT mesh ``V_gt`` (n, 3) m: completion from every
    ``every``-th GT vertex as a noise-free marker. Returns the :class:`Completion`."""
    from scape_core.completion.settings import CompletionSettings
    from scape_core.completion.complete import complete

    ids = np.arange(0, len(V_gt), every)
    return complete(model, {str(i): V_gt[i] for i in ids}, marker_map={str(i): int(i) for i in ids},
                    settings=CompletionSettings.from_dict({"weights": {"marker": marker_weight}}))


def capacity_case(model: Any, V_gt: np.ndarray, F: np.ndarray, gt_face_parts: np.ndarray,
                  part_names: list[str] | None = None, perfect_scan: bool = True) -> dict:
    """Figures (mm) of one GT mesh: ``synthesis`` (oracle fit synthesized: mean, p95, per part),
    ``part_rigid_residual_mean_mm`` (after per-part rigid alignment), ``perfect_scan_mean_mm``
    (completion from the oracle state to every GT vertex as scan points; None when skipped)."""
    from scape_core.completion.complete import complete
    from scape_core.geometry.rigid import procrustes

    V_gt = np.asarray(V_gt, np.float64)
    vp = vertex_parts(F, gt_face_parts, len(V_gt))
    c = oracle_fit(model, V_gt)
    Ys = model.synthesize(c.part_rotations, c.shape, translation=c.vertices.mean(0))
    e = np.linalg.norm(Ys - V_gt, axis=1) * 1e3
    resid = np.zeros(len(V_gt))
    for l in np.unique(vp):
        m = vp == l
        R, t = procrustes(Ys[m], V_gt[m])
        resid[m] = np.linalg.norm(Ys[m] @ R.T + t - V_gt[m], axis=1) * 1e3
    names = part_names or [str(l) for l in range(int(vp.max()) + 1)]
    out = {"synthesis": {"mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)),
                         "per_part_mean_mm": {names[l]: float(e[vp == l].mean()) for l in np.unique(vp)}},
           "part_rigid_residual_mean_mm": float(resid.mean()), "perfect_scan_mean_mm": None}
    if perfect_scan:
        import trimesh

        normals = np.asarray(trimesh.Trimesh(V_gt, F, process=False).vertex_normals, np.float64)
        r = complete(model, None, V_gt, normals, init=c.state)
        out["perfect_scan_mean_mm"] = float(np.linalg.norm(r.vertices - V_gt, axis=1).mean() * 1e3)
    return out
