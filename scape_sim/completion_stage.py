"""The completion stage: a body-shape space on the run's pose model, then completion of held-out
people in held-out poses, scored against GT beside the baselines.

The shape space learns from one of two sources (``[completion] meshes``), or both side by side:

``ground_truth``  the GT body meshes, on the pose model learned from the GT pose meshes (the
                  oracle: no registration error reaches the models). Files ``model.npz``,
                  ``completions.json``, ``shape_stats.json``; figures ``INPUT.METHOD_mean_mm``.
``registered``    the register stage's registrations of the body data set (people other than the
                  template's, registered from the one template), on the pose model learned from the
                  pose registrations (``pose_model_registered.npz``). Files ``model_registered.npz``,
                  ``completions_registered.json``, ``shape_stats_registered.json``; figures under
                  ``registered.*``. Unconverged registrations are left out and counted.

Both sources complete the *same* held-out cases from the same markers and the same scans. A model
in the template's topology is scored through the dense correspondence: each template vertex is
mapped to its closest point on the GT template-pose mesh and carried to the case's GT mesh (where
that vertex should land); GT parts reach the template faces the same way. The mocap markers of the
registered model sit where a person clicked them on the template (the scenario's click noise).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from scape_core.io.files import write_json
from scape_sim.progress import progress_task
from scape_sim.stage import StageContext

log = logging.getLogger(__name__)

RIGS = {"wbx": "cyberware_wbx", "kinect": "kinect_v1_front"}


@dataclass
class ShapeSource:
    """What one source of the shape space learns from and how its completions are scored.

    ``model``: the pose model (ScapeModel) the shape space is attached to; ``X``/``F``: its
    template (n, 3) / (m, 3); ``Ys`` (N, n, 3) m: the body meshes in that topology;
    ``marker_map``: mocap marker name -> model vertex; ``to_eval(V_gt)``: a case's GT vertices
    (GT topology) -> the truth in the model's topology (n, 3) m; ``face_parts`` (m,): GT part of
    each model face; ``notes``: figures about the learning data (``n_bodies_learned`` ...)."""

    name: str
    prefix: str
    suffix: str
    model: Any
    X: np.ndarray
    F: np.ndarray
    Ys: np.ndarray
    marker_map: dict[str, int]
    to_eval: Callable[[np.ndarray], np.ndarray]
    face_parts: np.ndarray
    notes: dict


def ground_truth_source(ctx: StageContext) -> ShapeSource:
    """The oracle: GT body meshes (GT topology) on the pose model learned from the GT pose meshes."""
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.subjects import body_model

    subj = ctx.input("subjects")
    model = ScapeModel.load(ctx.input("pose_model") / "pose_model.npz")
    X, F, Ys, _ = load_registered_meshes(subj / "body", template=subj / "pose" / "pose_000.ply")
    mm = {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())}
    return ShapeSource("ground_truth", "", "", model, X, F, Ys, mm, lambda V: V, body_model().face_parts, {})


def registered_source(ctx: StageContext) -> ShapeSource:
    """The body data set's registrations (template topology) on the pose model learned from the
    pose registrations; the template itself (made from the template person's scan) is the first
    body. Unconverged registrations are left out with a warning."""
    from scape_core.io.mesh import load_mesh
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.evaluate.registration import carry, dense_correspondence, template_face_parts
    from scape_sim.markers import marker_map_on_template
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.subjects import body_model

    subj, reg_dir = ctx.input("subjects"), ctx.input("register")
    model = ScapeModel.load(ctx.input("pose_model") / "pose_model_registered.npz")
    TV, TF = load_mesh(reg_dir / "template.ply")
    regs, left_out = converged_registrations(reg_dir, "body", "shape space from registrations")
    Ys = [TV] + list(regs.values())
    log.info("shape space from registrations: %d bodies learned (the template and %d body registrations), "
             "%d left out", len(Ys), len(Ys) - 1, len(left_out))
    gt0, gtF = load_mesh(subj / "pose" / "pose_000.ply")
    face, bary, _ = dense_correspondence(TV, gt0, gtF)
    gt_ids = marker_vertices()
    mm = marker_map_on_template(TV, {n: gt0[i] for n, i in zip(MARKER_NAMES, gt_ids)},
                                click_noise=ctx.scenario.register.click_noise, seed=ctx.seed % (2**32))
    return ShapeSource("registered", "registered.", "_registered", model, TV, TF, np.stack(Ys), mm,
                       lambda V: carry(face, bary, V, gtF), template_face_parts(face, body_model().face_parts, TF),
                       {"n_bodies_learned": int(len(Ys)), "n_bodies_left_out": len(left_out),
                        "bodies_left_out": left_out, "n_markers_mapped": len(mm)})


def converged_registrations(reg_dir, kind: str, what: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """The register stage's registrations of one data set (``kind``: pose or body) whose
    registration converged, name -> (n, 3) m in the template's topology, in the stage's order,
    and the names left out (each logged as a warning, ``what`` saying who leaves it out)."""
    from scape_core.io.files import read_json
    from scape_core.io.mesh import load_mesh

    regs, left_out = {}, []
    for r in read_json(reg_dir / "registrations.json")["scans"]:
        k, name = r["scan"].split("/", 1)
        if k != kind:
            continue
        if not r.get("converged"):
            left_out.append(name)
            log.warning("%s: %s left out: its registration did not converge (%s)", what, name, r.get("message", ""))
            continue
        regs[name] = load_mesh(reg_dir / kind / f"{name}.ply")[0]
    return regs, left_out


def learn_shape(ctx: StageContext, src: ShapeSource, main: bool) -> tuple[Any, dict]:
    """Learn the source's shape space, attach the marker map, write its files; ``main``: also
    write them under the stage's main names (model.npz, shape_stats.json)."""
    from scape_core.completion.marker_map import with_marker_map
    from scape_core.model.shape_model import learn_shape_model

    cfg = ctx.scenario.completion
    t0 = time.time()
    with progress_task(f"completion: shape model ({src.name})", unit="steps") as bar:
        model, stats = learn_shape_model(src.model, src.X, src.F, src.Ys, min(cfg.components, len(src.Ys) - 1),
                                         where=f"body data set ({src.name})", progress=bar)
    model = with_marker_map(model, src.marker_map)
    for suffix in {src.suffix, ""} if main else {src.suffix}:
        model.save(ctx.stage_dir / f"model{suffix}.npz")
        write_json(ctx.stage_dir / f"shape_stats{suffix}.json", stats.to_dict())
    p = src.prefix
    figures = {f"{p}shape_components": int(stats.n_components),
               f"{p}shape_variance_explained": round(float(stats.cumulative_explained[-1]), 4),
               f"{p}shape_seconds": round(time.time() - t0, 1)}
    figures.update({f"{p}{k}": v for k, v in src.notes.items() if not isinstance(v, list)})
    return model, figures


def stage_completion(ctx: StageContext) -> dict:
    """Body-shape model (PCA over the body data set) on top of the run's pose model, for each
    source of ``[completion] meshes``; then completion of held-out people in held-out poses from
    markers and/or scans, against GT and the baselines (scape_core.model.shape_model/completion,
    scape_sim.evaluate.completion). Every source completes the same cases from the same inputs."""
    from scape_core.io.mesh import load_mesh
    from scape_sim.evaluate.completion import make_heldout_cases, noisy_markers, nricp_beside, run_case
    from scape_sim.mocap import MARKER_NAMES, marker_vertices
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import PARTS

    cfg = ctx.scenario.completion
    _, F = load_mesh(ctx.input("subjects") / "pose" / "pose_000.ply")
    makers = {"ground_truth": ground_truth_source, "registered": registered_source}
    sources = [makers[s](ctx) for s in cfg.sources]
    main = sources[0].name        # ground_truth when it runs; else registered alone writes the main files
    out: dict = {"meshes": list(cfg.sources)} if "registered" in cfg.sources else {}
    models = {}
    for src in sources:
        models[src.name], figs = learn_shape(ctx, src, main=src.name == main)
        out.update(figs)
    gt_ids = marker_vertices()
    names = list(MARKER_NAMES)
    cases = make_heldout_cases(cfg.cases, seed=ctx.seed % (2**31), tissue=ctx.scenario.subjects.tissue)
    rows: dict[str, list] = {s.name: [] for s in sources}
    render_dir = ctx.stage_dir / "renders" if ctx.scenario.report.renders else None
    # every case's inputs first (one scan of the GT surface per case and input, for every
    # source); the fits with baselines go last, and their nricp (the slowest baseline) runs beside
    # the other fits, started in turn as CPUs free up
    fits = []
    for ci, case in enumerate(cases):
        Z = noisy_markers(case["vertices"], names, gt_ids, cfg.marker_noise, np.random.default_rng(ctx.seed % (2**31) + ci))
        for inp in cfg.inputs:
            rig_key = inp.split("+")[0]
            scan = truth = None
            if rig_key in RIGS:
                scan, truth = scan_mesh(case["vertices"], F, load_rig(RIGS[rig_key]), seed=ci, compute_coverage=False)
            use_markers = inp == "markers" or inp.endswith("+markers")
            with_baselines = cfg.baselines and (cfg.baseline_cases is None or ci < cfg.baseline_cases)
            fits += [_Fit(ci, case, inp, Z if use_markers else None, scan, truth, src, with_baselines)
                     for src in sources]
    fits.sort(key=lambda f: f.baselines)               # stable: the fits without baselines first
    waiting = [f for f in fits if f.baselines and f.scan is not None]
    slots = max(1, (os.cpu_count() or 1) - 1)

    def start_nricp() -> None:
        running = sum(1 for f in fits if f.nricp is not None and not f.nricp.done())
        while waiting and running < slots:
            f = waiting.pop(0)
            f.nricp = nricp_beside(models[f.src.name], f.scan, f.markers, f.src.marker_map)
            running += 1

    with progress_task("completion", len(fits), "fits") as bar:
        for f in fits:
            start_nricp()
            bar.update(bar.done, what=f"{f.case['name']} from {f.inp} ({f.src.name})")
            res = run_case(models[f.src.name], f.src.to_eval(f.case["vertices"]), f.src.F, f.src.face_parts,
                           markers=f.markers, marker_map=f.src.marker_map, scan=f.scan, truth=f.truth,
                           part_names=list(PARTS), baselines=f.baselines, render_dir=render_dir, nricp=f.nricp,
                           tag=f"{f.case['name']}_{f.inp.replace('+', '_')}{f.src.suffix}")
            rows[f.src.name].extend((f.ci, cfg.inputs.index(f.inp), r) for r in case_rows(res, f.case["name"], f.inp))
            f.scan = f.truth = f.nricp = None
            bar.advance()
    rows = {k: [r for _, _, r in sorted(v, key=lambda x: x[:2])] for k, v in rows.items()}   # in case order
    for src in sources:
        for suffix in {src.suffix, ""} if src.name == main else {src.suffix}:
            write_json(ctx.stage_dir / f"completions{suffix}.json",
                       {"rows": rows[src.name], "marker_noise": cfg.marker_noise, "meshes": src.name})
        out.update({f"{src.prefix}{k}": v for k, v in input_figures(rows[src.name], cfg.inputs).items()})
    out["n_cases"] = len(cases)
    return out


@dataclass
class _Fit:
    """One completion of the stage: case ci with its GT, an input (name, noisy markers or None, the
    scan and its truth or None), a shape source, whether the baselines run, the nricp baseline once
    started (:func:`scape_sim.evaluate.completion.nricp_beside`)."""

    ci: int
    case: dict
    inp: str
    markers: dict | None
    scan: Any
    truth: Any
    src: Any
    baselines: bool
    nricp: Any = None


def case_rows(res: dict, case: str, inp: str) -> list[dict]:
    """The table rows of one case and input: one per method (run_case's result)."""
    comp = res.pop("_completion")
    rows = []
    for meth, r in res.items():
        m = r["metrics"]
        rows.append({"case": case, "input": inp, "method": meth, "mean_mm": m.get("mean_mm"),
                     "p95_mm": m.get("p95_mm"), "seen_mean_mm": m.get("seen", {}).get("mean_mm"),
                     "unseen_mean_mm": m.get("unseen", {}).get("mean_mm"),
                     "surface_mean_mm": m.get("surface", {}).get("mean_mm"),
                     "seconds": round(r["seconds"], 2),
                     "low_confidence": bool(comp.low_confidence) if meth == "scape" else None})
    return rows


def input_figures(rows: list[dict], inputs) -> dict:
    """Per input: each method's mean of per-case mean errors, SCAPE's seconds, and the gains."""
    out = {}
    for inp in inputs:
        for meth in sorted({r["method"] for r in rows if r["input"] == inp}):
            vals = [r["mean_mm"] for r in rows if r["input"] == inp and r["method"] == meth
                    and r["mean_mm"] is not None and r["mean_mm"] == r["mean_mm"]]
            if vals:
                out[f"{inp}.{meth}_mean_mm"] = round(float(np.mean(vals)), 2)
        secs = [r["seconds"] for r in rows if r["input"] == inp and r["method"] == "scape"]
        out[f"{inp}.scape_seconds"] = round(float(np.mean(secs)), 2)
        out.update(completion_gains(rows, inp))
    return out


def completion_gains(rows: list[dict], inp: str) -> dict[str, float]:
    """How much SCAPE beats each baseline on one input, over the cases both ran (mm; positive:
    SCAPE's error is lower): ``INPUT.gain_vs_METHOD_mm`` from the mean per-vertex errors, and for
    screened Poisson ``INPUT.gain_vs_poisson_unseen_mm`` on the surface the scan did not see
    (SCAPE's per-vertex error there against Poisson's surface distance, which cannot exceed a
    per-vertex error: the comparison favours Poisson)."""
    by = {(r["case"], r["method"]): r for r in rows if r["input"] == inp}
    out = {}
    for meth in sorted({m for _, m in by} - {"scape"}):
        key = "unseen_mean_mm" if meth == "poisson" else "mean_mm"
        diffs = [by[(c, meth)][key] - by[(c, "scape")][key] for c, m in by if m == meth and (c, "scape") in by
                 and by[(c, meth)][key] is not None and by[(c, "scape")][key] is not None
                 and np.isfinite(by[(c, meth)][key]) and np.isfinite(by[(c, "scape")][key])]
        if diffs:
            out[f"{inp}.gain_vs_{meth}{'_unseen' if meth == 'poisson' else ''}_mm"] = round(float(np.mean(diffs)), 2)
    return out
