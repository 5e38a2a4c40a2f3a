"""Benchmark: marker-free completion on the varied world's dev and sealed check sets, side by side.

    python -m benchmarks.bench_checkset [--kind hard|population] [--cases 12] [--dev-cases 6]
        [--rigs kinect,wbx] [--out DIR] [--model model.npz] [--settings JSON] [--baseline-settings JSON]

Makes (or reuses, keyed under the benchmark cache) the ``dev`` set (seed 1234) and the sealed
``check`` set of ``--kind`` (:mod:`scape_sim.checkset`: people of a real population's stature
and BMI; ``hard`` poses at any heading, or the ``population``'s scanning stance), scans every
case with each rig (``kinect``: kinect_v1_front placed per case as a person would set it up;
``wbx``: the four-head cyberware_wbx, which does not move), and completes it without markers with
the model the completion benchmark learns at the paper's sizes (70 poses, 37 people of the survey
population, 10 components; cached). Per set and rig it prints:

- the mean and the median over cases of the per-case mean per-vertex error (mm), and the mean
  surface distance (the GT vertices' distance to the completed surface);
- the flags: cases over 50 mm that were not flagged ``low_confidence``, and flagged cases under
  20 mm against all flags;
- with ``--kind population``: screened Poisson's surface distance on the surface the scan saw,
  beside SCAPE's on the same vertices, and the worst per-case ratio;
- seconds per completion.

``--baseline-settings JSON`` completes every scan a second time with those settings (``'{}'``: the
defaults, today's search), on the same scan in the same run: each figure is printed for both, with
the time ratio baseline / settings per set and rig.

Each case's line also says how far apart its restarts ended (the largest mean per-vertex distance
of a restart's body to the chosen one, mm; single views, ``restart_spread_mm`` in the report).

Tune on the dev figures; the check figures are the ones to report. ``--no-check`` runs the dev
set only (while tuning).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks import cache

RIGS = {"kinect": "kinect_v1_front", "wbx": "cyberware_wbx"}


def check_set(kind: str, split: str, n: int, fresh: bool = False) -> Path:
    """The set's folder: from the keyed benchmark cache (made with exactly these settings), or
    made afresh in a temporary folder with ``fresh``."""
    from scape_sim.checkset import WORLD_VERSION, generate_check_set, split_seed

    settings = {"generator": "scape_sim.checkset.generate_check_set", "kind": kind, "split": split, "cases": int(n),
                "seed": split_seed(split, None), "world_version": WORLD_VERSION}
    return cache.cached("checkset", settings, lambda d: generate_check_set(d, kind=kind, split=split, n=n),
                        fresh=fresh)


def run_set(model, folder: Path, rigs: list[str], settings, with_poisson: bool, seed: int = 0,
            baseline=None) -> list[dict]:
    """Complete every case of a set with every rig; one row per (case, rig), and one more per
    (case, rig) completed with the ``baseline`` settings when given (``"method"``: "settings" or
    "baseline")."""
    from scape_sim.checkset import load_check_set, placed_rig
    from scape_sim.evaluate.completion import seen_mask
    from scape_sim.scanner import load_rig, scan_mesh
    from scape_sim.subjects import body_model

    manifest, cases = load_check_set(folder)
    gt_parts = body_model().face_parts
    rows = []
    for ci, case in enumerate(cases):
        for rk in rigs:
            rig = placed_rig(load_rig(RIGS[rk]), case)
            scan, truth = scan_mesh(case.vertices, case.faces, rig, seed=seed + ci, compute_coverage=False)
            seen = seen_mask(case.vertices, truth.gt_points[truth.face_id >= 0])
            for method, st in [("settings", settings)] + ([("baseline", baseline)] if baseline is not None else []):
                rows.append(_complete_row(model, manifest, case, rk, scan, seen, st, method, with_poisson and
                                          method == "settings", gt_parts))
    return rows


def _complete_row(model, manifest: dict, case, rk: str, scan, seen: np.ndarray, settings, method: str,
                  with_poisson: bool, gt_parts: np.ndarray) -> dict:
    """One marker-free completion of a case's scan, evaluated, printed; its row."""
    from scape_core.completion.complete import complete
    from scape_sim.evaluate.completion import evaluate_completion, evaluate_surface, poisson_baseline, surface_metrics
    from scape_sim.subjects import PARTS

    t = time.perf_counter()
    comp = complete(model, None, scan.points, scan.normals, settings=settings,
                    sensor_position=scan.camera_position(), views=scan.head_views())
    dt = time.perf_counter() - t
    met, _ = evaluate_completion(case.vertices, case.faces, gt_parts, comp.vertices, seen, list(PARTS))
    surf = surface_metrics(case.vertices, case.faces, comp.vertices, seen)
    row = {"set": manifest["split"], "case": case.name, "rig": rk, "method": method, "pose": case.pose_name,
           "heading_deg": case.heading_deg, "bmi": case.person["bmi"], "stature_m": case.person["stature_m"],
           "sex": case.person["sex"], "mean_mm": met["mean_mm"], "p95_mm": met["p95_mm"],
           "surface_mm": surf["mean_mm"], "surface_seen_mm": surf.get("seen", {}).get("mean_mm"),
           "low_confidence": bool(comp.low_confidence), "warnings": list(comp.warnings),
           "seconds": dt, "points": int(scan.n_points), "seen_fraction": float(seen.mean()),
           "restart_spread_mm": max((r["mean_distance_to_chosen_mm"] for r in comp.diagnostics.get("restarts") or []),
                                    default=None)}
    if with_poisson:
        t = time.perf_counter()
        rV, rF = poisson_baseline(scan.points, scan.normals)
        pm, _ = evaluate_surface(case.vertices, case.faces, gt_parts, rV, rF, seen, list(PARTS))
        row.update(poisson_mm=pm["mean_mm"], poisson_seen_mm=pm.get("seen", {}).get("mean_mm"),
                   poisson_s=time.perf_counter() - t)
    flag = " [low confidence]" if row["low_confidence"] else ""
    extra = (f"; Poisson seen {row['poisson_seen_mm']:.1f} vs SCAPE seen {row['surface_seen_mm']:.1f}"
             if with_poisson else "")
    label = "" if method == "settings" else f" ({method})"
    print(f"{manifest['split']:>5} {case.name}{label} {rk:>6} {case.pose_name:>22} heading {case.heading_deg:5.0f} "
          f"BMI {case.person['bmi']:4.1f}: mean {row['mean_mm']:6.1f} mm, surface {row['surface_mm']:5.1f}"
          f"{extra}, {dt:5.1f} s{flag}"
          + (f", restarts {row['restart_spread_mm']:.0f} mm apart" if row["restart_spread_mm"] is not None else ""),
          flush=True)
    return row


def summarise(rows: list[dict], with_poisson: bool) -> dict:
    """Per (set, rig), and per method where a baseline ran ("set/rig" for the settings,
    "set/rig (baseline)"): the figures of the module docstring."""
    out = {}
    keys = {(r["set"], r["rig"], r.get("method", "settings")) for r in rows}
    for key in sorted(keys, key=lambda k: (k[1], k[0] != "dev", k[2] != "settings")):
        rr = [r for r in rows if (r["set"], r["rig"], r.get("method", "settings")) == key]
        means = np.array([r["mean_mm"] for r in rr])
        flags = np.array([r["low_confidence"] for r in rr])
        s = {"cases": len(rr), "mean_of_means_mm": float(means.mean()), "median_case_mm": float(np.median(means)),
             "surface_mm": float(np.mean([r["surface_mm"] for r in rr])),
             "over_50_unflagged": int(((means > 50) & ~flags).sum()), "over_50": int((means > 50).sum()),
             "flagged": int(flags.sum()), "flagged_under_20": int((flags & (means < 20)).sum()),
             "seconds": float(np.mean([r["seconds"] for r in rr]))}
        if with_poisson and key[2] == "settings":
            ratio = [r["surface_seen_mm"] / r["poisson_seen_mm"] for r in rr if r.get("poisson_seen_mm")]
            s.update(poisson_seen_mm=float(np.mean([r["poisson_seen_mm"] for r in rr])),
                     scape_seen_mm=float(np.mean([r["surface_seen_mm"] for r in rr])),
                     worst_seen_ratio=float(max(ratio)) if ratio else float("nan"))
        out[f"{key[0]}/{key[1]}" + ("" if key[2] == "settings" else f" ({key[2]})")] = s
    for k, s in out.items():
        base = out.get(f"{k} (baseline)")
        if base is not None:
            s["baseline_seconds_ratio"] = base["seconds"] / s["seconds"]
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="hard", choices=("hard", "population"))
    ap.add_argument("--cases", type=int, default=12, help="cases of the sealed check set (default 12)")
    ap.add_argument("--dev-cases", type=int, default=6, help="cases of the dev set (default 6; 0: none)")
    ap.add_argument("--no-check", action="store_true", help="the dev set only (while tuning)")
    ap.add_argument("--rigs", default="kinect,wbx")
    ap.add_argument("--model", default=None, help="a model file (with shape model) instead of the cached one")
    ap.add_argument("--settings", default="{}", help="JSON overrides of CompletionSettings groups")
    ap.add_argument("--baseline-settings", default=None,
                    help="also complete every scan with these settings (JSON; '{}': the defaults) in the same run")
    ap.add_argument("--out", default="/tmp/scape_checkset_bench")
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)
    rigs = [r for r in args.rigs.split(",") if r]
    bad = [r for r in rigs if r not in RIGS]
    if bad:
        raise SystemExit(f"error: --rigs: unknown {', '.join(bad)} (allowed: {', '.join(RIGS)})")
    if args.cases < 1 or args.dev_cases < 0:
        raise SystemExit("error: --cases must be >= 1 and --dev-cases >= 0")

    from scape_core.completion.settings import CompletionSettings
    from scape_core.model.scape_model import ScapeModel

    from benchmarks.bench_completion import DEFAULT_BODIES, DEFAULT_COMPONENTS, DEFAULT_POSES, trained_model

    try:
        settings = CompletionSettings.from_dict(json.loads(args.settings), where="--settings")
        baseline = None if args.baseline_settings is None else CompletionSettings.from_dict(
            json.loads(args.baseline_settings), where="--baseline-settings")
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    if args.model:
        model = ScapeModel.load(args.model)
        print(f"model: {args.model}")
    else:
        data = cache.dataset(DEFAULT_POSES, DEFAULT_BODIES, fresh=args.no_cache)
        model, learned = trained_model(data, DEFAULT_COMPONENTS, fresh=args.no_cache)
        print(f"model: {DEFAULT_POSES} poses, {DEFAULT_BODIES} people (survey population), {DEFAULT_COMPONENTS} "
              f"components ({'learned now' if learned else 'cached'})")
    with_poisson = args.kind == "population"
    rows = []
    sets = ([("dev", args.dev_cases)] if args.dev_cases else []) + ([] if args.no_check else [("check", args.cases)])
    for split, n in sets:
        rows += run_set(model, check_set(args.kind, split, n, fresh=args.no_cache), rigs, settings, with_poisson,
                        baseline=baseline)
    summary = summarise(rows, with_poisson)
    print(f"\n{args.kind} sets, marker-free (mm; dev = tuning, check = sealed, report it)")
    hdr = f"{'set/rig':>25} {'cases':>5} {'mean':>7} {'median':>7} {'surf':>6} {'>50 unflagged':>14} {'flagged<20/flags':>17} {'s/scan':>7}"
    if with_poisson:
        hdr += f" {'seen: SCAPE':>11} {'Poisson':>8} {'worst ratio':>11}"
    print(hdr)
    for k, s in summary.items():
        line = (f"{k:>25} {s['cases']:>5} {s['mean_of_means_mm']:7.1f} {s['median_case_mm']:7.1f} {s['surface_mm']:6.1f} "
                f"{s['over_50_unflagged']:>6} of {s['over_50']:<6} {s['flagged_under_20']:>8} of {s['flagged']:<7} "
                f"{s['seconds']:7.1f}")
        if with_poisson and "poisson_seen_mm" in s:
            line += f" {s['scape_seen_mm']:11.1f} {s['poisson_seen_mm']:8.1f} {s['worst_seen_ratio']:11.2f}"
        if "baseline_seconds_ratio" in s:
            line += f"   baseline takes {s['baseline_seconds_ratio']:.2f}x the time"
        print(line)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"kind": args.kind, "rows": rows, "summary": summary, "settings": settings.to_dict(),
              "baseline_settings": None if baseline is None else baseline.to_dict()}
    (out / f"report_{args.kind}.json").write_text(json.dumps(report, indent=2, default=str))
    print(f"wrote {out / f'report_{args.kind}.json'}")
    return report


if __name__ == "__main__":
    main()
