"""Case functions for sweeps (:mod:`scape_sim.sweep`): each computes one case's figures
from its parameters alone, so it gives the same result serially or on any dask worker."""

from __future__ import annotations


def tissue_case(case: dict) -> dict:
    """How far the soft-tissue model moves the surface for one pose.

    case: {"pose": library pose name, "tissue": amplitude}. Returns the pose, the amplitude,
    the largest and mean vertex offset against plain DQS (mm) and the mesh volume (litres).
    """
    import numpy as np
    import trimesh

    from scape_sim.poses import named_pose
    from scape_sim.subjects import POSE_SUBJECT, Phenotype, body_model

    model = body_model()
    rest = model.rest_shape(Phenotype(**POSE_SUBJECT))
    pose = named_pose(case["pose"])
    plain = model.pose(rest, pose, 0.0).vertices
    posed = model.pose(rest, pose, float(case["tissue"])).vertices
    d = np.linalg.norm(posed - plain, axis=1)
    vol = trimesh.Trimesh(posed, model.faces, process=False).volume
    return {"pose": case["pose"], "tissue": float(case["tissue"]), "max_offset_mm": float(d.max() * 1000),
            "mean_offset_mm": float(d.mean() * 1000), "volume_l": float(vol * 1000)}
