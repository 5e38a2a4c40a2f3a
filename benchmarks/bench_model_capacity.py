"""Benchmark: the SCAPE model's own error floor on held-out people and poses (no search, no noise).

    python -m benchmarks.bench_model_capacity [--model model.npz] [--data DIR] [--cases 3]
        [--components 10] [--poses 70] [--bodies 37] [--no-perfect-scan] [--out DIR]

For each of ``--cases`` held-out people (the completion benchmark's phenotypes and poses, same
seed) and three kinds of case -- ``pose``: the pose subject in the held-out pose; ``shape``: the
person in the template stance; ``both``: the person in the pose, what completion faces -- it
prints (mm, per-vertex against the GT mesh):

- ``synth``: the model synthesized in the pose and shape fitted to the GT mesh with dense known
  correspondence (the model's representation floor; :mod:`scape_sim.evaluate.capacity`);
- ``part-rigid``: the same after aligning each part rigidly (the parts' own shape error; the
  rest is parts misplaced along the kinematic chains);
- ``perfect scan``: completion from that state against a perfect all-around scan (every GT
  vertex and normal, no noise, no occlusion): the floor of any scan-based completion.

With no ``--model``, the pose and shape models are learned as in ``bench_completion`` (the
default data set, or one of ``--poses`` / ``--bodies``, and ``--components``). Writes ``report.json`` under ``--out``.
The generated data set comes from the keyed cache (:mod:`benchmarks.cache`, under
``$SCAPE_BENCH_CACHE``, default /tmp/scape_bench_cache: ``data-DIGEST``, keyed on poses, bodies,
seed, tissue, stance jitter and the package and anny versions), made there when missing;
``--no-cache`` generates it in a temporary folder. The models are learned in every run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks import cache


def main(argv: list[str] | None = None) -> dict:
    from benchmarks.bench_completion import add_training_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="A model file with a shape model (else learned from --data).")
    ap.add_argument("--data", default=None)
    ap.add_argument("--cases", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1234)
    add_training_args(ap)
    ap.add_argument("--no-perfect-scan", action="store_true", help="Skip the perfect-scan completions (faster).")
    ap.add_argument("--out", default="/tmp/scape_capacity_bench")
    cache.add_cache_arg(ap)
    args = ap.parse_args(argv)
    if args.cases < 1:
        raise SystemExit(f"error: --cases must be >= 1, got {args.cases}")

    from benchmarks.bench_completion import _dataset, learn_models
    from scape_core.model.scape_model import ScapeModel
    from scape_sim.evaluate.capacity import CASE_KINDS, capacity_case, make_capacity_cases
    from scape_sim.subjects import PARTS, body_model

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.model:
        model = ScapeModel.load(args.model)
    else:
        model, stats, _, learn_s = learn_models(_dataset(args.data, args.poses, args.bodies, fresh=args.no_cache),
                                                   args.components)
        print(f"learned: shape model {stats.n_components} components from {stats.n_instances} people "
              f"({100 * stats.cumulative_explained[-1]:.1f} % of the variance); {learn_s}")
    if not model.has_shape_model:
        raise SystemExit("error: the model has no shape model (learn one with `scape learn-shape`)")
    bm = body_model()
    rows = []
    for case in make_capacity_cases(args.cases, seed=args.seed):
        t = time.perf_counter()
        r = capacity_case(model, case["vertices"], bm.faces, bm.face_parts, list(PARTS),
                          perfect_scan=not args.no_perfect_scan)
        worst = sorted(r["synthesis"]["per_part_mean_mm"].items(), key=lambda kv: -kv[1])[:3]
        ps = r["perfect_scan_mean_mm"]
        print(f"heldout_{case['index']:02d} {case['kind']:>5} {case['pose_name']:>11}: synth {r['synthesis']['mean_mm']:5.1f} "
              f"(p95 {r['synthesis']['p95_mm']:5.1f})  part-rigid {r['part_rigid_residual_mean_mm']:4.1f}  "
              f"perfect scan {'-' if ps is None else f'{ps:4.1f}'}  worst parts "
              + ", ".join(f"{k} {v:.1f}" for k, v in worst) + f"  ({time.perf_counter() - t:.1f} s)", flush=True)
        rows.append({"case": case["index"], "kind": case["kind"], "pose": case["pose_name"], **r})

    print(f"\nmean over {args.cases} held-out people (mm, per vertex)")
    print(f"{'kind':>6} {'synth':>7} {'p95':>7} {'part-rigid':>11} {'perfect scan':>13}")
    summary = {}
    for kind in CASE_KINDS:
        rr = [r for r in rows if r["kind"] == kind]
        ps = [r["perfect_scan_mean_mm"] for r in rr if r["perfect_scan_mean_mm"] is not None]
        agg = {"synth_mean_mm": float(np.mean([r["synthesis"]["mean_mm"] for r in rr])),
               "synth_p95_mm": float(np.mean([r["synthesis"]["p95_mm"] for r in rr])),
               "part_rigid_mean_mm": float(np.mean([r["part_rigid_residual_mean_mm"] for r in rr])),
               "perfect_scan_mean_mm": float(np.mean(ps)) if ps else None}
        summary[kind] = agg
        p = agg["perfect_scan_mean_mm"]
        print(f"{kind:>6} {agg['synth_mean_mm']:7.1f} {agg['synth_p95_mm']:7.1f} {agg['part_rigid_mean_mm']:11.1f} "
              f"{'-' if p is None else f'{p:.1f}':>13}")
    report = {"cases": rows, "summary": summary, "model": args.model, "seed": args.seed}
    from scape_core.io.files import write_json

    write_json(out / "report.json", report)
    print(f"\nwrote {out / 'report.json'}")
    return report


if __name__ == "__main__":
    main()
