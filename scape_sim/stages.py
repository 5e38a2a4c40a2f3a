"""The scenario stages, in order: each reads its inputs' folders and writes its own.

A stage function takes a :class:`~scape_sim.stage.StageContext` and returns a flat-ish
dict of figures (it lands in ``stage.json`` and ``metrics.json``); large arrays go to
files in the stage's folder, written atomically.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from scape_core.io.files import save_npz, write_json
from scape_core.parallel import fork_map, fork_slots
from scape_sim.completion_stage import converged_registrations, stage_completion
from scape_sim.progress import Progress, dataset_tasks, progress_task
from scape_sim.stage import Stage, StageContext

log = logging.getLogger(__name__)


def stage_subjects(ctx: StageContext) -> dict:
    """GT pose and body data sets (scape_sim.subjects)."""
    import trimesh

    from scape_core.io.mesh import load_mesh
    from scape_sim.subjects import generate_datasets

    cfg = ctx.scenario.subjects
    t0 = time.time()
    with Progress() as shown:
        manifest = generate_datasets(ctx.stage_dir, n_poses=cfg.poses, n_bodies=cfg.bodies, seed=ctx.seed,
                                     tissue=cfg.tissue, stance_jitter=cfg.stance_jitter, population=cfg.population,
                                     progress=dataset_tasks(shown, "subjects"))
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
    from scape_core.io.mesh import load_mesh
    from scape_sim.scanner import load_rig, scan_mesh, truth_path
    from scape_sim.scenario import resolve_rig

    cfg = ctx.scenario.scan
    rig = load_rig(resolve_rig(ctx.scenario, cfg.rig))
    if not cfg.noise:
        rig = rig.noise_free()
    src = ctx.input("subjects")
    covs, npts, secs, backend = [], [], [], None
    meshes = [(kind, mesh) for kind in cfg.datasets for mesh in sorted((src / kind).glob("*.ply"))]

    def save(scan, truth, ply) -> None:
        scan.save(ply)
        truth.save(truth_path(ply))

    # each scan is written in a thread while the next one is cast
    with progress_task(f"scan ({rig.name})", len(meshes), "scans") as bar, ThreadPoolExecutor(1) as writer:
        pending = None
        for i, (kind, mesh) in enumerate(meshes):
            bar.update(i, what=f"{kind}/{mesh.stem}")
            V, F = load_mesh(mesh)
            scan, truth = scan_mesh(V, F, rig, seed=(ctx.seed + i) % (2**32), backend=cfg.backend,
                                    variant=cfg.variant, per_hit=cfg.per_hit)
            if pending is not None:
                pending.result()                    # the previous scan's files (raises what it raised)
            pending = writer.submit(save, scan, truth, ctx.stage_dir / kind / mesh.name)
            covs.append(truth.coverage)
            npts.append(scan.n_points)
            secs.append(scan.settings["timings_s"]["total_scan"])
            backend = scan.settings["backend"]
            bar.update(i + 1)
        if pending is not None:
            pending.result()
    return {"rig": rig.name, "noise": cfg.noise, "backend": backend, "n_scans": len(meshes),
            "coverage_mean": round(float(np.mean(covs)), 4), "coverage_min": round(float(np.min(covs)), 4),
            "points_mean": int(np.mean(npts)), "seconds_per_scan": round(float(np.mean(secs)), 3)}


def stage_register(ctx: StageContext) -> dict:
    """Template from the template-pose scan, simulated hand clicks, Correlated Correspondence
    and non-rigid registration of the template to scans, evaluated against GT
    (scape_core.registration.template/correspondence/registration; scape_sim.markers, evaluate.registration)."""
    from scape_core.io.markers import write_markers
    from scape_core.io.mesh import load_mesh, save_ply
    from scape_core.registration.config import FitChecks, PassSchedule, RegistrationConfig
    from scape_core.registration.pipeline import register_one_scan
    from scape_core.registration.prepared import PreparedTemplate
    from scape_core.io.scan import Scan
    from scape_core.registration.template import template_from_mesh, template_from_scan
    from scape_sim.evaluate.registration import (dense_correspondence, evaluate_registration, evaluate_template,
                                                 per_vertex_error)
    from scape_sim.markers import markers_for_scan, markers_for_template
    from scape_sim.subjects import PARTS, DatasetTruth

    cfg = ctx.scenario.register
    subj, scans = ctx.input("subjects"), ctx.input("scan")
    truth = DatasetTruth.load(subj / "truth" / "pose.npz")
    gt0, gtF = load_mesh(subj / "pose" / "pose_000.ply")
    t0 = time.time()
    if cfg.template == "oracle":
        tres = template_from_mesh(gt0, gtF, n_vertices=cfg.template_vertices)
    else:
        with progress_task("register: template", unit="steps") as bar:
            tres = template_from_scan(Scan.load(scans / "pose" / "pose_000.ply"), n_vertices=cfg.template_vertices,
                                      progress=bar)
    TV, TF = tres.vertices, tres.faces
    t_template = time.time() - t0
    save_ply(ctx.stage_dir / "template.ply", TV, TF)
    tmpl_eval = evaluate_template(TV, TF, gt0, gtF)
    tm = markers_for_template(TV, TF, truth, gt0, click_noise=cfg.click_noise, seed=ctx.seed % (2**32))
    write_markers(ctx.stage_dir / "template_markers.json", tm, comment="simulated clicks on the template")
    face, bary, _ = dense_correspondence(TV, gt0, gtF)
    # the scenario's registration knobs onto their groups; one prepared template for every scan
    reg_cfg = RegistrationConfig(passes=PassSchedule(stiff_passes=cfg.stiff_passes, refine_passes=cfg.refine_passes,
                                                     fine_stiff_passes=cfg.fine_stiff_passes,
                                                     coarse_vertices=cfg.coarse_vertices),
                                 checks=FitChecks(fail_distortion=cfg.fail_distortion))
    prepared = PreparedTemplate(TV, TF)
    rows, heat = [], None
    files = [f for kind in cfg.datasets for f in sorted((scans / kind).glob("*.ply"))]
    files = files[: cfg.max_scans] if cfg.max_scans else files

    def register_file(k: int, steps=None) -> tuple[dict, np.ndarray, np.ndarray]:
        """Scan k of ``files``: its clicks, registration and evaluation -> (row, vertices, per-vertex error)."""
        f = files[k]
        kind = f.parent.name
        t = truth if kind == "pose" else DatasetTruth.load(subj / "truth" / f"{kind}.npz")
        gtV, _ = load_mesh(subj / kind / f.name)
        scan = Scan.load(f)
        sm = markers_for_scan(scan.points, t, gtV, click_noise=cfg.click_noise, seed=(ctx.seed + k) % (2**32),
                              transform=scan.transform)
        write_markers(ctx.stage_dir / "markers" / kind / f"{f.stem}.json", sm, comment="simulated clicks")
        t1 = time.time()
        V, diag = register_one_scan(TV, TF, scan, tm, sm, use_cc=cfg.cc, config=reg_cfg, template=prepared,
                                    progress=steps)
        secs = time.time() - t1
        ev = evaluate_registration(V, TF, face, bary, gtV, gtF, scan.points, scan.normals,
                                   truth.face_parts, list(PARTS))
        row = {"scan": f"{kind}/{f.stem}", "kind": kind, "seconds": round(secs, 2),
               "converged": bool(diag.get("converged")),
               "message": diag.get("message", ""), "distortion": diag.get("distortion"),
               **{k2: v for k2, v in ev.items() if not isinstance(v, dict)},
               "corr_mean_mm_per_part": ev.get("corr_mean_mm_per_part", {})}
        return row, V, per_vertex_error(V, face, bary, gtV, gtF) if k == 0 else np.zeros(0)

    # the scans are independent: as many at once as there are CPUs (forked; each one's own
    # progress shows only when they run one at a time)
    batch = fork_slots(0, len(files))
    with Progress() as shown:
        bar = shown.task("register", len(files), "scans")
        for a in range(0, len(files), batch):
            ks = list(range(a, min(a + batch, len(files))))
            bar.update(a, what=", ".join(f"{files[k].parent.name}/{files[k].stem}" for k in ks))
            if len(ks) == 1:
                with shown.task(f"  {files[a].parent.name}/{files[a].stem}", unit="steps", transient=True) as steps:
                    done = [register_file(a, steps)]
            else:
                done = fork_map(register_file, [(k,) for k in ks], batch)
            for k, (row, V, err) in zip(ks, done):
                save_ply(ctx.stage_dir / files[k].parent.name / files[k].name, V, TF)
                rows.append(row)
                if heat is None:
                    heat = (V, err, row["scan"])
            bar.update(ks[-1] + 1)
    write_json(ctx.stage_dir / "registrations.json", {"template": tres.diagnostics, "template_error": tmpl_eval,
                                                      "scans": rows})
    if heat is not None:
        save_npz(ctx.stage_dir / "heat_example.npz", vertices=heat[0], errors=heat[1], faces=TF, name=np.array(heat[2]))
    return {"template": cfg.template, "template_vertices": int(len(TV)), "template_seconds": round(t_template, 1),
            **{f"template_{k}": round(v, 3) for k, v in tmpl_eval.items() if isinstance(v, float)},
            **registration_figures(rows)}


def registration_figures(rows: list[dict]) -> dict:
    """The register stage's figures from its per-scan rows (``registrations.json``'s ``scans``)."""
    # the template was made from (or is the truth of) pose_000: its own registration says little
    # about registering other scans, so the correspondence figures are over the other scans only
    own = "pose/pose_000"
    others = [r for r in rows if r["scan"] != own]

    def mean(key, of=others):
        vals = [r[key] for r in of if key in r and r[key] == r[key]]
        return round(float(np.mean(vals)), 3) if vals else None

    # per data set (the pose scans are one person, the body scans other people): mean, worst,
    # unconverged, and the mean error of each GT part over the data set's scans
    per_kind: dict = {}
    kinds = list(dict.fromkeys(r["kind"] for r in others))
    for kind in kinds if len(kinds) > 1 or "body" in kinds else []:
        of = [r for r in others if r["kind"] == kind]
        worst = max(of, key=lambda r: r["corr_mean_mm"])
        per_kind.update({f"{kind}.n_scored": len(of), f"{kind}.corr_mean_mm": mean("corr_mean_mm", of),
                         f"{kind}.corr_median_mm": mean("corr_median_mm", of),
                         f"{kind}.corr_max_mm": round(float(worst["corr_mean_mm"]), 3),
                         f"{kind}.corr_max_scan": worst["scan"],
                         f"{kind}.n_unconverged": int(sum(not r["converged"] for r in of))})
        parts = list(dict.fromkeys(p for r in of for p in r["corr_mean_mm_per_part"]))
        per_kind.update({f"{kind}.part.{p}_mm": round(float(np.mean([r["corr_mean_mm_per_part"][p] for r in of
                                                                      if p in r["corr_mean_mm_per_part"]])), 2)
                         for p in parts})
    return {"n_registered": len(rows), "n_converged": int(sum(r["converged"] for r in rows)),
            "n_scored": len(others),
            "corr_mean_mm": mean("corr_mean_mm"), "corr_median_mm": mean("corr_median_mm"),
            "corr_p95_mm": mean("corr_p95_mm"), "corr_within_10mm": mean("corr_within_10mm"),
            "template_scan_corr_mean_mm": mean("corr_mean_mm", [r for r in rows if r["scan"] == own]),
            "mesh_to_scan_mean_mm": mean("mesh_to_scan_mean_mm", rows), "seconds_per_scan": mean("seconds", rows),
            **per_kind}


def stage_pose_model(ctx: StageContext) -> dict:
    """Skeleton + SCAPE pose model learned on the pose data set minus held-out poses, with
    rigid-parts and fitted-LBS baselines on the held-out poses (scape_sim.evaluate.pose_model).

    ``meshes`` picks what it learns from: the GT meshes (the oracle; ``pose_model.npz``,
    ``evaluation.json``), the register stage's pose registrations (``pose_model_registered.npz``,
    ``evaluation_registered.json``, figures under ``registered.*``), or both side by side. With
    registered meshes only, the registered model and report are also the stage's main files."""
    cfg = ctx.scenario.pose_model
    out: dict = {"meshes": cfg.meshes if isinstance(cfg.meshes, str) else list(cfg.meshes)}
    if "ground_truth" in cfg.sources:
        out.update(_pose_model_ground_truth(ctx))
    if "registered" in cfg.sources:
        out.update(_pose_model_registered(ctx, main="ground_truth" not in cfg.sources))
        if "ground_truth" in cfg.sources:
            out.update(_oracle_on_registered_heldout(ctx))
    return out


def _oracle_on_registered_heldout(ctx: StageContext) -> dict:
    """The oracle's held-out error on the held-out poses the registered model was scored on (the
    same split less the poses whose registration did not converge), for a like-for-like figure."""
    from scape_core.io.files import read_json
    from scape_core.io.mesh import load_mesh
    from scape_core.model.scape_model import ScapeModel, fit_pose

    held = read_json(ctx.stage_dir / "evaluation_registered.json")["heldout"]
    model = ScapeModel.load(ctx.stage_dir / "pose_model.npz")
    err = [fit_pose(model, load_mesh(ctx.input("subjects") / "pose" / f"{n}.ply")[0]).errors for n in held]
    return {"registered.oracle_heldout_scape_mean_mm": round(float(np.mean(err)) * 1e3, 3)}


def _pose_model_ground_truth(ctx: StageContext) -> dict:
    """The oracle: the pose model learned from the GT meshes of the pose data set."""
    from scape_core.model.scape_model import PoseLearningSettings, fit_pose
    from scape_sim.evaluate.pose_model import evaluate_pose_model

    cfg = ctx.scenario.pose_model
    data_dir = ctx.input("subjects")
    settings = PoseLearningSettings(n_parts=cfg.parts)
    with progress_task("pose_model", unit="steps") as bar:
        rep = evaluate_pose_model(data_dir, n_heldout=cfg.heldout, seed=ctx.seed % (2**32), settings=settings,
                                  progress=bar)
    model = rep.pop("model")
    model.save(ctx.stage_dir / "pose_model.npz")
    # per-vertex errors of the first held-out pose, for the report's heat maps
    from scape_core.io.mesh import load_mesh

    from pathlib import Path

    name = Path(rep["heldout"][0]).stem
    Y, _ = load_mesh(data_dir / "pose" / f"{name}.ply")
    fits = {"scape": fit_pose(model, Y), "rigid": fit_pose(model, Y, pose_deformation=False)}
    save_npz(ctx.stage_dir / "heldout_example.npz", name=np.array(name), target=Y,
             **{f"{k}_vertices": f.vertices for k, f in fits.items()}, **{f"{k}_errors": f.errors for k, f in fits.items()})
    write_json(ctx.stage_dir / "evaluation.json", rep)
    he = rep["heldout_error"]
    return {
        "n_train": len(rep["train"]), "n_heldout": len(rep["heldout"]),
        "skeleton_agreement": round(rep["skeleton"]["agreement"], 4),
        **{f"heldout_{k}_mean_mm": round(v["mean_mm"], 3) for k, v in he.items()},
        **{f"heldout_{k}_p95_mm": round(v["p95_mm"], 3) for k, v in he.items()},
        # how much SCAPE beats each baseline on the held-out poses (mm; positive: SCAPE is better)
        **{f"gain_vs_{k}_mm": round(v["mean_mm"] - he["scape"]["mean_mm"], 3) for k, v in he.items()
           if k != "scape" and "oracle" not in k},
        "learn_seconds": round(rep["seconds"]["learn"], 2),
        "fit_ms_per_mesh": round(rep["seconds"]["fit_per_mesh"] * 1e3, 1),
        "solver": rep["solver_backend"],
    }


def _pose_model_registered(ctx: StageContext, main: bool = False) -> dict:
    """The pose model learned from the register stage's pose registrations (template topology),
    leaving out the unconverged ones, scored against the GT carried through the dense
    correspondence (scape_sim.evaluate.pose_model.evaluate_registered_pose_model). ``main``: also
    write the stage's main files (pose_model.npz, evaluation.json, heldout_example.npz)."""
    from scape_core.io.mesh import load_mesh
    from scape_core.model.scape_model import PoseLearningSettings, fit_pose
    from scape_sim.evaluate.pose_model import evaluate_registered_pose_model
    from scape_sim.evaluate.registration import carry, dense_correspondence

    cfg = ctx.scenario.pose_model
    data_dir, reg_dir = ctx.input("subjects"), ctx.input("register")
    TV, TF = load_mesh(reg_dir / "template.ply")
    regs, unconverged = converged_registrations(reg_dir, "pose", "pose model from registrations")
    settings = PoseLearningSettings(n_parts=cfg.parts)
    with progress_task("pose_model (registered)", unit="steps") as bar:
        rep = evaluate_registered_pose_model(data_dir, TV, TF, regs, n_heldout=cfg.heldout,
                                             seed=ctx.seed % (2**32), settings=settings, progress=bar)
    rep["unconverged"] = unconverged
    model = rep.pop("model")
    model.save(ctx.stage_dir / "pose_model_registered.npz")
    write_json(ctx.stage_dir / "evaluation_registered.json", rep)
    if main:
        model.save(ctx.stage_dir / "pose_model.npz")
        write_json(ctx.stage_dir / "evaluation.json", rep)
        # the first held-out pose: fitted to its registration, errors against the carried GT
        name = rep["heldout"][0]
        Y = regs[name]
        gt0, gtF = load_mesh(data_dir / "pose" / "pose_000.ply")
        face, bary, _ = dense_correspondence(TV, gt0, gtF)
        T = carry(face, bary, load_mesh(data_dir / "pose" / f"{name}.ply")[0], gtF)
        fits = {"scape": fit_pose(model, Y), "rigid": fit_pose(model, Y, pose_deformation=False)}
        save_npz(ctx.stage_dir / "heldout_example.npz", name=np.array(name), target=Y,
                 **{f"{k}_vertices": f.vertices for k, f in fits.items()},
                 **{f"{k}_errors": np.linalg.norm(f.vertices - T, axis=1) for k, f in fits.items()})
    he, hr, tp = rep["heldout_error"], rep["heldout_vs_registration"], rep["template_pose"]
    p = "registered."
    return {
        f"{p}n_learned": rep["n_learned"], f"{p}n_left_out": rep["n_left_out"],
        f"{p}n_unconverged": len(unconverged), f"{p}n_heldout": len(rep["heldout"]),
        f"{p}skeleton_agreement": round(rep["skeleton"]["agreement"], 4),
        # vs the GT carried through the dense correspondence (what the model should give)
        **{f"{p}heldout_{k}_mean_mm": round(v["mean_mm"], 3) for k, v in he.items()},
        **{f"{p}heldout_{k}_p95_mm": round(v["p95_mm"], 3) for k, v in he.items()},
        f"{p}gain_vs_rigid_mm": round(he["rigid"]["mean_mm"] - he["scape"]["mean_mm"], 3),
        # the same fits vs the registration they were fitted to (what a user can measure)
        **{f"{p}heldout_{k}_vs_registration_mean_mm": round(v["mean_mm"], 3) for k, v in hr.items()},
        # the held-out registrations themselves vs the carried GT (the registration's share)
        f"{p}heldout_registration_mean_mm": round(rep["registration_error"]["mean_mm"], 3),
        f"{p}heldout_registration_p95_mm": round(rep["registration_error"]["p95_mm"], 3),
        # pose_000 (the template's scan) fitted to its registration
        f"{p}template_pose_mean_mm": round(tp["vs_gt"]["mean_mm"], 3),
        f"{p}template_pose_vs_registration_mean_mm": round(tp["vs_registration"]["mean_mm"], 3),
        f"{p}template_registration_mean_mm": round(tp["registration_vs_gt"]["mean_mm"], 3),
        f"{p}train_scape_mean_mm": round(rep["train_error"]["scape"]["mean_mm"], 3),
        f"{p}train_registration_mean_mm": round(rep["train_error"]["registration"]["mean_mm"], 3),
        f"{p}learn_seconds": round(rep["seconds"]["learn"], 2),
    }


def stage_sweep(ctx: StageContext) -> dict:
    """A grid of held-out scans (levels x subjects x poses x headings) on dask; with a SCAPE model
    from the run, each scan is completed and its error measured (scape_sim.cases.scan_case), with
    noisy markers or, with ``markers = false``, from the scan alone (then ``markers: false`` is in
    the metrics). With several headings the metrics add ``LEVEL.hI.*`` (heading I of
    ``headings_deg``); with poses of several difficulties, ``LEVEL.DIFFICULTY.*`` (the label with
    ``_`` for spaces: ``library_mix``, ``hard``, ``library``)."""
    from scape_sim.cases import scan_case, sweep_cases
    from scape_sim.sweep import run_cases

    cfg = ctx.scenario.sweep
    model = ctx.run_dir / "stages" / "completion" / "model.npz"
    # the inputs travel with the tasks (custom rigs as text, the model as its bytes, scattered
    # once): the workers of a cluster need not see this machine's files
    cases, shared = sweep_cases(ctx.scenario, ctx.seed, model if cfg.complete and model.exists() else None)
    t0 = time.time()
    with progress_task("sweep", len(cases), "cases") as bar:
        def progress(done: int, total: int) -> None:   # as the cases come back, in any order
            log.debug("sweep: %d of %d cases done", done, total)
            bar.update(done, total)

        results = run_cases(scan_case, cases, scheduler=cfg.scheduler, workers=cfg.workers, progress=progress,
                            shared=shared)
    write_json(ctx.stage_dir / "results.json", {"kind": cfg.kind, "cases": results})
    out = {"kind": cfg.kind, "n_cases": len(results), "scheduler": cfg.scheduler,
           "seconds_per_case": round((time.time() - t0) / max(1, len(results)), 2),
           "completed": bool(cases and shared.get("model"))}
    if not cfg.markers:
        out["markers"] = False
    headings = cfg.heading_list(ctx.seed)
    if len(headings) > 1:
        out["headings_deg"] = headings
    difficulties = list(dict.fromkeys(cfg.pose_difficulty(p) for p in cfg.poses))

    def figures(prefix: str, rows: list[dict]) -> None:
        out[f"{prefix}.missing_mean"] = round(float(np.mean([r["missing"] for r in rows])), 4)
        errs = [r["mean_error_mm"] for r in rows if "mean_error_mm" in r]
        if errs:
            out[f"{prefix}.completion_mean_mm"] = round(float(np.mean(errs)), 3)

    for lv in cfg.levels:
        rows = [r for r in results if r["level"] == lv.name]
        figures(lv.name, rows)                 # over every heading
        if len(headings) > 1:                  # and per heading, by its index (names stable across seeds)
            for i, h in enumerate(headings):
                figures(f"{lv.name}.h{i}", [r for r in rows if r["heading_deg"] == h])
        if len(difficulties) > 1:              # and per pose difficulty
            for d in difficulties:
                figures(f"{lv.name}.{d.replace(' ', '_')}", [r for r in rows if r["difficulty"] == d])
    return out


def stage_animation(ctx: StageContext) -> dict:
    """GT motions of a new person, simulated mocap, SCAPE animation from the markers, and an
    LBS baseline driven by the same markers (scape_sim.mocap, scape_core.animation,
    scape_sim.evaluate.animation). When the completion stage also learned from registrations,
    its model animates the same capture too, scored against the GT carried to the template
    (figures under ``registered.*``)."""
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.mocap import MocapSettings, capture_motion, load_mocap

    cfg = ctx.scenario.animation
    comp = ctx.input("completion")
    models = [("", ScapeModel.load(comp / "model.npz"), None)]
    if (comp / "model_registered.npz").exists():
        models.append(("registered.", ScapeModel.load(comp / "model_registered.npz"), _carry_to_template(ctx)))
    out = {}
    for k, motion in enumerate(cfg.motions):
        mdir = ctx.stage_dir / motion
        with progress_task(f"animation: {motion} capture", unit="frames") as bar:
            cap = capture_motion(motion, mdir, seed=(ctx.seed + k) % (2**31), fps=cfg.fps,
                                 tissue=ctx.scenario.subjects.tissue,
                                 settings=MocapSettings(noise_sigma=cfg.noise_sigma, slide_sigma=cfg.slide_sigma,
                                                        dropout_rate=cfg.dropout_rate), progress=bar)
        Z, names, fps = load_mocap(mdir / "markers.npz")
        for prefix, model, carry_fn in models:
            out.update(_animate_and_score(ctx, mdir, motion, model, Z, list(names), fps, prefix, carry_fn))
            out[f"{prefix}{motion}.missing_fraction"] = round(cap["missing_fraction"], 4)
    return out


def _carry_to_template(ctx: StageContext):
    """GT vertices (F, n_gt, 3) of a capture -> where the register stage's template vertices
    should land (F, n, 3), through the dense correspondence (evaluation only)."""
    from scape_core.io.mesh import load_mesh
    from scape_sim.evaluate.registration import carry, dense_correspondence

    TV, _ = load_mesh(ctx.input("register") / "template.ply")
    gt0, gtF = load_mesh(ctx.input("subjects") / "pose" / "pose_000.ply")
    face, bary, _ = dense_correspondence(TV, gt0, gtF)
    return lambda G: np.stack([carry(face, bary, g, gtF) for g in G])


def _animate_and_score(ctx: StageContext, mdir, motion: str, model, Z, names: list[str], fps: float, prefix: str,
                       carry_fn) -> dict:
    """Animate one capture with one model, score it and the LBS baseline against the truth (carried
    to the model's topology by ``carry_fn``, or the GT itself); files ``{prefix}animation.npz`` ...
    in ``mdir``; returns the figures, named ``{prefix}{motion}.*``."""
    from scape_core.animation.animate import AnimationSettings, animate
    from scape_core.completion.marker_map import marker_map_from_model
    from scape_sim.evaluate.animation import evaluate_animation, lbs_baseline, plot_errors, summary
    from scape_sim.mocap import CaptureTruth

    cfg = ctx.scenario.animation
    mm = marker_map_from_model(model)
    tag = prefix.rstrip(".") + "_" if prefix else ""
    with progress_task(f"animation: {motion}{' (' + prefix.rstrip('.') + ')' if prefix else ''}",
                       unit="frames") as bar:
        anim = animate(model, Z, names, fps, AnimationSettings(shape_frames=cfg.shape_frames), marker_map=mm,
                       progress=bar)
    anim.save(mdir / f"{tag}animation.npz")
    truth = CaptureTruth.load(mdir / "truth.npz")
    G = truth if carry_fn is None else carry_fn(truth.vertices)
    met = evaluate_animation(anim.vertices, G, lbs_baseline(model, Z, names, mm), markers=Z)
    plot_errors(met, mdir / f"{tag}errors.png", fps=fps, title=f"{motion}: per-frame vertex error")
    s, b = met["scape"], met["lbs"]
    write_json(mdir / f"{tag}metrics.json", summary(met))
    out = {f"{prefix}{motion}.frames": int(anim.n_frames),
           f"{prefix}{motion}.scape_mean_mm": round(float(s["mean_mm"]), 2),
           f"{prefix}{motion}.scape_p95_mm": round(float(s["p95_mm"]), 2),
           f"{prefix}{motion}.lbs_mean_mm": round(float(b["mean_mm"]), 2),
           f"{prefix}{motion}.dropout_max_jump_ratio": round(float(s["dropout_max_jump_ratio"]), 3),
           f"{prefix}{motion}.frames_per_second": round(float(anim.frames_per_second), 2)}
    if "dropout_max_excess_mm" in s:
        out[f"{prefix}{motion}.dropout_max_excess_mm"] = round(float(s["dropout_max_excess_mm"]), 2)
    return out


#: The stages, in order.
STAGES: list[Stage] = [
    Stage("subjects", stage_subjects, lambda s: s.subjects, lambda s: s.subjects is not None),
    Stage("scan", stage_scan, lambda s: s.scan, lambda s: s.scan is not None, needs=("subjects",)),
    Stage("register", stage_register, lambda s: s.register, lambda s: s.register is not None,
          needs=("subjects", "scan")),
    # learning from registrations reads the register stage (Scenario.validate requires it); its
    # configuration joins the key then, so the GT-only key is unchanged
    Stage("pose_model", stage_pose_model,
          lambda s: (s.pose_model, s.register) if "registered" in s.pose_model.sources else s.pose_model,
          lambda s: s.pose_model is not None, needs=("subjects",)),
    # the error renders are the report's: made only when the report renders (report.renders > 0)
    # from registrations it reads the register stage too; its configuration joins the key then
    Stage("completion", stage_completion,
          lambda s: (s.completion, s.report.renders > 0) + (
              (s.register,) if s.completion is not None and "registered" in s.completion.sources else ()),
          lambda s: s.completion is not None,
          needs=("subjects", "pose_model")),
    Stage("animation", stage_animation, lambda s: s.animation, lambda s: s.animation is not None,
          needs=("completion",)),
    # the sweep reads the completion stage's model when there is one (a rerun of any earlier
    # stage reruns the sweep too, so its results never outlive the model they used)
    Stage("sweep", stage_sweep, lambda s: s.sweep, lambda s: s.sweep is not None),
]
