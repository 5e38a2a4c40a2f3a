"""Benchmark: SCAPE shape completion from markers and partial scans vs the baselines.

    python -m benchmarks.bench_completion [--data DIR | --poses 70 --bodies 37] [--components 10]
        [--cases 3] [--out DIR] [--no-baselines] [--scenarios markers,kinect,kinect+markers,wbx,wbx+markers]
        [--model model.npz] [--settings '{"weights": {"scan": 0.3}}'] [--oracle-start] [--no-normals]

Learns the pose model from every pose of the data set (``--data``, else a generated one of
``--poses`` poses and ``--bodies`` people) and the shape model (``--components``) from every
body, then completes held-out people (phenotypes from an
independent seed) in held-out random poses (an independent pose seed) from

- ``markers``: the 52-marker mocap layout with 1 cm Gaussian noise per axis;
- ``kinect`` / ``wbx``: a kinect_v1_front (single front depth image) / cyberware_wbx scan with the
  rig's default noise and occlusion, without markers (automatic initialisation);
- ``kinect+markers`` / ``wbx+markers``: the same scans plus the noisy markers.

For each it prints per-vertex error mean / p95 overall and on the GT vertices the scan saw and
did not see, side by side with the baselines (screened Poisson, nricp_amberg template, SCAPE
with the mean shape; for markers the template deformed to the markers), with ratios to SCAPE,
and the completion time. The ``surf`` column is every method's GT-vertex -> surface distance (the
figure Poisson is measured by; for a mesh in correspondence at most its per-vertex error).
``--check-sets hard|population`` also completes the varied world's dev and sealed check sets
(:mod:`scape_sim.checkset`, :mod:`benchmarks.bench_checkset`) marker-free with the same model and
settings and prints them side by side (tune on dev, report check). ``--oracle-start`` adds the ablation ``scape_from_truth``: the fit started from the model fitted to
the GT mesh (the error a perfect pose search would leave), and both fits' objective on one footing
(:func:`scape_core.completion.completion_objective`): per case it says whether the objective scores
the fit from the truth lower (the search missed a better optimum) or not (the objective itself
prefers the found fit), and counts the cases at the end. ``--no-normals`` drops the scanner's normals
(a user's bare point cloud): they are estimated and oriented from the points
(:mod:`scape_core.geometry.normals`). Writes ``report.json`` and error renders
(PNG) under ``--out``.

Caches (:mod:`benchmarks.cache`, under ``$SCAPE_BENCH_CACHE``, default /tmp/scape_bench_cache):
the generated data set is kept in ``data-DIGEST``, keyed on poses, bodies, seed (0), tissue (1),
stance jitter (5 deg) and the package and anny versions; the learned model is stored in
``model-DIGEST`` (for ``benchmarks.bench_animation`` and ``bench_completion_step``), keyed on the
data set's key, ``--components`` and the learning settings; this benchmark itself always learns
(it reports the learning) and writes ``model.npz`` under ``--out``. A data set named with
``--data`` is used as given and its model is not cached. ``--no-cache`` generates the data set
afresh in a temporary folder and stores nothing.

Targets (issue 6): kinect < 10 mm, WBX < 5 mm, markers < 12 mm mean; SCAPE beats every baseline;
< 10 s per scan completion on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks import cache

SCENARIOS = ("markers", "kinect", "kinect+markers", "wbx", "wbx+markers")
#: the generated training data and shape space by default: the seed's sizes (70 poses of one
#: person; 37 people, 10 components). ``--bodies 120 --components 40`` completes marker-free scans
#: better at 1.3-1.7 x the time (docs/completion.md, "Training-set size")
DEFAULT_POSES, DEFAULT_BODIES, DEFAULT_COMPONENTS = 70, 37, 10
#: the pose candidates the marker-free initialisation searches (learn_models)
POSE_CANDIDATES = 24
RIGS = {"kinect": "kinect_v1_front", "wbx": "cyberware_wbx"}


def _dataset(arg: str | None, poses: int = DEFAULT_POSES, bodies: int = DEFAULT_BODIES,
             fresh: bool = False) -> Path:
    """The data set the models are learned from: ``--data`` when given, else the generated one of
    ``poses`` poses and ``bodies`` bodies (seed 0, tissue 1, stance jitter 5 deg) from the keyed
    cache (:func:`benchmarks.cache.dataset`: reused only when made with exactly these settings and
    versions), or made afresh in a temporary folder with ``fresh`` (``--no-cache``)."""
    if arg:
        return Path(arg)
    return cache.dataset(poses, bodies, fresh=fresh)


def model_key(data: Path, components: int) -> dict | None:
    """The settings a model learned by :func:`learn_models` from ``data`` is cached under: the data
    set's own cache key, ``components``, the pose-learning settings and the pose candidates;
    None for a data set that is not a cache entry (``--data``: what made it is unknown)."""
    from dataclasses import asdict

    from scape_core.model.scape_model import PoseLearningSettings

    dkey = cache.key_of(data)
    if dkey is None or dkey["kind"] != "data":
        return None
    return {"learner": "benchmarks.bench_completion.learn_models", "data": dkey, "components": int(components),
            "pose_learning": asdict(PoseLearningSettings()), "pose_candidates": POSE_CANDIDATES,
            "marker_map": "scape_sim.mocap.MARKER_NAMES"}


def store_model(model_file: Path, data: Path, components: int) -> None:
    """Copy a model file just learned by :func:`learn_models` from a cached data set into the model
    cache (no-op for ``--data``, or when that entry exists), for the benchmarks that reuse it
    (:func:`trained_model`)."""
    import shutil

    settings = model_key(data, components)
    if settings is not None:
        cache.cached("model", settings, lambda d: shutil.copyfile(model_file, d / "model.npz"), announce=False)


def trained_model(data: Path, components: int, fresh: bool = False):
    """(model, learned): the model :func:`learn_models` makes from ``data``, from the keyed model
    cache (``model-DIGEST/model.npz``, :func:`model_key`) when ``data`` is a cache entry, else
    (``--data`` or ``fresh``) learned here; ``learned`` says whether it was learned in this call."""
    from scape_core.model.scape_model import ScapeModel

    settings = None if fresh else model_key(data, components)
    if settings is None:
        return learn_models(data, components)[0], True
    learned = []

    def build(folder: Path) -> None:
        model = learn_models(data, components)[0]
        model.save(folder / "model.npz")
        learned.append(model)

    folder = cache.cached("model", settings, build)
    return (learned[0], True) if learned else (ScapeModel.load(folder / "model.npz"), False)


def _retry_note(tries: list | None) -> str:
    """' (retried: runner-up 1, try 2, replaced the first fit)' for a completion retried from
    other starts (``CompletionSettings.retry_runners_up``, ``retry_search_from_fit``,
    ``retry_search_rounds``), '' when it was not retried."""
    if not tries:
        return ""
    won = [t["start"] for t in tries if t["accepted"]]
    return (f" (retried: {won[0]}, try {len(tries)}, replaced the first fit)" if won
            else f" (retried: none of {len(tries)} other starts explained the scan better)")


def add_training_args(ap: argparse.ArgumentParser) -> None:
    """``--components``, ``--poses`` and ``--bodies``: the shape space and the size of the generated
    data set the models are learned from (used with :func:`_dataset` and :func:`learn_models`)."""
    ap.add_argument("--components", type=int, default=DEFAULT_COMPONENTS,
                    help=f"PCA components of the shape space (default {DEFAULT_COMPONENTS})")
    ap.add_argument("--poses", type=int, default=DEFAULT_POSES,
                    help=f"poses of the generated pose data set (default {DEFAULT_POSES})")
    ap.add_argument("--bodies", type=int, default=DEFAULT_BODIES,
                    help=f"people of the generated body data set (default {DEFAULT_BODIES})")


def learn_models(data: Path, components: int):
    """Pose model (all poses), shape model (all bodies), the mocap marker map and pose candidates."""
    from scape_core.completion.init import select_pose_candidates
    from scape_core.completion.marker_map import with_marker_map
    from scape_core.model.scape_model import learn_pose_model
    from scape_core.model.registered_meshes import load_registered_meshes
    from scape_core.model.shape_model import learn_shape_model
    from scape_core.model.skeleton import part_motions
    from scape_sim.mocap import MARKER_NAMES, marker_vertices

    t0 = time.perf_counter()
    X, F, Ys, _ = load_registered_meshes(data / "pose")
    pm = learn_pose_model(X, F, Ys)
    t1 = time.perf_counter()
    _, _, B, _ = load_registered_meshes(data / "body", template=data / "pose" / "pose_000.ply")
    model, stats = learn_shape_model(pm, X, F, B[1:], components)
    t2 = time.perf_counter()
    mm = {n: int(i) for n, i in zip(MARKER_NAMES, marker_vertices())}
    model = with_marker_map(model, mm)
    R, _ = part_motions(X, Ys, F, model.face_parts, model.n_parts)
    pc = select_pose_candidates(model, model.skeleton.joint_twists(R), POSE_CANDIDATES)
    model = replace(model, pose_candidates=pc)
    return model, stats, mm, {"pose_model_s": t1 - t0, "shape_model_s": t2 - t1}


def _nanmean(values: list) -> float:
    """Mean of the finite values; NaN (no warning) when there are none (markers: no seen/unseen)."""
    v = np.asarray([np.nan if x is None else x for x in values], np.float64)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--cases", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1234)
    add_training_args(ap)
    ap.add_argument("--out", default="/tmp/scape_completion_bench")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--no-render", action="store_true")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--model", default=None, help="Use this model file (with shape model and marker map) instead of learning.")
    ap.add_argument("--settings", default="{}", help='JSON overrides of CompletionSettings groups, e.g. \'{"weights": {"scan": 0.3}}\'')
    ap.add_argument("--no-normals", action="store_true",
                    help="Drop the scanner's normals (a bare point cloud): every method estimates them from the points.")
    ap.add_argument("--check-sets", default=None, choices=("hard", "population"),
                    help="Also complete the varied world's dev and sealed check sets of this kind (marker-free, "
                         "kinect and wbx; benchmarks.bench_checkset) with the same model and settings.")
    ap.add_argument("--oracle-start", action="store_true",
                    help="Also run the fit from the truth (the model fitted to the GT mesh): the fit's own floor.")
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)
    from scape_core.completion.settings import CompletionSettings

    try:
        settings = CompletionSettings.from_dict(json.loads(args.settings), where="--settings")
    except ValueError as e:          # JSON errors and InputError (a ValueError) name what is wrong
        raise SystemExit(f"error: --settings: {e} (expected a JSON object of CompletionSettings groups)")

    from scape_core.model.scape_model import ScapeModel
    from scape_sim.evaluate.completion import make_heldout_cases, noisy_markers, run_case
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import PARTS, body_model

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scen = [s for s in args.scenarios.split(",") if s]
    if args.model:
        model = ScapeModel.load(args.model)
        from scape_core.completion.marker_map import marker_map_from_model

        mm, stats, learn_s = marker_map_from_model(model), None, {}
    else:
        data = _dataset(args.data, args.poses, args.bodies, fresh=args.no_cache)
        model, stats, mm, learn_s = learn_models(data, args.components)
        model.save(out / "model.npz")
        if not args.no_cache:
            store_model(out / "model.npz", data, args.components)
    bm = body_model()
    F, gt_parts = bm.faces, bm.face_parts
    if stats is not None:
        print(f"shape model: {stats.n_components} components from {stats.n_instances} people explain "
              f"{100 * stats.cumulative_explained[-1]:.1f} % of the variance "
              f"(per component: {', '.join(f'{100 * v:.1f}' for v in stats.variance_explained)} %); "
              f"re-synthesis from own coefficients {stats.pca_error_mm.mean():.2f} mm; learning {learn_s}")
    if args.cases < 0:
        raise SystemExit(f"error: --cases: expected a count >= 0, got {args.cases}")
    if args.cases == 0:                       # learn (or load) the model only
        print("--cases 0: no completion run" + ("" if args.model else f"; wrote {out / 'model.npz'}"))
        return {"cases": [], "learning": learn_s, "shape": None if stats is None else stats.to_dict()}
    cases = make_heldout_cases(args.cases, seed=args.seed)
    names = sorted(mm)   # the noise draw must not depend on the map's order (a loaded model's is sorted)
    ids = np.array([mm[n] for n in names])
    rows: list[dict] = []
    verdicts: dict[str, list[bool]] = {}      # per scenario: does the objective prefer the fit from the truth?
    report: dict = {"cases": [], "learning": learn_s, "settings": settings.to_dict(),
                    "shape": None if stats is None else stats.to_dict(),
                    "training": {"model": args.model} if args.model else {
                        "data": str(data), "poses": args.poses if args.data is None else None,
                        "bodies": args.bodies if args.data is None else None, "components": args.components}}
    for ci, case in enumerate(cases):
        V = case["vertices"]
        Z = noisy_markers(V, names, ids, 0.01, np.random.default_rng(args.seed + 100 + ci))
        scans = {}
        for sc in scen:
            rig_key = sc.split("+")[0]
            if rig_key in RIGS and rig_key not in scans:
                scans[rig_key] = scan_mesh(V, F, load_rig(RIGS[rig_key]), seed=ci, compute_coverage=False)
        for sc in scen:
            rig_key = sc.split("+")[0]
            use_markers = sc == "markers" or sc.endswith("+markers")
            scan, truth = scans.get(rig_key, (None, None))
            t = time.perf_counter()
            res = run_case(model, V, F, gt_parts, markers=Z if use_markers else None, marker_map=mm,
                           scan=scan, truth=truth, part_names=list(PARTS), baselines=not args.no_baselines,
                           settings=settings, oracle_start=args.oracle_start, scan_normals=not args.no_normals,
                           render_dir=None if args.no_render else out / "renders", tag=f"{case['name']}_{sc}")
            comp = res.pop("_completion")
            entry = {"case": case["name"], "pose": case["pose_name"], "scenario": sc,
                     "wall_s": time.perf_counter() - t, "warnings": comp.warnings,
                     "iterations": comp.diagnostics["iterations"], "retries": comp.diagnostics.get("retries"),
                     "low_confidence": comp.low_confidence,
                     "free_space_area_fraction": comp.diagnostics.get("model_free_space_area_fraction"),
                     "methods": {}}
            for meth, r in res.items():
                met = r["metrics"]
                entry["methods"][meth] = {"metrics": met, "seconds": r["seconds"],
                                          **({"objective": r["objective"]} if "objective" in r else {})}
                rows.append({"case": case["name"], "scenario": sc, "method": meth, "mean": met.get("mean_mm"),
                             "p95": met.get("p95_mm"), "seen": met.get("seen", {}).get("mean_mm", float("nan")),
                             "unseen": met.get("unseen", {}).get("mean_mm", float("nan")),
                             "surf": met.get("surface", {}).get("mean_mm", float("nan")), "s": r["seconds"]})
            report["cases"].append(entry)
            sm = res["scape"]["metrics"]
            orc = ""
            if "scape_from_truth" in res:
                o_f, o_t = res["scape"]["objective"]["total"], res["scape_from_truth"]["objective"]["total"]
                verdicts.setdefault(sc, []).append(o_t < o_f)
                orc = (f" (from the truth {res['scape_from_truth']['metrics']['mean_mm']:.1f}; objective "
                       f"{1e3 * o_f:.1f} vs {1e3 * o_t:.1f} 1e-3 m^2 from the truth: "
                       + ("the search missed a lower optimum)" if o_t < o_f else "the objective prefers the found fit)"))
            print(f"{case['name']} {case['pose_name']:>10} {sc:>15}: SCAPE mean {sm['mean_mm']:.1f} p95 {sm['p95_mm']:.1f} "
                  f"surface {sm['surface']['mean_mm']:.1f} mm{orc} "
                  f"in {res['scape']['seconds']:.2f} s" + _retry_note(comp.diagnostics.get("retries"))
                  + (f"  [{'; '.join(comp.warnings)}]" if comp.warnings else ""),
                  flush=True)

    # summary table: mean over cases
    print("\nmean over %d held-out cases (mm; ratio = method / SCAPE mean error)" % len(cases))
    print(f"{'scenario':>15} {'method':>17} {'mean':>7} {'p95':>7} {'seen':>7} {'unseen':>7} {'surf':>7} {'ratio':>6} {'time s':>7}")
    summary = {}
    for sc in scen:
        meths = sorted({r["method"] for r in rows if r["scenario"] == sc},
                       key=lambda m: (m != "scape", m != "scape_from_truth", m))
        base = np.mean([r["mean"] for r in rows if r["scenario"] == sc and r["method"] == "scape"])
        for meth in meths:
            rr = [r for r in rows if r["scenario"] == sc and r["method"] == meth]
            agg = {k: _nanmean([r[k] for r in rr]) for k in ("mean", "p95", "seen", "unseen", "surf", "s")}
            summary.setdefault(sc, {})[meth] = agg
            print(f"{sc:>15} {meth:>17} {agg['mean']:7.1f} {agg['p95']:7.1f} {agg['seen']:7.1f} {agg['unseen']:7.1f} "
                  f"{agg['surf']:7.1f} {agg['mean'] / base:6.2f} {agg['s']:7.2f}")
    for sc, v in verdicts.items():
        print(f"{sc:>15}: the objective (every scan point, 2 cm cap) scores the fit from the truth lower in "
              f"{sum(v)} of {len(v)} cases (a search miss); in the rest it prefers the found fit")
    if args.check_sets:
        from benchmarks import bench_checkset as bc

        with_poisson = args.check_sets == "population"
        scanned = {sc.split("+")[0] for sc in scen}          # the rigs this run scans, else both
        rigs = [r for r in bc.RIGS if r in scanned] or list(bc.RIGS)
        crow = []
        for split, n in (("dev", 3), ("check", 12)):
            crow += bc.run_set(model, bc.check_set(args.check_sets, split, n, fresh=args.no_cache), rigs, settings,
                               with_poisson)
        report["check_sets"] = {"kind": args.check_sets, "rows": crow, "summary": bc.summarise(crow, with_poisson)}
        print(f"\nvaried world ({args.check_sets}), marker-free: dev (tuning) beside check (sealed)")
        for k, v in report["check_sets"]["summary"].items():
            print(f"{k:>14}: mean {v['mean_of_means_mm']:.1f} median {v['median_case_mm']:.1f} mm over {v['cases']} cases; "
                  f"over 50 mm unflagged {v['over_50_unflagged']} of {v['over_50']}; flagged under 20 mm "
                  f"{v['flagged_under_20']} of {v['flagged']}")
    report["summary"] = summary
    report["objective_prefers_truth"] = {sc: [bool(x) for x in v] for sc, v in verdicts.items()}
    (out / "report.json").write_text(json.dumps(report, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    print(f"\nwrote {out / 'report.json'} and renders under {out / 'renders'}")
    return report


if __name__ == "__main__":
    main()
