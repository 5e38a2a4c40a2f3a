"""Case functions for sweeps (:mod:`scape_sim.sweep`): each computes one case's figures
from its parameters (and the sweep's shared inputs) alone, so it gives the same result
serially or on any dask worker, on any machine.

A case holds no path of the submitting machine: a rig is a name (the rigs that ship with the
package) or a custom rig file's content, and the SCAPE model is the model file's bytes, a
shared input of the sweep (:func:`sweep_cases` builds both from a scenario)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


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
    """A library or hard-library pose by name; ``heldout_K``: the K-th pose sampled from a random
    stream of its own (library mixes plus jitter, within limits), so it is in no data set of the
    run; ``hard_K``: the K-th jittered hard pose (:func:`~scape_sim.poses.sample_hard_poses`)
    from another stream of its own."""
    import numpy as np

    from scape_sim.poses import named_pose, sample_hard_poses, sample_poses

    if name.startswith("heldout_") and name[8:].isdigit():
        k = int(name[8:])
        from scape_sim.poses import POSE_LIBRARY

        poses = sample_poses(len(POSE_LIBRARY) + k + 1, np.random.default_rng([seed, 7, 31337]))
        return poses[len(POSE_LIBRARY) + k][1]
    if name.startswith("hard_") and name[5:].isdigit():
        k = int(name[5:])
        return sample_hard_poses(k + 1, np.random.default_rng([seed, 11, 4242]))[k][1]
    return named_pose(name)


def held_out_person(seed: int, subject: int, pose_name: str, tissue: float = 1.0, heading_deg: float = 0.0):
    """A person who is in neither training set (own random stream) in a held-out pose
    (:func:`held_out_pose`), turned by ``heading_deg`` about the vertical axis (0: facing -y,
    the sensor): (vertices (n, 3), faces (m, 3), part rotations (16, 3, 3))."""
    import numpy as np

    from scape_sim.subjects import body_model, sample_body_phenotypes

    model = body_model()
    ph = sample_body_phenotypes(subject + 1, np.random.default_rng([seed, 104729]), model.local_change_labels)[subject]
    rest = model.rest_shape(ph)
    inst = model.pose(rest, held_out_pose(pose_name, seed), tissue, heading_deg=float(heading_deg))
    return inst.vertices, model.faces, inst.part_rotations


def rig_for_case(value: str, path: str | Path | None = None) -> str | dict:
    """What a case carries for a rig (read on the submitting machine): a rig name as it is, or,
    for a custom rig file at ``path`` (``value`` ends in .toml), ``{"toml": its text, "source":
    its path}``; the worker parses the text (:func:`case_rig`) and never opens the file."""
    if not value.endswith(".toml"):
        return value
    from scape_core.validate import read_text

    p = Path(path if path is not None else value)
    return {"toml": read_text(p, "rig file (TOML)"), "source": str(p)}


def case_rig(value: Any):
    """The :class:`~scape_sim.scanner.rig.Rig` a case names: a rig name, or ``{"toml": TEXT,
    "source": NAME}`` (a custom rig's content, validated as :func:`~scape_sim.scanner.load_rig`
    validates a file; ``source`` only names it in messages). A path is refused: on a cluster it
    would be a path of another machine."""
    from scape_core.errors import InputError
    from scape_sim.scanner import load_rig
    from scape_sim.scanner.rig import rig_from_toml

    if isinstance(value, dict):
        extra = sorted(set(value) - {"toml", "source"})
        if "toml" not in value or extra:
            raise InputError(f"case rig: a custom rig is {{\"toml\": TEXT, \"source\": NAME}}; "
                             f"got the key(s) {', '.join(map(repr, sorted(value)))}")
        return rig_from_toml(value["toml"], source=str(value.get("source") or "<rig>"))
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"case rig: expected a rig name or {{\"toml\": TEXT, \"source\": NAME}}, got {value!r}")
    if value.endswith(".toml") or "/" in value or "\\" in value:
        raise InputError(f"case rig: {value!r} is a file path, which a dask worker on another machine cannot "
                         f"read; send the rig's content instead (scape_sim.cases.rig_for_case)")
    return load_rig(value)


def scan_case(case: dict, model: bytes | None = None) -> dict:
    """Scan a held-out person under one occlusion/noise level and report what was seen.

    case keys: level (name), rig (a rig name, or ``{"toml": TEXT, "source": NAME}`` for a custom
    rig: :func:`case_rig`), heads (list or None), fov (0..1], occluders (list of dicts for
    :class:`scape_sim.scanner.rig.Occluder`), noise_sigma (m or None for the rig's),
    camera_distance / camera_height (m) / camera_aim (fraction of the person's stature): the depth
    camera placed so (:meth:`~scape_sim.scanner.rig.Rig.with_camera_placement`; None: the rig's), subject
    (int), pose (a name :func:`held_out_pose` resolves), seed (int), tissue (float), heading_deg
    (the person's heading relative to the rig, deg; default 0: facing -y), difficulty (the pose's
    label; default from the pose name, :meth:`~scape_sim.scenario.SweepConfig.pose_difficulty`),
    markers (bool, default true: the completion also gets noisy markers; false: the scan alone).
    model: the bytes of a SCAPE model file with a shape space (the sweep's shared input): with
    it, the scan is completed and the completion error measured (scape_sim.evaluate.completion).
    Returns the case's identity (with heading_deg, difficulty and markers) plus coverage (GT surface
    share sampled), missing (1 - coverage), points, and completion figures when a model was given.
    """
    import dataclasses

    from scape_core.errors import InputError
    from scape_sim.scanner import scan_mesh
    from scape_sim.scanner.rig import Occluder
    from scape_sim.scenario import SweepConfig

    if "model" in case:
        raise InputError("case model: a case does not carry the model; pass the model file's bytes as the "
                         "sweep's shared input (run_cases(..., shared={\"model\": data}))")
    if model is not None and not isinstance(model, (bytes, bytearray, memoryview)):
        raise InputError(f"model: expected the bytes of a SCAPE model file, got {type(model).__name__}")
    markers = case.get("markers", True)
    if not isinstance(markers, bool):
        raise InputError(f"case markers: expected true or false, got {markers!r}")
    rig = case_rig(case["rig"])
    heading = float(case.get("heading_deg", 0.0))
    V, F, _ = held_out_person(int(case["seed"]), int(case["subject"]), case["pose"], float(case.get("tissue", 1.0)),
                              heading_deg=heading)
    if case.get("heads"):
        rig = rig.with_heads(list(case["heads"]))
    if float(case.get("fov", 1.0)) != 1.0:
        rig = rig.with_fov(float(case["fov"]))
    if case.get("occluders"):
        rig = rig.with_occluders([Occluder(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in o.items()})
                                  for o in case["occluders"]])
    if case.get("noise_sigma") is not None:
        rig = dataclasses.replace(rig, noise=dataclasses.replace(rig.noise, range_sigma=float(case["noise_sigma"])))
    if case.get("camera_distance") is not None:
        stature = float(V[:, 2].max() - V[:, 2].min())
        rig = rig.with_camera_placement(float(case["camera_distance"]), float(case.get("camera_height", 1.2)),
                                        stature * float(case.get("camera_aim", 0.52)))
    scan, truth = scan_mesh(V, F, rig, seed=int(case["seed"]) + 17 * int(case["subject"]))
    out = {"level": case["level"], "subject": int(case["subject"]), "pose": case["pose"],
           "difficulty": case.get("difficulty") or SweepConfig.pose_difficulty(case["pose"]),
           "heading_deg": heading, "markers": markers,
           "coverage": float(truth.coverage), "missing": float(1.0 - truth.coverage), "points": int(scan.n_points)}
    if model is not None:
        from scape_sim.evaluate.completion import complete_and_evaluate  # issue 6

        out.update(complete_and_evaluate(bytes(model), scan, truth, V, F,
                                         seed=int(case["seed"]) + 101 * int(case["subject"]), markers=markers))
    return out


def sweep_cases(scenario: Any, seed: int, model: str | Path | None = None) -> tuple[list[dict], dict[str, Any]]:
    """The cases of a scenario's ``[sweep]`` for :func:`scan_case` (levels x subjects x poses x
    headings, in that order; the headings of ``SweepConfig.heading_list(seed)``; each case with
    its pose's difficulty label and the sweep's ``markers``;
    ``seed``: the sweep stage's seed) and the sweep's shared inputs, read here, on the
    submitting machine: custom rig files go into
    the cases as their text, the SCAPE model file at ``model`` (None: no completion) into
    ``shared["model"]`` as its bytes. Nothing in either is a path a worker would open."""
    from scape_sim.config import to_dict
    from scape_sim.scenario import resolve_rig

    cfg = scenario.sweep
    rigs = {lv.rig: rig_for_case(lv.rig, resolve_rig(scenario, lv.rig)) for lv in cfg.levels}
    headings = cfg.heading_list(seed)
    cases = []
    for lv in cfg.levels:
        for subj in range(cfg.subjects):
            for pose in cfg.poses:
                for heading in headings:
                    cases.append({"level": lv.name, "rig": rigs[lv.rig],
                                  "heads": list(lv.heads) if lv.heads else None, "fov": lv.fov,
                                  "occluders": [to_dict(o) for o in lv.occluders], "noise_sigma": lv.noise_sigma,
                                  "camera_distance": lv.camera_distance, "camera_height": lv.camera_height,
                                  "camera_aim": lv.camera_aim,
                                  "subject": subj, "pose": pose, "difficulty": cfg.pose_difficulty(pose),
                                  "heading_deg": heading, "markers": bool(cfg.markers), "seed": seed % (2**31),
                                  "tissue": scenario.subjects.tissue})
    shared: dict[str, Any] = {}
    if model is not None:
        from scape_core.validate import read_bytes

        shared["model"] = read_bytes(model, "SCAPE model file")
    return cases, shared
