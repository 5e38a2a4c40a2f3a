"""The static HTML report of a run: ``DIR/report.html`` with images under ``DIR/report/``.

Made headless (mitsuba or matplotlib renders, matplotlib plots). Every name and string
shown comes from data and is HTML-escaped. Each stage contributes a section through
:data:`SECTIONS` (stage name -> function returning HTML); stages without one get a
metrics table.

Every image is cached like a stage (:class:`~scape_sim.report_html.ImageCache`, with the HTML
building blocks in :mod:`scape_sim.report_html`); the page itself is rebuilt from the small
JSON outputs every time and is identical for identical inputs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import numpy as np

from scape_core.io.files import atomic_write_text, read_json
from scape_sim.report_html import (CSS, ImageCache, caching_images, esc, figure, fmt, image, kv_table,
                                   render_settings, renderer_id, save_png, table)
from scape_sim.scenario import Scenario

__all__ = ["write_report", "headline", "SECTIONS", "TITLES", "HEADLINES", "ImageCache", "esc", "fmt", "table",
           "kv_table", "figure", "image", "renderer_id"]

log = logging.getLogger(__name__)


def _section_subjects(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    sdir = run_dir / "stages" / "subjects"
    manifest = read_json(sdir / "manifest.json")
    cfg = scn.report
    size = (cfg.image_width, cfg.image_height)
    parts_html = ""
    out = []
    for kind in ("pose", "body"):
        meshes = manifest[kind]["meshes"][: cfg.renders]
        if not meshes:
            continue

        def make(path: Path, meshes=meshes) -> None:
            from scape_core.io.mesh import load_mesh
            from scape_sim import render

            loaded = [load_mesh(sdir / rel) for rel in meshes]
            lo = np.min([V.min(0) for V, _ in loaded], axis=0)
            hi = np.max([V.max(0) for V, _ in loaded], axis=0)
            imgs = [render.render_mesh(V, F, view="front", size=size, spp=cfg.spp, bounds=(lo, hi))
                    for V, F in loaded]
            save_png(path, render.montage(imgs))

        name = f"subjects_{kind}.png"
        image(img_dir, name, ("subjects",), render_settings(scn, meshes=meshes), make, renders=True)
        label = "pose data set (one person)" if kind == "pose" else "body data set (different people)"
        out.append(figure(img_dir, name, f"GT {label}: the first {len(meshes)} meshes, front view, one scale"))
    truth_path = sdir / "truth" / "pose.npz"
    if truth_path.exists() and cfg.renders:

        def make_parts(path: Path) -> dict:
            from scape_core.io.mesh import load_mesh
            from scape_sim import render
            from scape_sim.parts import vertex_parts
            from scape_sim.subjects import PARTS, DatasetTruth

            truth = DatasetTruth.load(truth_path)
            V, F = load_mesh(sdir / manifest["template"])
            colors = render.part_colors(vertex_parts(F, truth.face_parts, len(V)))
            imgs = [render.render_mesh(V, F, colors, view=v, size=size, spp=cfg.spp) for v in ("front", "back", "left")]
            save_png(path, render.montage(imgs))
            return {"parts": list(PARTS), "triangles": np.bincount(truth.face_parts, minlength=len(PARTS)).tolist()}

        # the part table comes with the image (the GT file is read only to render it)
        meta = image(img_dir, "subjects_parts.png", ("subjects",), render_settings(scn), make_parts, renders=True)
        parts_html = figure(img_dir, "subjects_parts.png",
                            "GT 16-part segmentation of the template (front, back, left); evaluation only") + table(
            [{"part": p, "triangles": int(c)} for p, c in zip(meta["parts"], meta["triangles"])], ["part", "triangles"],
            left=("part",))
    rows = []
    for i, ph in enumerate(manifest["body"]["phenotypes"]):
        rows.append({"body": f"body_{i:03d}", **{k: round(v, 3) if isinstance(v, float) else v for k, v in ph.items()}})
    poses = manifest["pose"]["pose_names"]
    m = metrics["stages"]["subjects"]["metrics"]
    return (
        kv_table(m)
        + "".join(out)
        + "<h3>Poses</h3><p>" + esc(", ".join(f"{i}: {p}" for i, p in enumerate(poses))) + "</p>"
        + "<h3>Body data set phenotypes</h3>" + table(rows, left=("body",))
        + "<h3>Ground truth kept for evaluation</h3>" + parts_html
    )


def _section_scan(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    sdir = run_dir / "stages" / "scan"
    cfg = scn.report
    size = (cfg.image_width, cfg.image_height)
    figs = []
    for j, kind in enumerate(("pose", "body")):
        files = sorted((sdir / kind).glob("*.ply"))[: cfg.renders]
        if not files:
            continue

        def make(path: Path, files=files, j=j) -> None:
            from scape_core.io.scan import Scan
            from scape_sim import render

            rng = np.random.default_rng([0, j])  # each data set's own stream: one image is made without the other
            imgs = []
            for f in files:
                scan = Scan.load(f)
                keep = rng.permutation(scan.n_points)[: min(scan.n_points, 60000)]
                colors = render.part_colors(scan.head_id[keep].astype(int) * 2)
                imgs.append(render.render_mesh(scan.points[keep], None, colors, view="three_quarter", size=size,
                                               spp=max(4, cfg.spp // 4), point_radius=0.005))
            save_png(path, render.montage(imgs))

        name = f"scan_{kind}.png"
        image(img_dir, name, ("scan",), render_settings(scn, files=[f.name for f in files]), make, renders=True)
        figs.append(figure(img_dir, name, f"Scans of the {kind} data set, coloured by scanner head (a 60k-point sample of each)"))
    return kv_table(metrics["stages"]["scan"]["metrics"]) + "".join(figs)


def _section_register(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    sdir = run_dir / "stages" / "register"
    rep = read_json(sdir / "registrations.json")
    size = (scn.report.image_width, scn.report.image_height)
    out = [kv_table(metrics["stages"]["register"]["metrics"])]
    vmax = 0.03

    def make(path: Path) -> dict:
        from scape_core.io.files import load_npz
        from scape_core.io.mesh import load_mesh
        from scape_sim import render

        TV, TF = load_mesh(sdir / "template.ply")
        imgs = [render.render_mesh(TV, TF, view="front", size=size, spp=scn.report.spp)]
        meta = {"heat_example": None}
        if (sdir / "heat_example.npz").exists():
            ex = load_npz(sdir / "heat_example.npz")
            for view in ("front", "back"):
                imgs.append(render.render_mesh(ex["vertices"], ex["faces"], render.error_colors(ex["errors"], vmax),
                                               view=view, size=size, spp=scn.report.spp))
            meta["heat_example"] = str(ex["name"])
        save_png(path, render.montage(imgs))
        return meta

    ex_name = image(img_dir, "register.png", ("register",), render_settings(scn, vmax=vmax), make,
                    renders=True)["heat_example"]
    cap = "The template (from the template-pose scan, hole-filled and remeshed)"
    if ex_name is not None:
        cap += f"; the registration of {ex_name} coloured by correspondence error (0 to {vmax * 1000:.0f} mm), front and back"
    out.append(figure(img_dir, "register.png", cap))
    cols = ["scan", "converged", "distortion", "seconds", "corr_mean_mm", "corr_median_mm", "corr_p95_mm", "corr_within_10mm",
            "mesh_to_scan_mean_mm", "mesh_to_gt_mean_mm"]
    out.append("<h3>Per scan</h3>" + table(rep["scans"], cols, left=("scan",)))
    out.append(_register_parts_table(rep["scans"]))
    return "".join(out)


def _register_parts_table(scans: list[dict]) -> str:
    """Mean correspondence error of each GT part over each data set's scans (the template's own
    scan left out), when the body data set was registered too."""
    kinds = sorted({r.get("kind") for r in scans if r.get("scan") != "pose/pose_000" and r.get("kind")})
    if "body" not in kinds:
        return ""
    parts = list(dict.fromkeys(p for r in scans for p in r.get("corr_mean_mm_per_part", {})))
    rows = []
    for p in parts:
        row = {"part": p}
        for kind in kinds:
            vals = [r["corr_mean_mm_per_part"][p] for r in scans if r.get("kind") == kind
                    and r.get("scan") != "pose/pose_000" and p in r.get("corr_mean_mm_per_part", {})]
            row[f"{kind} mm"] = round(float(np.mean(vals)), 2) if vals else None
        rows.append(row)
    return ("<h3>Correspondence error per part (mean over each data set's scans, mm)</h3>"
            + table(rows, ["part"] + [f"{k} mm" for k in kinds], left=("part",)))


def _section_completion(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    sdir = run_dir / "stages" / "completion"
    rep = read_json(sdir / "completions.json")
    rows = rep["rows"]
    out = [kv_table(metrics["stages"]["completion"]["metrics"]),
           "<h3>Held-out people in held-out poses: per-vertex error against GT (mm)</h3>",
           "<p class='muted'>scape: full SCAPE completion; scape_mean_shape: SCAPE with the shape fixed to the mean; "
           "template_deform: the template deformed to the markers; poisson: screened Poisson reconstruction "
           "of the scan (distance from each GT vertex to its surface: no correspondence); nricp: the template "
           "registered to the scan with nricp_amberg. Seen/unseen: GT vertices within 15 mm of a scan "
           "sample or not. surface_mean_mm: every method's distance from each GT vertex to its surface "
           "(Poisson's own figure; for a mesh in correspondence at most its per-vertex error, the rest "
           "being vertices slid along the surface).</p>",
           table(rows, ["case", "input", "method", "mean_mm", "p95_mm", "seen_mean_mm", "unseen_mean_mm",
                        "surface_mean_mm", "seconds", "low_confidence"], left=("case", "input", "method"))]
    reg = sdir / "completions_registered.json"
    if rep.get("meshes", "ground_truth") != "registered" and reg.exists():
        out += ["<h3>The same cases, models learned from the registrations (against the GT carried to the "
                "template, mm)</h3>",
                table(read_json(reg)["rows"], ["case", "input", "method", "mean_mm", "p95_mm", "seen_mean_mm",
                                               "unseen_mean_mm", "surface_mean_mm", "seconds", "low_confidence"],
                      left=("case", "input", "method"))]
    rd = sdir / "renders"
    if rd.exists():
        files = sorted(rd.glob("*.png"))[:12]
        caps = [f.stem for f in files]
        if files:

            def make(path: Path) -> None:
                import imageio.v3 as iio

                from scape_sim import render

                imgs = [iio.imread(f)[..., :3] for f in files]
                h = min(i.shape[0] for i in imgs)
                w = min(i.shape[1] for i in imgs)
                save_png(path, render.montage([i[:h, :w] for i in imgs], cols=6))

            image(img_dir, "completion.png", ("completion",), {"files": caps}, make)
            out.append(figure(img_dir, "completion.png", "Completions and baselines coloured by error (0-30 mm): "
                              + ", ".join(caps)))
    return "".join(out)


def _section_animation(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    import shutil

    sdir = run_dir / "stages" / "animation"
    m = metrics["stages"]["animation"]["metrics"]
    motions = sorted({k.split(".")[0] for k in m if not k.startswith("registered.")})
    models = [("", "GT meshes")] + ([("registered.", "registrations")] if any(k.startswith("registered.") for k in m)
                                    else [])
    rows = [{"motion": mo, "models from": label, "frames": m.get(f"{p}{mo}.frames"),
             "SCAPE mean mm": m.get(f"{p}{mo}.scape_mean_mm"), "SCAPE p95 mm": m.get(f"{p}{mo}.scape_p95_mm"),
             "LBS mean mm": m.get(f"{p}{mo}.lbs_mean_mm"), "missing markers": m.get(f"{p}{mo}.missing_fraction"),
             "max jump / GT jump at dropouts": m.get(f"{p}{mo}.dropout_max_jump_ratio"),
             "frames/s": m.get(f"{p}{mo}.frames_per_second")} for mo in motions for p, label in models]
    if len(models) == 1:
        for r in rows:
            del r["models from"]
    out = ["<p class='muted'>A person in neither training set, captured with 52 simulated skin markers "
           "(noise, skin sliding, dropouts); SCAPE animated from the markers against linear blend skinning "
           "driven by the same markers.</p>", table(rows, list(rows[0]) if rows else None, left=("motion",))]
    for mo in motions:
        png = sdir / mo / "errors.png"
        if png.exists():
            image(img_dir, f"animation_{mo}.png", ("animation",), {"file": f"{mo}/errors.png"},
                  lambda path, png=png: shutil.copyfile(png, path) and None)
            out.append(figure(img_dir, f"animation_{mo}.png", f"{mo}: per-frame error over time, SCAPE and LBS"))
    return "".join(out)


def _section_pose_model(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    from scape_sim import render

    sdir = run_dir / "stages" / "pose_model"
    rep = read_json(sdir / "evaluation.json")
    he = rep["heldout_error"]
    labels = {"scape": "SCAPE", "rigid": "rigid parts (Q = I)", "lbs": "LBS, weights fitted to training poses",
              "lbs_oracle_t": "LBS given every part's true translation (more than a pose)"}
    rows = [{"method": labels.get(k, k), "mean mm": v["mean_mm"], "p95 mm": v["p95_mm"], "max mm": v["max_mm"]}
            for k, v in he.items()]
    tr = rep["train_error"]["scape"]
    rows.append({"method": "SCAPE on its training poses", "mean mm": tr["mean_mm"], "p95 mm": tr["p95_mm"],
                 "max mm": tr["max_mm"]})
    out = [kv_table(metrics["stages"]["pose_model"]["metrics"]),
           f"<h3>Held-out poses ({len(rep['heldout'])}): per-vertex error</h3>",
           table(rows, ["method", "mean mm", "p95 mm", "max mm"], left=("method",))]
    # per-part bars
    parts = list(he["scape"]["per_part_mean_mm"])

    def make_bars(path: Path) -> None:
        fig = render.agg_figure((10, 3.2))
        ax = fig.subplots()
        w = 0.27
        for j, k in enumerate(("scape", "lbs", "rigid")):
            if k in he:
                ax.bar(np.arange(len(parts)) + (j - 1) * w, [he[k]["per_part_mean_mm"][p] for p in parts], w,
                       label=labels[k].split(",")[0])
        ax.set_xticks(np.arange(len(parts)), parts, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel("mean error (mm)")
        ax.legend(fontsize=8)
        ax.set_yscale("log")
        fig.tight_layout()
        fig.savefig(path)

    image(img_dir, "pose_model_parts.png", ("pose_model",), {}, make_bars)
    out.append(figure(img_dir, "pose_model_parts.png", "Held-out mean error per GT part (log scale)"))
    # heat maps of one held-out pose
    size = (scn.report.image_width, scn.report.image_height)
    vmax = 0.03

    def make_heat(path: Path) -> dict:
        from scape_core.io.files import load_npz
        from scape_core.model.scape_model import ScapeModel
        from scape_sim.parts import vertex_parts
        from scape_sim.subjects import DatasetTruth

        ex = load_npz(sdir / "heldout_example.npz")
        model = ScapeModel.load(sdir / "pose_model.npz")
        F = model.faces
        imgs = [render.render_mesh(ex["target"], F, view="front", size=size, spp=scn.report.spp)]
        for k in ("scape", "rigid"):
            imgs.append(render.render_mesh(ex[f"{k}_vertices"], F, render.error_colors(ex[f"{k}_errors"], vmax),
                                           view="front", size=size, spp=scn.report.spp))
        # recovered parts vs GT parts on the template
        truth_path = run_dir / "stages" / "subjects" / "truth" / "pose.npz"
        X = model.template_vertices
        imgs.append(render.render_mesh(X, F, render.part_colors(vertex_parts(F, model.face_parts, len(X))),
                                       view="front", size=size, spp=scn.report.spp))
        if truth_path.exists():
            gt = DatasetTruth.load(truth_path)
            if len(gt.face_parts) == len(F):
                mapping = rep["skeleton"]["mapping"]
                from scape_sim.subjects import PARTS

                inv = {v: PARTS.index(k) for k, v in mapping.items() if v >= 0 and k in PARTS}
                recolored = np.array([inv.get(int(p), 99) for p in model.face_parts])
                imgs[-1] = render.render_mesh(X, F, render.part_colors(vertex_parts(F, recolored, len(X))),
                                              view="front", size=size, spp=scn.report.spp)
                imgs.append(render.render_mesh(X, F, render.part_colors(vertex_parts(F, gt.face_parts, len(X))),
                                               view="front", size=size, spp=scn.report.spp))
        save_png(path, render.montage(imgs))
        return {"example": str(ex["name"])}

    # the GT parts come from the subjects stage (when it ran in this folder)
    ex_name = image(img_dir, "pose_model_heatmaps.png", ("pose_model", "subjects"), render_settings(scn, vmax=vmax),
                    make_heat, renders=True)["example"]
    out.append(figure(img_dir, "pose_model_heatmaps.png",
                      f"Held-out pose {ex_name}: target; SCAPE and rigid-parts fits coloured by error "
                      f"(0 to {vmax * 1000:.0f} mm, turbo); recovered skeleton parts and the GT parts"))
    sk = rep["skeleton"]
    out.append("<h3>Skeleton agreement with the GT parts, per part</h3>" + table(
        [{"part": k, "share": round(v, 4)} for k, v in sk["per_part"].items()], ["part", "share"], left=("part",)))
    return "".join(out)


def _section_sweep(scn: Scenario, run_dir: Path, metrics: dict, img_dir: Path) -> str:
    from matplotlib.lines import Line2D

    from scape_sim.render import agg_figure
    from scape_sim.scenario import SweepConfig

    res = read_json(run_dir / "stages" / "sweep" / "results.json")
    cases = [{**c, "difficulty": c.get("difficulty") or SweepConfig.pose_difficulty(c["pose"])}
             for c in res["cases"]]
    levels = list(dict.fromkeys(c["level"] for c in cases))
    difficulties = list(dict.fromkeys(c["difficulty"] for c in cases))
    completed = any("mean_error_mm" in c for c in cases)
    marker_free = completed and not any(c.get("markers", True) for c in cases)
    #: a marker shape per pose difficulty (colour: the level)
    shapes = {"library": "s", "library mix": "o", "hard": "^"}

    def make(path: Path) -> None:
        fig = agg_figure((7.5, 4.0))
        ax = fig.subplots()
        colours = {lv: f"C{i % 10}" for i, lv in enumerate(levels)}
        for lv in levels:
            for d in difficulties:
                rows = [c for c in cases if c["level"] == lv and c["difficulty"] == d]
                if not rows:
                    continue
                x = [100 * c["missing"] for c in rows]
                y = [c["mean_error_mm"] for c in rows] if completed else [c["points"] / 1000 for c in rows]
                ax.scatter(x, y, s=30, c=colours[lv], marker=shapes.get(d, "D"), alpha=0.8,
                           edgecolors="black", linewidths=0.4)
        ax.set_xlabel("GT surface missing from the scan (%)")
        ax.set_ylabel(("marker-free completion" if marker_free else "completion") + " mean error (mm)"
                      if completed else "scan points (thousands)")
        handles = [Line2D([], [], ls="", marker="o", color=colours[lv], label=lv) for lv in levels]
        first = ax.legend(handles=handles, title="level", fontsize=7, title_fontsize=7, ncol=2, loc="upper left")
        if len(difficulties) > 1:   # the shapes, in a legend of their own
            ax.add_artist(first)
            ax.legend(handles=[Line2D([], [], ls="", marker=shapes.get(d, "D"), color="0.4", label=d)
                               for d in difficulties], title="pose", fontsize=7, title_fontsize=7,
                      loc="lower right")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(path)

    name = "sweep.png"
    image(img_dir, name, ("sweep",), {}, make)
    turned = len({c.get("heading_deg", 0.0) for c in cases}) > 1
    cols = ["level", "subject", "pose", "difficulty"] + (["heading_deg"] if turned else []) + ["missing", "points"] + (
        ["mean_error_mm", "p95_error_mm", "seen_mean_mm", "unseen_mean_mm"] if completed else [])
    how = " from the scan alone (no markers)" if marker_free else ""
    caption = (f"Completion error{how} against the missing surface, one point per case (colour: level; "
               f"shape: pose difficulty)" if completed else
               "Scan size against the missing surface, one point per case (no SCAPE model in this run: "
               "enable the shape_model stage to complete the scans)")
    return (kv_table(metrics["stages"]["sweep"]["metrics"]) + figure(img_dir, name, caption)
            + table([{k: c.get(k, "") for k in cols} for c in cases], cols, left=("level", "pose", "difficulty")))


#: stage name -> [(metric key, card label)] shown as headline cards at the top of the report.
HEADLINES: dict[str, list[tuple[str, str]]] = {
    "subjects": [("n_poses", "poses"), ("n_bodies", "bodies"), ("n_vertices", "vertices per mesh")],
    "scan": [("coverage_mean", "scan coverage (mean)"), ("seconds_per_scan", "s per scan")],
    "completion": [("markers.scape_mean_mm", "completion from markers mm"),
                   ("wbx+markers.scape_mean_mm", "completion WBX+markers mm")],
    "register": [("corr_mean_mm", "registration corr. error mm"), ("mesh_to_scan_mean_mm", "mesh-to-scan mm")],
    "pose_model": [("skeleton_agreement", "skeleton agreement"), ("heldout_scape_mean_mm", "held-out SCAPE mm"),
                   ("heldout_lbs_mean_mm", "held-out LBS mm")],
}


def headline(metrics: dict) -> dict:
    """The headline figures of a run, in stage order."""
    out = {}
    for name, st in metrics["stages"].items():
        for key, label in HEADLINES.get(name, []):
            if key in st["metrics"]:
                out[label] = st["metrics"][key]
    return out


#: stage name -> section renderer. Later stages register theirs here.
SECTIONS: dict[str, Callable[[Scenario, Path, dict, Path], str]] = {
    "subjects": _section_subjects,
    "scan": _section_scan,
    "pose_model": _section_pose_model,
    "register": _section_register,
    "completion": _section_completion,
    "animation": _section_animation,
    "sweep": _section_sweep,
}
TITLES: dict[str, str] = {"subjects": "Ground-truth people", "scan": "Virtual scans",
                          "pose_model": "Skeleton and pose deformation model", "sweep": "Sweep",
                          "register": "Template and non-rigid registration",
                          "completion": "Body-shape model and shape completion",
                          "animation": "Animation from motion capture"}


def _side_by_side(metrics: dict) -> str:
    """The models learned from registrations beside the oracle (metrics.json's registered_vs_oracle)."""
    rows = metrics.get("registered_vs_oracle")
    if not rows:
        return ""
    return ("<h3>Models learned from registrations beside the oracle</h3><p class='muted'>registered: learned "
            "from the register stage's meshes, scored against the GT carried through the dense correspondence; "
            "oracle: learned from the GT meshes; difference: registered - oracle.</p>"
            + table(rows, ["stage", "figure", "registered", "oracle", "difference"], left=("stage", "figure")))


def write_report(scn: Scenario, run_dir: Path, metrics: dict) -> Path:
    """Write ``run_dir/report.html`` (and its images) from the run's metrics and stage outputs."""
    run_dir = Path(run_dir)
    img_dir = run_dir / "report"
    img_dir.mkdir(parents=True, exist_ok=True)
    sections = []
    timing_rows = []
    with caching_images(img_dir, run_dir) as cache:
        for name, st in metrics["stages"].items():
            timing_rows.append({"stage": name, "seconds": st["seconds"], "peak memory MiB": st.get("peak_rss_mb", "")})
            fn = SECTIONS.get(name)
            try:
                body = fn(scn, run_dir, metrics, img_dir) if fn else kv_table(st["metrics"])
            except Exception as exc:  # a broken section must not lose the rest of the report
                log.exception("report section %s failed", name)
                body = (f"<p class='muted'>section failed: {esc(type(exc).__name__)}: {esc(exc)}</p>"
                        + kv_table(st["metrics"]))
            sections.append(f"<section id='{esc(name)}'><h2>{esc(TITLES.get(name, name))}</h2>{body}</section>")
    log.info("report: %d images made, %d reused", len(cache.made), len(cache.reused))
    versions = metrics.get("versions", {})
    cards = "".join(
        f"<div class='card'><div class='v'>{esc(fmt(v))}</div><div class='k'>{esc(k)}</div></div>"
        for k, v in headline(metrics).items()
    )
    summary = (
        "<section id='summary'><h2>Run</h2>"
        + (f"<div class='cards'>{cards}</div>" if cards else "")
        + kv_table({"scenario": scn.name, "file": scn.source, "seed": scn.seed})
        + _side_by_side(metrics)
        + "<h3>Stage timings</h3>" + table(timing_rows, ["stage", "seconds", "peak memory MiB"], left=("stage",))
        + "<p class='muted'>Peak memory: the run process's high-water mark when the stage finished "
          "(a cached stage shows the figure of the run that computed it).</p>"
        + "<details><summary>Software versions</summary>" + kv_table(versions) + "</details></section>"
    )
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{esc(scn.name)} - scape-testbed report</title><style>{CSS}</style></head><body>"
        f"<header><h1>scape-testbed: {esc(scn.name)}</h1><p>{esc(scn.description)}</p></header><main>"
        + summary + "".join(sections)
        + "<p class='muted'>Generated by scape-testbed. Figures: metrics.json beside this page.</p></main></body></html>\n"
    )
    path = run_dir / "report.html"
    if not path.is_file() or path.read_text(encoding="utf-8") != page:  # an unchanged page keeps its file
        atomic_write_text(path, page)
    return path
