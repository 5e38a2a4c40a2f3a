"""The scenario stages, in order: each reads its inputs' folders and writes its own.

A stage function takes a :class:`~scape_sim.runner.StageContext` and returns a flat-ish
dict of figures (it lands in ``stage.json`` and ``metrics.json``); large arrays go to
files in the stage's folder, written atomically.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from scape_core.io import save_npz, write_json
from scape_sim.runner import Stage, StageContext

log = logging.getLogger(__name__)


def stage_subjects(ctx: StageContext) -> dict:
    """GT pose and body data sets (scape_sim.subjects)."""
    import trimesh

    from scape_core.mesh_io import load_mesh
    from scape_sim.subjects import generate_datasets

    cfg = ctx.scenario.subjects
    t0 = time.time()
    manifest = generate_datasets(ctx.stage_dir, n_poses=cfg.poses, n_bodies=cfg.bodies, seed=ctx.seed,
                                 tissue=cfg.tissue, stance_jitter=cfg.stance_jitter)
    seconds = time.time() - t0
    heights, watertight = {}, True
    for kind in ("pose", "body"):
        hs = []
        for rel in manifest[kind]["meshes"]:
            V, F = load_mesh(ctx.stage_dir / rel)
            hs.append(float(V[:, 2].max()))
            watertight &= bool(trimesh.Trimesh(V, F, process=False).is_watertight)
        heights[kind] = hs
    out = {
        "n_poses": len(manifest["pose"]["meshes"]), "n_bodies": len(manifest["body"]["meshes"]),
        "n_vertices": manifest["n_vertices"], "n_faces": manifest["n_faces"],
        "generation_seconds": round(seconds, 3), "watertight": watertight,
        "pose_subject_height_m": round(heights["pose"][0], 4),
    }
    if heights["body"]:
        hb = np.array(heights["body"])
        out.update(body_height_min_m=round(float(hb.min()), 4), body_height_max_m=round(float(hb.max()), 4),
                   body_height_mean_m=round(float(hb.mean()), 4))
    return out


def stage_scan(ctx: StageContext) -> dict:
    """Scan every GT mesh of the chosen data sets with the scenario's rig (scape_sim.scanner).

    Writes ``KIND/NAME.ply`` + ``.json`` (the scan, what the method sees) and
    ``KIND/NAME.truth.npz`` (evaluation only)."""
    from scape_core.mesh_io import load_mesh
    from scape_sim.scanner import load_rig, scan_mesh, truth_path
    from scape_sim.scenario import resolve_rig

    cfg = ctx.scenario.scan
    rig = load_rig(resolve_rig(ctx.scenario, cfg.rig))
    if not cfg.noise:
        rig = rig.noise_free()
    src = ctx.input("subjects")
    covs, npts, secs, backend = [], [], [], None
    i = 0
    for kind in cfg.datasets:
        for mesh in sorted((src / kind).glob("*.ply")):
            V, F = load_mesh(mesh)
            scan, truth = scan_mesh(V, F, rig, seed=(ctx.seed + i) % (2**32), backend=cfg.backend)
            ply = ctx.stage_dir / kind / mesh.name
            scan.save(ply)
            truth.save(truth_path(ply))
            covs.append(truth.coverage)
            npts.append(scan.n_points)
            secs.append(scan.settings["timings_s"]["total_scan"])
            backend = scan.settings["backend"]
            i += 1
    return {"rig": rig.name, "noise": cfg.noise, "backend": backend, "n_scans": i,
            "coverage_mean": round(float(np.mean(covs)), 4), "coverage_min": round(float(np.min(covs)), 4),
            "points_mean": int(np.mean(npts)), "seconds_per_scan": round(float(np.mean(secs)), 3)}


def stage_pose_model(ctx: StageContext) -> dict:
    """Skeleton + SCAPE pose model learned on the pose data set minus held-out poses, with
    rigid-parts and fitted-LBS baselines on the held-out poses (scape_sim.evaluate.pose_model)."""
    from scape_core.model import PoseLearningSettings, fit_pose
    from scape_sim.evaluate.pose_model import evaluate_pose_model

    cfg = ctx.scenario.pose_model
    data_dir = ctx.input("subjects")
    settings = PoseLearningSettings(n_parts=cfg.parts)
    rep = evaluate_pose_model(data_dir, n_heldout=cfg.heldout, seed=ctx.seed % (2**32), settings=settings)
    model = rep.pop("model")
    model.save(ctx.stage_dir / "pose_model.npz")
    # per-vertex errors of the first held-out pose, for the report's heat maps
    from scape_core.mesh_io import load_mesh

    from pathlib import Path

    name = Path(rep["heldout"][0]).stem
    Y, _ = load_mesh(data_dir / "pose" / f"{name}.ply")
    fits = {"scape": fit_pose(model, Y), "rigid": fit_pose(model, Y, pose_deformation=False)}
    save_npz(ctx.stage_dir / "heldout_example.npz", name=np.array(name), target=Y,
             **{f"{k}_vertices": f.vertices for k, f in fits.items()}, **{f"{k}_errors": f.errors for k, f in fits.items()})
    write_json(ctx.stage_dir / "evaluation.json", rep)
    he = rep["heldout_error"]
    return {
        "meshes": cfg.meshes, "n_train": len(rep["train"]), "n_heldout": len(rep["heldout"]),
        "skeleton_agreement": round(rep["skeleton"]["agreement"], 4),
        **{f"heldout_{k}_mean_mm": round(v["mean_mm"], 3) for k, v in he.items()},
        **{f"heldout_{k}_p95_mm": round(v["p95_mm"], 3) for k, v in he.items()},
        "learn_seconds": round(rep["seconds"]["learn"], 2),
        "fit_ms_per_mesh": round(rep["seconds"]["fit_per_mesh"] * 1e3, 1),
        "solver": rep["solver_backend"],
    }


def stage_sweep(ctx: StageContext) -> dict:
    """A grid of held-out scans (levels x subjects x poses) on dask; with a SCAPE model from
    the run, each scan is completed and its error measured (scape_sim.cases.scan_case)."""
    from scape_sim.cases import scan_case
    from scape_sim.config import to_dict
    from scape_sim.scenario import resolve_rig
    from scape_sim.sweep import run_cases

    cfg = ctx.scenario.sweep
    model = ctx.run_dir / "stages" / "shape_model" / "model.npz"
    cases = []
    for lv in cfg.levels:
        for subj in range(cfg.subjects):
            for pose in cfg.poses:
                cases.append({"level": lv.name, "rig": resolve_rig(ctx.scenario, lv.rig),
                              "heads": list(lv.heads) if lv.heads else None, "fov": lv.fov,
                              "occluders": [to_dict(o) for o in lv.occluders], "noise_sigma": lv.noise_sigma,
                              "subject": subj, "pose": pose, "seed": ctx.seed % (2**31),
                              "tissue": ctx.scenario.subjects.tissue,
                              "model": str(model) if cfg.complete and model.exists() else None})
    t0 = time.time()
    results = run_cases(scan_case, cases, scheduler=cfg.scheduler, workers=cfg.workers)
    write_json(ctx.stage_dir / "results.json", {"kind": cfg.kind, "cases": results})
    out = {"kind": cfg.kind, "n_cases": len(results), "scheduler": cfg.scheduler,
           "seconds_per_case": round((time.time() - t0) / max(1, len(results)), 2),
           "completed": bool(cases and cases[0]["model"])}
    for lv in cfg.levels:
        rows = [r for r in results if r["level"] == lv.name]
        out[f"{lv.name}.missing_mean"] = round(float(np.mean([r["missing"] for r in rows])), 4)
        errs = [r["mean_error_mm"] for r in rows if "mean_error_mm" in r]
        if errs:
            out[f"{lv.name}.completion_mean_mm"] = round(float(np.mean(errs)), 3)
    return out


#: The stages, in order.
STAGES: list[Stage] = [
    Stage("subjects", stage_subjects, lambda s: s.subjects, lambda s: s.subjects is not None),
    Stage("scan", stage_scan, lambda s: s.scan, lambda s: s.scan is not None, needs=("subjects",)),
    Stage("pose_model", stage_pose_model, lambda s: s.pose_model, lambda s: s.pose_model is not None,
          needs=("subjects",)),
    Stage("sweep", stage_sweep, lambda s: s.sweep, lambda s: s.sweep is not None),
]
