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


def held_out_pose(name: str, seed: int):
    """A library pose by name, or ``heldout_K``: the K-th pose sampled from a random stream of
    its own (library mixes plus jitter, within limits), so it is in no data set of the run."""
    import numpy as np

    from scape_sim.poses import named_pose, sample_poses

    if name.startswith("heldout_") and name[8:].isdigit():
        k = int(name[8:])
        from scape_sim.poses import POSE_LIBRARY

        poses = sample_poses(len(POSE_LIBRARY) + k + 1, np.random.default_rng([seed, 7, 31337]))
        return poses[len(POSE_LIBRARY) + k][1]
    return named_pose(name)


def held_out_person(seed: int, subject: int, pose_name: str, tissue: float = 1.0):
    """A person who is in neither training set (own random stream) in a held-out pose
    (:func:`held_out_pose`): (vertices (n, 3), faces (m, 3), part rotations (16, 3, 3))."""
    import numpy as np

    from scape_sim.subjects import body_model, sample_body_phenotypes

    model = body_model()
    ph = sample_body_phenotypes(subject + 1, np.random.default_rng([seed, 104729]), model.local_change_labels)[subject]
    rest = model.rest_shape(ph)
    inst = model.pose(rest, held_out_pose(pose_name, seed), tissue)
    return inst.vertices, model.faces, inst.part_rotations


def scan_case(case: dict) -> dict:
    """Scan a held-out person under one occlusion/noise level and report what was seen.

    case keys: level (name), rig (name or .toml path), heads (list or None), fov (0..1],
    occluders (list of dicts for :class:`scape_sim.scanner.rig.Occluder`), noise_sigma (m or
    None for the rig's), subject (int), pose (library name), seed (int), tissue (float),
    and optionally model (path of a SCAPE model with a shape space) and out (folder for
    the scan): with a model, the scan is completed and the completion error measured
    (scape_sim.evaluate.completion).
    Returns the case's identity plus coverage (GT surface share sampled), missing
    (1 - coverage), points, and completion figures when a model was given.
    """
    import dataclasses

    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.scanner.rig import Occluder

    V, F, _ = held_out_person(int(case["seed"]), int(case["subject"]), case["pose"], float(case.get("tissue", 1.0)))
    rig = load_rig(case["rig"])
    if case.get("heads"):
        rig = rig.with_heads(list(case["heads"]))
    if float(case.get("fov", 1.0)) != 1.0:
        rig = rig.with_fov(float(case["fov"]))
    if case.get("occluders"):
        rig = rig.with_occluders([Occluder(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in o.items()})
                                  for o in case["occluders"]])
    if case.get("noise_sigma") is not None:
        rig = dataclasses.replace(rig, noise=dataclasses.replace(rig.noise, range_sigma=float(case["noise_sigma"])))
    scan, truth = scan_mesh(V, F, rig, seed=int(case["seed"]) + 17 * int(case["subject"]))
    out = {"level": case["level"], "subject": int(case["subject"]), "pose": case["pose"],
           "coverage": float(truth.coverage), "missing": float(1.0 - truth.coverage), "points": int(scan.n_points)}
    if case.get("model"):
        from scape_sim.evaluate.completion import complete_and_evaluate  # issue 6

        out.update(complete_and_evaluate(case["model"], scan, truth, V, F,
                                         seed=int(case["seed"]) + 101 * int(case["subject"])))
    return out
