"""Registration benchmark: ours (hand markers + Correlated Correspondence + ARAP non-rigid ICP),
ours without CC, and trimesh.registration.nricp_amberg, on the same template, markers and scans,
in the same run. Prints one table per scanner condition and the targets of ISSUE 4.

    python -m benchmarks.bench_registration [--data DIR]
        [--scans 1,2,5,8,10,12,15,18,23,30,40,50] [--conditions noise_free,default] [--no-amberg]
        [--vertices 12500] [--template-cache DIR] [--no-cache]
        [--config '{"arap": {"rest_shape": "level"}}'] [--oracle-start] [--scaling]

The default scans are 12 of the 70 poses: the scripted extremes (arms raised, arms up, akimbo,
flexing, knees bent, lunge, leg lifted, bend back, head turn) and three random poses.
``--scaling`` adds a table of ours on the first of them against the scan's point count and the
template's vertex count (templates of other sizes come from the same keyed cache).

The data set: ``--data`` (a ``scape subjects`` folder, used as given), else the default
generated one that ``benchmarks.bench_completion`` also learns from (70 poses -- more when
``--scans`` asks for them --, 37 bodies, seed 0, tissue 1, stance jitter 5 deg) from the keyed
cache (:mod:`benchmarks.cache`, under ``$SCAPE_BENCH_CACHE``, default /tmp/scape_bench_cache:
``data-DIGEST``, keyed on those settings and the package and anny versions).

The template is built from the WBX scan of pose_000 (screened Poisson at depth 9 + decimation to
``--vertices``, 12.5k) and prepared once (scape_core.registration.PreparedTemplate) for every
registration of the run. It is cached in ``template-DIGEST/template.ply`` under
``--template-cache`` (default the same cache root), keyed on the scan it came from (a digest of
pose_000's vertices and faces, the rig's name and settings, the scan seed), ``--vertices``, the
Poisson depth and screening weight and the package version: a template made from another mesh or
with other settings is never reused. ``--no-cache`` builds both afresh in a temporary folder.

Errors are per-vertex correspondence errors against the dense GT correspondence
(scape_sim.evaluate.registration). ``--config`` / ``--cc-config`` take JSON nested
like the configs' groups (and like ``scape register``'s TOML tables), validated the same way.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import cache


def parse_args(argv=None) -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None, help="A `scape subjects` folder (default: the generated data set, "
                                                 "from the keyed cache; see the module docstring)")
    ap.add_argument("--scans", default="1,2,5,8,10,12,15,18,23,30,40,50")
    ap.add_argument("--conditions", default="noise_free,default")
    ap.add_argument("--no-amberg", action="store_true")
    ap.add_argument("--amberg-points", type=int, default=60000, help="scan subsample given to nricp_amberg")
    ap.add_argument("--template-cache", default=None,
                    help=f"folder of the keyed template cache (default ${cache.ENV}, else {cache.DEFAULT_ROOT})")
    ap.add_argument("--vertices", type=int, default=12500)
    cache.add_cache_arg(ap)
    ap.add_argument("--json", default=None)
    ap.add_argument("--config", default="{}", help="JSON overrides of RegistrationConfig by group, e.g. "
                                                   "'{\"passes\": {\"refine_passes\": 4}}' (lists for tuples)")
    ap.add_argument("--cc-config", default="{}", help="JSON overrides of CCConfig by group, e.g. "
                                                      "'{\"sampling\": {\"n_nodes\": 150}}'")
    ap.add_argument("--no-baseline-no-cc", action="store_true", help="skip the 'ours without CC' row")
    ap.add_argument("--oracle-start", action="store_true",
                    help="add 'ours_from_truth': the same passes (clicks only) started from the truth carried to "
                         "the template, a diagnosis of how far the objective's own minimum lies from the truth")
    ap.add_argument("--scaling", action="store_true",
                    help="add the scaling table: ours on the first of --scans (WBX noise, 1 cm clicks) against "
                         "the scan's points (1/4, 1/2, all) and the template's vertices (--vertices, 1/2 and 1/4 of it)")
    ap.add_argument("--landmarks", default=None,
                    help="comma-separated landmarks a person clicks (4-10; default scape_sim.markers.DEFAULT_MARKERS)")
    return ap, ap.parse_args(argv)


@dataclass(frozen=True)
class Bench:
    """What every row of the run shares: the options, the settings, the data set's truth, the
    template (prepared once) and its dense GT correspondence (face (n,), bary (n, 3))."""

    a: argparse.Namespace
    cfg: Any
    cccfg: Any
    data: Path
    truth: Any
    gtV0: np.ndarray
    gtF: np.ndarray
    TV: np.ndarray
    TF: np.ndarray
    prepared: Any
    face: np.ndarray
    bary: np.ndarray
    names: tuple[str, ...]


#: the template's Poisson octree depth and screening weight (build_template's defaults, fixed here
#: so that they are part of the template cache's key)
TEMPLATE_DEPTH, TEMPLATE_POINT_WEIGHT = 9, 4.0
TEMPLATE_SCAN_SEED = 0


def template_key(a: argparse.Namespace, rig, gtV0: np.ndarray, gtF: np.ndarray) -> dict:
    """What makes the template: the scan (pose_000's mesh by content, the rig, the seed) and the
    reconstruction settings (``--vertices``, depth, screening weight)."""
    h = hashlib.blake2b(digest_size=16)
    for arr, dtype in ((gtV0, np.float64), (gtF, np.int64)):
        arr = np.ascontiguousarray(arr, dtype)
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())
    return {"builder": "scape_core.registration.template.build_template",
            "scan": {"mesh": "pose/pose_000.ply", "mesh_digest": h.hexdigest(), "n_vertices": int(len(gtV0)),
                     "rig": rig.name, "rig_digest": cache.digest(rig.to_dict()), "seed": TEMPLATE_SCAN_SEED},
            "vertices": int(a.vertices), "depth": TEMPLATE_DEPTH, "point_weight": TEMPLATE_POINT_WEIGHT}


def load_template(a: argparse.Namespace, rig, gtV0: np.ndarray, gtF: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """The template from the keyed cache (:func:`template_key`), else built from the WBX scan of
    pose_000 and cached (``--no-cache``: built in a temporary folder)."""
    from scape_core.io.mesh import load_mesh, save_ply
    from scape_core.registration.template import build_template
    from scape_sim.scanner import scan_mesh

    root = Path(a.template_cache) if a.template_cache else None
    if root is not None and root.exists() and not root.is_dir():
        raise SystemExit(f"error: --template-cache {root}: names the cache folder now, not a mesh file")
    built = {}

    def build(folder: Path) -> None:
        s0, _ = scan_mesh(gtV0, gtF, rig, seed=TEMPLATE_SCAN_SEED, compute_coverage=False)
        t0 = time.perf_counter()
        tr = build_template(s0.points, s0.normals, a.vertices, depth=TEMPLATE_DEPTH, point_weight=TEMPLATE_POINT_WEIGHT)
        built.update(tr.diagnostics, build_s=time.perf_counter() - t0)
        save_ply(folder / "template.ply", tr.vertices, tr.faces)

    folder = cache.cached("template", template_key(a, rig, gtV0, gtF), build, root, fresh=a.no_cache)
    TV, TF = load_mesh(folder / "template.ply")
    return TV, TF, built or {"cached": str(folder)}


def scan_row(b: Bench, k: int, rig, click: float, tmk: dict) -> dict:
    """Every method of the run on pose k scanned by ``rig``, clicks with noise ``click`` (m)."""
    import trimesh

    from scape_core.io.mesh import load_mesh
    from scape_core.registration.nonrigid import register, registration_distortion
    from scape_core.registration.pipeline import refine, register_scan
    from scape_core.registration.prepared import bind_markers
    from scape_sim import markers as SM
    from scape_sim.evaluate import registration as EV
    from scape_sim.scanner import scan_mesh
    from scape_sim.subjects import PARTS

    a, cfg, TV, TF, face, bary, gtF = b.a, b.cfg, b.TV, b.TF, b.face, b.bary, b.gtF
    gtV, _ = load_mesh(b.data / "pose" / f"pose_{k:03d}.ply")
    scan, _ = scan_mesh(gtV, gtF, rig, seed=k, compute_coverage=False)
    smk = SM.markers_for_scan(scan.points, b.truth, gtV, names=b.names, click_noise=click, seed=k)
    # the truth's own stretch against the template pose (its topology): how far from an
    # isometry the skin really moved (docs/registration.md, "Flagging a misregistration")
    row = {"scan": f"pose_{k:03d}", "pose": b.truth.pose_names[k],
           "gt_distortion": registration_distortion(gtV, b.gtV0, gtF)[0]}
    # ours, full
    t0 = time.perf_counter()
    res, cc = register_scan(TV, TF, scan.points, scan.normals, tmk, smk, use_cc=True, config=cfg, cc_config=b.cccfg,
                            template=b.prepared)
    t_ours = time.perf_counter() - t0
    m = EV.evaluate_registration(res.vertices, TF, face, bary, gtV, gtF, scan.points, scan.normals, b.truth.face_parts, PARTS)
    mc = EV.evaluate_cc(cc, face, bary, gtV, gtF)
    row["ours"] = {**m, **mc, "time_s": t_ours, "converged": res.converged, "distortion": res.distortion}
    # ours, hand markers only
    if not a.no_baseline_no_cc:
        t0 = time.perf_counter()
        res2, _ = register_scan(TV, TF, scan.points, scan.normals, tmk, smk, use_cc=False, config=cfg,
                                template=b.prepared)
        t2 = time.perf_counter() - t0
        m2 = EV.evaluate_registration(res2.vertices, TF, face, bary, gtV, gtF, scan.points, scan.normals)
        row["ours_no_cc"] = {**m2, "time_s": t2, "converged": res2.converged}
    hand = bind_markers(TV, TF, tmk, smk, template=b.prepared)   # the clicks, for the oracle row and nricp_amberg
    if a.oracle_start:
        # truth only (a diagnosis): start at the GT carried to the template, run the first pass
        # and the refining passes with the clicks, and see where the objective takes it
        X = np.einsum("nk,nkd->nd", bary, gtV[gtF[face]])
        one = cfg.updated("passes", refine_passes=0, stiff_passes=0)
        t0 = time.perf_counter()
        first = register(TV, TF, scan.points, scan.normals, hand, one, initial_vertices=X, template=b.prepared)
        X = refine(TV, TF, scan.points, scan.normals, hand, cfg, first, template=b.prepared).vertices
        to = time.perf_counter() - t0
        mo = EV.evaluate_registration(X, TF, face, bary, gtV, gtF, scan.points, scan.normals)
        row["ours_from_truth"] = {**mo, "time_s": to}
    if not a.no_amberg:
        rng = np.random.default_rng(k)
        sub = rng.choice(len(scan.points), size=min(a.amberg_points, len(scan.points)), replace=False)
        t0 = time.perf_counter()
        Vb = trimesh.registration.nricp_amberg(
            trimesh.Trimesh(TV, TF, process=False), trimesh.PointCloud(scan.points[sub]),
            source_landmarks=(hand.faces, hand.bary), target_positions=hand.targets,
            distance_threshold=0.05, use_faces=False)
        tb = time.perf_counter() - t0
        mb = EV.evaluate_registration(np.asarray(Vb), TF, face, bary, gtV, gtF, scan.points, scan.normals)
        row["amberg"] = {**mb, "time_s": tb}
    return row


def row_line(row: dict) -> str:
    """One printed line per scan: each method's correspondence error, mesh-to-scan, time; the
    distortion and the CC markers."""
    line = f"  {row['scan']} {row['pose']:<16}"
    for meth in ("ours", "ours_no_cc", "ours_from_truth", "amberg"):
        if meth in row:
            r = row[meth]
            line += (f" | {meth}: corr {r['corr_mean_mm']:.1f}/{r['corr_median_mm']:.1f}/{r['corr_p95_mm']:.1f} mm"
                     f" m2s {r['mesh_to_scan_mean_mm']:.2f} t {r['time_s']:.1f}s")
    line += f" | distortion {row['ours']['distortion']:.3f} (truth {row['gt_distortion']:.3f})"
    line += (f" | CC {row['ours']['cc_markers']} med {row['ours']['cc_median_mm']:.1f} p95 "
             f"{row['ours']['cc_p95_mm']:.1f} out {row['ours']['cc_outlier_rate']:.2f}")
    return line


def method_table(rows: list[dict]) -> dict:
    """Prints the per-method means over the scans; returns them (method -> key -> mean)."""
    hdr = f"{'method':<16}{'corr mean':>10}{'median':>8}{'p95':>8}{'<5mm':>7}{'<10mm':>7}{'m2scan':>8}{'scan2m':>8}{'m2gt':>8}{'time s':>8}"
    print(hdr)
    summ = {}
    for meth in ("ours", "ours_no_cc", "ours_from_truth", "amberg"):
        rr = [r[meth] for r in rows if meth in r]
        if not rr:
            continue
        mean = lambda key: float(np.mean([r[key] for r in rr]))  # noqa: E731
        summ[meth] = {k: mean(k) for k in ("corr_mean_mm", "corr_median_mm", "corr_p95_mm", "corr_within_5mm",
                                            "corr_within_10mm", "mesh_to_scan_mean_mm", "scan_to_mesh_mean_mm",
                                            "mesh_to_gt_mean_mm", "time_s")}
        s = summ[meth]
        print(f"{meth:<16}{s['corr_mean_mm']:>10.2f}{s['corr_median_mm']:>8.2f}{s['corr_p95_mm']:>8.2f}"
              f"{s['corr_within_5mm']:>7.2f}{s['corr_within_10mm']:>7.2f}{s['mesh_to_scan_mean_mm']:>8.2f}"
              f"{s['scan_to_mesh_mean_mm']:>8.2f}{s['mesh_to_gt_mean_mm']:>8.2f}{s['time_s']:>8.1f}")
    return summ


def summarise(cond: str, click: float, rows: list[dict], n_template: int) -> dict:
    """Prints a condition's tables, CC figures, flagged fits, per-part errors, the oracle
    diagnosis and the targets; returns the summary for the JSON."""
    print(f"\n== {cond} (click noise {click * 1000:.0f} mm), {len(rows)} scans, template {n_template} vertices ==")
    summ = method_table(rows)
    cc_rows = [r["ours"] for r in rows]
    print(f"CC markers: {np.mean([r['cc_markers'] for r in cc_rows]):.0f} per scan, median "
          f"{np.mean([r['cc_median_mm'] for r in cc_rows]):.1f} mm, p95 {np.mean([r['cc_p95_mm'] for r in cc_rows]):.1f} mm, "
          f"outlier rate (>30 mm) {np.mean([r['cc_outlier_rate'] for r in cc_rows]):.2f}")
    flagged = [r for r in rows if not r["ours"]["converged"]]
    print(f"ours, flagged unconverged: {len(flagged)} of {len(rows)}"
          + "".join(f"; {r['scan']} {r['pose']} distortion {r['ours']['distortion']:.3f}, corr "
                    f"{r['ours']['corr_mean_mm']:.1f} mm" for r in flagged)
          + f" (largest distortion kept: {max([r['ours']['distortion'] for r in rows if r['ours']['converged']], default=float('nan')):.3f})")
    per_part = {p: float(np.mean([r["ours"]["corr_mean_mm_per_part"][p] for r in rows]))
                for p in rows[0]["ours"]["corr_mean_mm_per_part"]}
    print("ours, per part (mean over the scans, mm): "
          + ", ".join(f"{p} {v:.1f}" for p, v in sorted(per_part.items(), key=lambda kv: -kv[1])))
    # diagnosis (truth only): how much of the error is whole parts placed rigidly wrong / twisted
    rig = np.mean([r["corr_mean_mm_part_rigid"] for r in cc_rows])
    unt = np.mean([r["corr_mean_mm_part_untwisted"] for r in cc_rows])
    tw = {p: float(np.mean([r["part_twist_deg"].get(p, 0.0) for r in cc_rows])) for p in cc_rows[0]["part_twist_deg"]}
    worst = sorted(tw.items(), key=lambda kv: -kv[1])[:5]
    print(f"ours, oracle diagnosis: every GT part moved rigidly onto its truth {rig:.1f} mm; only each "
          f"part's twist about its long axis undone {unt:.1f} mm; mean |twist| "
          + ", ".join(f"{p} {v:.0f}" for p, v in worst) + " deg")
    summ["ours"].update({"corr_mean_mm_per_part": per_part, "corr_mean_mm_part_rigid": float(rig), "corr_mean_mm_part_untwisted": float(unt),
                         "part_twist_deg": tw})
    tgt = 5.0 if cond == "noise_free" else 8.0
    o = summ["ours"]
    print(f"targets: corr mean < {tgt:.0f} mm: {'PASS' if o['corr_mean_mm'] < tgt else 'FAIL'} ({o['corr_mean_mm']:.1f})"
          + (f"; mesh-to-scan < 1 mm: {'PASS' if o['mesh_to_scan_mean_mm'] < 1 else 'FAIL'} "
             f"({o['mesh_to_scan_mean_mm']:.2f})" if cond == "noise_free" else "")
          + f"; < 20 s/scan: {'PASS' if o['time_s'] < 20 else 'FAIL'}, < 6 s: {'PASS' if o['time_s'] < 6 else 'FAIL'} "
            f"({o['time_s']:.1f})")
    if "amberg" in summ:
        bb = summ["amberg"]
        print(f"vs nricp_amberg: corr {o['corr_mean_mm']:.1f} vs {bb['corr_mean_mm']:.1f} mm "
              f"({'better' if o['corr_mean_mm'] < bb['corr_mean_mm'] else 'WORSE'}); speed-up "
              f"{bb['time_s'] / o['time_s']:.1f}x (>= 3x {'PASS' if bb['time_s'] / o['time_s'] >= 3 else 'FAIL'}; "
              f">= 6x {'PASS' if bb['time_s'] / o['time_s'] >= 6 else 'FAIL'})")
    return summ


def scaling_rows(b: Bench, rig, k: int) -> list[dict]:
    """Ours on pose ``k`` (scanned, and its template built, by ``rig``, the WBX; 1 cm clicks)
    against the scan's points (random 1/4 and 1/2 of them, and all) with the run's template, and
    against the template's size (decimated to 1/2 and 1/4 of ``--vertices``, from the same keyed
    cache; larger ones do not decimate to a closed manifold from this scan's depth-9
    reconstruction). Each row registers twice with one prepared template: ``first_s`` includes
    the per-template work, ``again_s`` is a further scan's time; ``corr_mean_mm`` against the
    dense GT correspondence of that template."""
    from argparse import Namespace

    from scape_core.errors import InputError
    from scape_core.io.mesh import load_mesh
    from scape_core.registration.pipeline import register_scan
    from scape_core.registration.prepared import PreparedTemplate
    from scape_sim import markers as SM
    from scape_sim.evaluate import registration as EV
    from scape_sim.scanner import scan_mesh

    gtV, _ = load_mesh(b.data / "pose" / f"pose_{k:03d}.ply")
    scan, _ = scan_mesh(gtV, b.gtF, rig, seed=k, compute_coverage=False)
    smk = SM.markers_for_scan(scan.points, b.truth, gtV, names=b.names, click_noise=0.01, seed=k)
    rng = np.random.default_rng(k)
    n = len(scan.points)
    cases = [(f, b.a.vertices) for f in (0.25, 0.5, 1.0)] + [(1.0, b.a.vertices // d) for d in (2, 4)]
    rows = []
    for frac, verts in cases:
        if verts == b.a.vertices:
            TV, TF, face, bary = b.TV, b.TF, b.face, b.bary
        else:
            try:
                TV, TF, _ = load_template(Namespace(**{**vars(b.a), "vertices": verts}), rig, b.gtV0, b.gtF)
            except InputError as e:
                print(f"  (no template of {verts:,} vertices: {e})")
                continue
            face, bary, _ = EV.dense_correspondence(TV, b.gtV0, b.gtF)
        sub = np.sort(rng.choice(n, size=int(round(frac * n)), replace=False)) if frac < 1 else np.arange(n)
        P, N = scan.points[sub], scan.normals[sub]
        tmk = SM.markers_for_template(TV, TF, b.truth, b.gtV0, names=b.names, click_noise=0.01, seed=1000)
        pt = PreparedTemplate(TV, TF)
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            res, _ = register_scan(TV, TF, P, N, tmk, smk, config=b.cfg, cc_config=b.cccfg, template=pt)
            times.append(time.perf_counter() - t0)
        m = EV.evaluate_registration(res.vertices, TF, face, bary, gtV, b.gtF, scan.points, scan.normals)
        rows.append({"scan_points": int(len(sub)), "template_vertices": int(len(TV)), "first_s": times[0],
                     "again_s": times[1], "corr_mean_mm": m["corr_mean_mm"], "converged": res.converged})
        r = rows[-1]
        print(f"  {r['scan_points']:>9,} {r['template_vertices']:>9,} {r['first_s']:>9.1f} {r['again_s']:>9.1f} "
              f"{r['corr_mean_mm']:>10.2f}", flush=True)
    return rows


def main(argv=None) -> None:
    ap, a = parse_args(argv)

    from scape_core.io.mesh import load_mesh
    from scape_core.registration.config import CCConfig, RegistrationConfig
    from scape_core.registration.prepared import PreparedTemplate
    from scape_sim import markers as SM
    from scape_sim.config import from_mapping
    from scape_sim.evaluate import registration as EV
    from scape_sim.scanner import load_rig
    from scape_sim.subjects import DatasetTruth

    cfg = from_mapping(RegistrationConfig, json.loads(a.config), "--config")
    cccfg = from_mapping(CCConfig, json.loads(a.cc_config), "--cc-config")
    ids = [int(x) for x in a.scans.split(",")]
    if a.data:
        data = Path(a.data)
        if not (data / "truth" / "pose.npz").exists():
            raise SystemExit(f"error: --data {data}: no pose data set (truth/pose.npz); make one with "
                             "`scape subjects`, or leave --data out for the generated one")
    else:
        from benchmarks.bench_completion import DEFAULT_POSES, _dataset

        data = _dataset(None, max(DEFAULT_POSES, max(ids) + 1), fresh=a.no_cache)
    truth = DatasetTruth.load(data / "truth" / "pose.npz")
    gtV0, gtF = load_mesh(data / "pose" / "pose_000.ply")
    rig_default = load_rig("cyberware_wbx")
    TV, TF, tdiag = load_template(a, rig_default, gtV0, gtF)
    terr = EV.evaluate_template(TV, TF, gtV0, gtF)
    print(f"template: {len(TV)} vertices, {len(TF)} faces; surface error template->GT mean "
          f"{terr['template_to_gt_mean_mm']:.2f} mm (p95 {terr['template_to_gt_p95_mm']:.2f}), GT->template mean "
          f"{terr['gt_to_template_mean_mm']:.2f} mm (p95 {terr['gt_to_template_p95_mm']:.2f})")
    face, bary, _ = EV.dense_correspondence(TV, gtV0, gtF)
    names = tuple(a.landmarks.split(",")) if a.landmarks else SM.DEFAULT_MARKERS
    if not 4 <= len(names) <= 10:
        ap.error(f"--landmarks: {len(names)} names, expected 4 to 10")
    print(f"hand markers ({len(names)}): {', '.join(names)}")
    # the per-template work, prepared once and shared by every registration of the run
    b = Bench(a, cfg, cccfg, data, truth, gtV0, gtF, TV, TF, PreparedTemplate(TV, TF), face, bary, names)
    results = {"landmarks": list(names), "template": {**terr, **{k: v for k, v in tdiag.items() if not isinstance(v, dict)}}, "conditions": {}}
    for cond in [c for c in a.conditions.split(",") if c]:
        rig = rig_default.noise_free() if cond == "noise_free" else rig_default
        click = 0.0 if cond == "noise_free" else 0.01
        tmk = SM.markers_for_template(TV, TF, truth, gtV0, names=names, click_noise=click, seed=1000)
        rows = []
        for k in ids:
            row = scan_row(b, k, rig, click, tmk)
            rows.append(row)
            print(row_line(row), flush=True)
        results["conditions"][cond] = rows
        results["conditions"][cond + "_summary"] = summarise(cond, click, rows, len(TV))
        print()
    if a.scaling:
        print(f"== scaling: ours on pose_{ids[0]:03d}, WBX noise, 1 cm clicks ==")
        print(f"  {'scan pts':>9} {'template':>9} {'first s':>9} {'again s':>9} {'corr mm':>10}")
        results["scaling"] = scaling_rows(b, rig_default, ids[0])
    if a.json:
        from scape_core.io.files import write_json

        write_json(a.json, results)


if __name__ == "__main__":
    main()
